"""The continuation over bound sets (experiments/continuation.py): its arguments are checked
before any tuning starts, naming the argument and what it may be."""

import os

import pytest

from experiments import continuation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BAND40 = os.path.join(ROOT, "docs", "tuned", "proposed_band40.json")


def test_stages_are_bound_sets_without_repeats():
    assert continuation.parse_stages("band60, band80,full_envelope") == ["band60", "band80", "full_envelope"]
    for bad, want in (("band60,band160", "'band160' is not a bound set"), ("", "at least one"),
                      ("band60,band60", "without repeats")):
        with pytest.raises(ValueError, match=want):
            continuation.parse_stages(bad)


@pytest.mark.parametrize("argv, want", [
    (["--start", BAND40, "--stages", "band60,bandX"], "--stages: 'bandX'"),
    (["--start", "missing.json", "--stages", "band60"], "--start: missing.json: no such file"),
    (["--start", BAND40, "--stages", "band60", "--", "--bounds", "band20"],
     "--bounds is set by this script"),
])
def test_bad_arguments_are_refused_in_one_line_before_tuning(argv, want, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        continuation.main(argv[:4] + ["--out", str(tmp_path / "c")] + argv[4:])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and want in err, err
    assert not (tmp_path / "c").exists()
