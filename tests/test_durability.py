"""Fault injection on the tuner and on compare, as on the sweep (tests/test_sweep.py): kill -9 and
resume, SIGTERM and Ctrl-C, a truncated and a bit-flipped checkpoint, a concurrent second run, a
full disk, foreign folders and bad inputs refused before anything is written. Each ends in one
line or in a resume whose result equals an uninterrupted run's, bit for bit on the same devices."""

import gc
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from conftest import lock_held_by_another_process

import ftcjax
from experiments import compare, monte_carlo
from ftcjax import sweep
from ftcjax.cli import Progress, Terminated, handle_sigterm, raise_if_interrupted
from ftcjax.sampling import sample_scenarios
from tuning import core
from tuning.checkpoint import CheckpointError, read_checkpoint, read_settings, write_checkpoint, write_settings
from tuning.settings import TuneSettings
from tuning.tune import Run, main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = TuneSettings(samples=2, val_samples=2, iters=4, duration=0.5, dt=2.5e-3, val_dt=2.5e-3, log_every=10,
                    val_every=1, ckpt_every=1, lr=0.05)
TINY_ARGS = ["--samples", "2", "--val-samples", "2", "--duration", "0.5", "--dt", "2.5e-3", "--val-dt", "2.5e-3",
             "--log-every", "10", "--val-every", "1", "--ckpt-every", "1", "--lr", "0.05"]
CMP = ["--entries", "paper=proposed,se3=se3", "--samples", "4", "--duration", "0.5", "--dt", "2.5e-3",
       "--log-every", "10", "--boot", "50"]


def _last_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    return err[-1] if err else ""


def _popen(module, args, devices=1):
    """The command in a fresh process with SIGINT at its default (a shell's background job
    ignores it), ``devices`` host devices, float64."""
    flags = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_ENABLE_X64="1")
    boot = ("import runpy, signal, sys\n"
            "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            f"sys.argv = [{module!r}] + sys.argv[1:]\n"
            f"runpy.run_module({module!r}, run_name='__main__', alter_sys=True)\n")
    return subprocess.Popen([sys.executable, "-c", boot, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _checkpoint_step(folder):
    try:
        _, history, _ = read_checkpoint(str(folder))
    except (CheckpointError, OSError):
        return -1
    return max((h.get("step", 0) for h in history if h["phase"] == "tune"), default=0)


def _wait(proc, cond, what, limit=600):
    t0 = time.time()
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"the process ended before {what}: {proc.communicate()[1][-3000:]}")
        assert time.time() - t0 < limit, f"no {what} after {limit} s"
        time.sleep(0.02)


def _flip_in(data: bytes, member: str) -> bytes:
    """``data`` (an .npz) with one bit flipped in the first data byte of ``member``'s array."""
    raw = bytearray(data)
    i = raw.find(b"\x93NUMPY", raw.find(f"{member}.npy".encode()))
    hlen = int.from_bytes(raw[i + 8:i + 10], "little")            # .npy format 1.0 header length
    raw[i + 10 + hlen] ^= 0x01
    return bytes(raw)


# -- the checkpoint file, on its own (nothing compiled)

def test_a_damaged_checkpoint_is_named_and_the_previous_one_is_used(tmp_path):
    """checkpoint.npz keeps the one before as checkpoint.prev.npz. Truncated, empty, or with one
    flipped bit (inside an array's data: zip's CRC or the digest catches it), it is named in one
    line and the previous one is read; when both are damaged the error is one line saying what
    to do."""
    d = str(tmp_path)
    leaves1 = [np.arange(5.0), np.asarray(3, np.int32)]
    leaves2 = [np.arange(5.0) * 2, np.asarray(4, np.int32)]
    write_checkpoint(d, leaves1, [dict(phase="tune", step=1)])
    write_checkpoint(d, leaves2, [dict(phase="tune", step=1), dict(phase="tune", step=2)])
    got, hist, name = read_checkpoint(d)
    assert name == "checkpoint.npz" and np.array_equal(got[0], leaves2[0]) and len(hist) == 2
    assert json.loads((tmp_path / "history.json").read_text()) == hist     # the readable copy
    path = tmp_path / "checkpoint.npz"
    good = path.read_bytes()
    raw = _flip_in(good, "leaf_0")
    for damage in (good[: len(good) // 2], b"", bytes(raw)):
        path.write_bytes(damage)
        warned = []
        got, hist, name = read_checkpoint(d, warn=warned.append)
        assert name == "checkpoint.prev.npz" and np.array_equal(got[0], leaves1[0]) and len(hist) == 1
        assert len(warned) == 1 and "\n" not in warned[0] and str(path) in warned[0], warned
        assert "resuming from the earlier checkpoint.prev.npz (step 1)" in warned[0]
    (tmp_path / "checkpoint.prev.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(CheckpointError) as e:
        read_checkpoint(d)
    assert "cannot be resumed" in str(e.value) and "\n" not in str(e.value)
    # a digest that does not match (the arrays changed but the file is a valid zip)
    np.savez(path, leaf_0=np.zeros(5), leaf_1=np.asarray(4, np.int32), history=np.frombuffer(b"[]", np.uint8),
             digest=np.asarray("0" * 64))
    with pytest.raises(CheckpointError, match="digest does not match"):
        read_checkpoint(d)


def test_foreign_folders_are_refused_by_what_they_hold(tmp_path, capsys):
    """--resume of a sweep's folder, a comparison's, the paper's results, a file, a damaged
    settings.json, settings of another format, and a run with no checkpoint: one line each
    (exit status 2 or argparse's), naming what the folder holds; nothing is written."""
    sweep = tmp_path / "sweep"
    (sweep / "chunks").mkdir(parents=True)
    (sweep / "settings.json").write_text(json.dumps(dict(settings=dict(controllers="proposed", chunk=2048))))
    cmp_dir = tmp_path / "cmp"
    cmp_dir.mkdir()
    (cmp_dir / "settings.json").write_text(json.dumps(dict(kind="experiments.compare", settings={})))
    paper = tmp_path / "paper"
    paper.mkdir()
    (paper / "paper_results.json").write_text("{}")
    afile = tmp_path / "afile"
    afile.write_text("x")
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "settings.json").write_text('{"kind": "tuning.tune", "sett')
    old = tmp_path / "old"
    old.mkdir()
    (old / "settings.json").write_text(json.dumps(dict(settings=TINY.to_dict())))
    (old / "checkpoint.npz").write_bytes(b"")
    empty = tmp_path / "empty"
    empty.mkdir()
    write_settings(str(empty), TINY.to_dict())
    cases = [(sweep, "holds a Monte Carlo sweep"), (cmp_dir, "holds a comparison"), (paper, "the paper's results"),
             (afile, "is a file"), (damaged, "is damaged (not valid JSON"), (old, "format 1"),
             (empty, "nothing to resume")]
    before = {str(p): sorted(os.listdir(p)) for p, _ in cases if p.is_dir()}
    for folder, want in cases:
        with pytest.raises(SystemExit) as e:
            main(["--resume", str(folder)])
        line = _last_line(capsys)
        assert e.value.code == 2 and want in line, (folder, line)
    assert {str(p): sorted(os.listdir(p)) for p, _ in cases if p.is_dir()} == before
    with pytest.raises(CheckpointError, match="holds a Monte Carlo sweep"):
        read_settings(str(sweep))


def test_bad_inputs_are_refused_before_anything_is_written(tmp_path, capsys):
    """A step beyond the sweep's range, a folder as --gains, a ragged waypoint file: refused in one
    line, the output folder never created. tuning.init refuses a batch with a NaN mass by field,
    as rollout_batch does."""
    out = tmp_path / "never"
    wp = tmp_path / "ragged.json"
    wp.write_text(json.dumps({"times": [0, 1, 2], "points": [[0, 0, 0], [1, 0], [2, 0, 0]]}))
    for argv, want in ((["--dt", "0.05", "--log-every", "10"], "dt must be in (0, 0.01]"),
                       (["--gains", str(tmp_path)], "is a folder"),
                       (["--scenario", str(wp)], "points[1] must be a row of 3 numbers"),
                       (["--scenario", "case9"], "scenario must be one of")):
        with pytest.raises(SystemExit):
            main(argv + ["--out", str(out)])
        line = _last_line(capsys)
        assert want in line, line
        assert not out.exists()
    batch, _ = sample_scenarios(0, 2, ftcjax.Scenario.case2())
    batch = batch.replace(plant=batch.plant.replace(m=batch.plant.m.at[1].set(np.nan)))
    with pytest.raises(ValueError, match=r"PlantParams\.m"):
        core.init(TINY.tuner(), ftcjax.Gains.paper(), batch)


def test_a_second_writer_and_a_fresh_run_over_another_are_refused(tmp_path, capsys):
    """A tuning folder whose lock another process holds is refused in one line naming the
    holder; a fresh run into a folder that holds another tuning run is refused before anything is
    written (settings.json byte for byte unchanged); --resume with --overwrite is refused."""
    held = tmp_path / "held"
    held.mkdir()
    with lock_held_by_another_process(held):
        with pytest.raises(SystemExit):
            main(TINY_ARGS + ["--out", str(held)])
        line = _last_line(capsys)
        assert "another tuning run is writing there (pid 4242 on testhost)" in line, line
        assert not (held / "settings.json").exists()
    other = tmp_path / "other"
    other.mkdir()
    write_settings(str(other), TINY.replace(seed=1).to_dict())
    before = (other / "settings.json").read_bytes()
    with pytest.raises(SystemExit):
        main(TINY_ARGS + ["--out", str(other)])
    line = _last_line(capsys)
    assert "holds another run" in line and "--overwrite" in line and "--resume" in line, line
    assert (other / "settings.json").read_bytes() == before
    with pytest.raises(SystemExit):
        main(["--resume", str(other), "--overwrite"])
    assert "give one of them" in _last_line(capsys)


# -- the tuner running: in-process pieces reuse test_tuning's compiled programs (same settings)

@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """A 4-step run, and a 2-step run (checkpoints after each step and a closing one)."""
    full = Run(TINY, str(tmp_path_factory.mktemp("full")), progress=False)
    full.run()
    part = Run(TINY.replace(iters=2), str(tmp_path_factory.mktemp("part")), progress=False)
    part.run()
    return full, part


@pytest.mark.xdist_group("adam_runs")
def test_a_flipped_checkpoint_resumes_from_the_previous_one_bitwise(tuned, tmp_path, capsys):
    """The 2-step run's checkpoint with one flipped bit, and its history.json truncated: --resume
    names the checkpoint in one line, goes on
    from the checkpoint before (step 2's, before the run's closing save), and ends bitwise where
    the uninterrupted run ends. The
    same with no earlier checkpoint kept: exit status 2 and one line."""
    full, part = tuned
    d = tmp_path / "flipped"
    shutil.copytree(part.out, d)
    (d / "checkpoint.npz").write_bytes(_flip_in((d / "checkpoint.npz").read_bytes(), "history"))
    (d / "history.json").write_text('[{"phase": "init')          # truncated: the checkpoint holds the history
    _, hist, _ = Run(TINY, str(d), progress=False).run(resume=True)
    err = capsys.readouterr().err
    assert "resuming from the earlier checkpoint.prev.npz (step 2)" in err, err    # the save before the last
    _, fhist, _ = read_checkpoint(full.out)
    strip = lambda hs: [{k: v for k, v in h.items() if k != "elapsed"} for h in hs]  # noqa: E731
    assert strip(hist) == strip(fhist)
    with open(os.path.join(full.out, "tuned_gains.json"), "rb") as fh:
        assert (d / "tuned_gains.json").read_bytes() == fh.read()
    e = tmp_path / "lost"
    shutil.copytree(part.out, e)
    os.remove(e / "checkpoint.prev.npz")
    write_settings(str(e), TINY.replace(iters=2).to_dict())        # what the command writes beside it
    (e / "checkpoint.npz").write_bytes((e / "checkpoint.npz").read_bytes()[:100])
    with pytest.raises(SystemExit) as ex:
        main(["--resume", str(e)])
    line = _last_line(capsys)
    assert ex.value.code == 2 and "no earlier checkpoint is kept" in line and str(e) in line, line


@pytest.mark.xdist_group("adam_runs")
def test_a_full_disk_while_tuning_is_one_line_and_leaves_no_temporary(tmp_path, full_disk, capsys):
    """The disk fills while the first checkpoint is written: one line naming the cause (exit
    status non-zero, no traceback), and no temporary file left in the folder."""
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        main(TINY_ARGS + ["--iters", "4", "--no-progress", "--out", str(out)])
    full_disk.undo()
    msg = str(e.value.code)
    assert msg.startswith("tuning.tune: error: ") and "No space left on device" in msg and "\n" not in msg, msg
    left = [f for _, _, fs in os.walk(out) for f in fs if "tmp" in f]
    assert not left, left


@pytest.mark.xdist_group("adam_runs")
def test_a_start_where_every_flight_crashes_stops_in_one_line(tmp_path, monkeypatch, capsys):
    """Starting gains with which every held-out flight crashes: the command stops with exit
    status 2 and one line saying so, before any step, reports no tuned result and leaves the
    folder as it found it."""
    def crashed(self, gains):
        return dict(val_loss=1e9, val_diverged=self.s.val_samples, val_rmse=None, val_cvar95=None)

    monkeypatch.setattr(Run, "validate", crashed)
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        main(TINY_ARGS + ["--iters", "4", "--no-progress", "--out", str(out)])
    line = _last_line(capsys)
    assert e.value.code == 2 and "every one of the 2 held-out flights crashed" in line, line
    assert not [f for f in os.listdir(out) if not f.startswith(".")]     # nothing to resume, nothing left


@pytest.mark.xdist_group("adam_runs")    # the uninterrupted run reuses the programs the fixture compiled
def test_sigterm_then_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path):
    """python -m tuning.tune, 12 steps: SIGTERM after a checkpoint ends it with status 143, the
    history marked incomplete and a resume hint; resumed, it is killed with SIGKILL between two
    later checkpoints; resumed again, it finishes with the tuned gains and history of an
    uninterrupted run, bit for bit (one device each; the persistent compilation cache makes the
    later processes start warm). The uninterrupted run is the same command run in this process
    (one device too), so the comparison also holds across processes."""
    args = TINY_ARGS + ["--iters", "12", "--no-progress"]
    cut = tmp_path / "cut"
    a = _popen("tuning.tune", args + ["--out", str(cut)])
    _wait(a, lambda: _checkpoint_step(cut) >= 2, "a checkpoint after step 2")
    a.send_signal(signal.SIGTERM)
    out, err = a.communicate(timeout=300)
    assert a.returncode == 143, err[-3000:]
    assert "terminated (SIGTERM)" in err and f"--resume {cut}" in err, err[-2000:]
    hist = json.loads((cut / "history.json").read_text())
    assert hist[-1]["phase"] == "interrupted" and hist[-1]["complete"] is False
    assert not (cut / "tuned_gains.json").exists() and (cut / "best_gains.json").exists()
    step_at_term = hist[-1]["step"]
    b = _popen("tuning.tune", ["--resume", str(cut), "--no-progress"])
    _wait(b, lambda: _checkpoint_step(cut) >= step_at_term + 3, "three more checkpoints")
    b.send_signal(signal.SIGKILL)
    b.wait()
    c = _popen("tuning.tune", ["--resume", str(cut), "--no-progress"])
    out, err = c.communicate(timeout=600)
    assert c.returncode == 0, err[-3000:]
    ref = tmp_path / "ref"
    assert len(jax.devices()) == 1
    main(args + ["--out", str(ref)])
    assert (cut / "tuned_gains.json").read_bytes() == (ref / "tuned_gains.json").read_bytes()
    assert (cut / "best_gains.json").read_bytes() == (ref / "best_gains.json").read_bytes()
    strip = lambda f: [{k: v for k, v in h.items() if k != "elapsed"} for h in json.loads(f.read_text())]  # noqa: E731
    assert strip(cut / "history.json") == strip(ref / "history.json")


# -- compare

def test_compare_refuses_a_second_writer_another_run_and_foreign_folders(tmp_path, capsys):
    held = tmp_path / "held"
    held.mkdir()
    with lock_held_by_another_process(held):
        with pytest.raises(SystemExit):
            compare.main(CMP + ["--scenarios", "case2", "--out", str(held)])
        assert "another comparison is writing there (pid 4242 on testhost)" in _last_line(capsys)
    other = tmp_path / "other"
    other.mkdir()
    (other / "settings.json").write_text(json.dumps(dict(kind=compare.KIND, settings={})))
    before = (other / "settings.json").read_bytes()
    with pytest.raises(SystemExit):
        compare.main(CMP + ["--scenarios", "case2", "--out", str(other)])
    assert "holds another run" in _last_line(capsys)
    assert (other / "settings.json").read_bytes() == before
    tune_dir = tmp_path / "tune"
    tune_dir.mkdir()
    write_settings(str(tune_dir), TINY.to_dict())
    for folder, want in ((tune_dir, "holds a tuning run"), (tmp_path / "missing", "no such folder")):
        with pytest.raises(SystemExit):
            compare.main(["--resume", str(folder)])
        line = _last_line(capsys)
        assert want in line, line
    with pytest.raises(SystemExit):
        compare.main(["--resume", str(other), "--samples", "8"])
    assert "remove --samples" in _last_line(capsys)


def test_compare_interrupted_resumes_with_nothing_lost_and_survives_sigkill(tmp_path, monkeypatch):
    """Ctrl-C while the second scenario runs: comparison.json holds the first (complete: false),
    exit status 130; --resume reuses the finished scores (no rollout of the first scenario again)
    and completes. A process killed with SIGKILL after the first scenario, resumed, gives the same
    comparison, number for number."""
    args = CMP + ["--scenarios", "case2,circle"]
    out = tmp_path / "a"
    calls = []
    real_chunk = sweep._run_chunk

    def chunk(cfg, *a, **kw):
        calls.append(cfg.controller)
        if len(calls) == 3:                     # the circle's first entry
            raise KeyboardInterrupt
        return real_chunk(cfg, *a, **kw)

    monkeypatch.setattr(sweep, "_run_chunk", chunk)
    assert compare.main(args + ["--out", str(out)]) == 130
    part = json.loads((out / "comparison.json").read_text())
    assert part["complete"] is False and list(part["scenarios"]) == ["case2"]
    calls.clear()
    assert compare.main(["--resume", str(out)]) == 0
    assert len(calls) == 2                      # the circle's two entries only
    monkeypatch.setattr(sweep, "_run_chunk", real_chunk)
    done = json.loads((out / "comparison.json").read_text())
    assert done["complete"] is True and list(done["scenarios"]) == ["case2", "circle"]
    assert done["scenarios"]["case2"] == part["scenarios"]["case2"]
    b = tmp_path / "b"
    p = _popen("experiments.compare", args + ["--out", str(b)], devices=jax.device_count())
    first = b / "scores" / "0_case2"
    _wait(p, lambda: (b / "scores" / "1_circle").is_dir(), "the circle's scores folder")
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert len([f for _, _, fs in os.walk(first) for f in fs if f.endswith(".npz") and not f.startswith(".")]) == 2
    q = _popen("experiments.compare", ["--resume", str(b)], devices=jax.device_count())
    _, err = q.communicate(timeout=600)
    assert q.returncode == 0, err[-3000:]
    again = json.loads((b / "comparison.json").read_text())
    for s in ("case2", "circle"):
        assert again["scenarios"][s]["entries"] == done["scenarios"][s]["entries"], s


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_compare_signalled_while_compiling_exits_cleanly(tmp_path, sig, code):
    """The signal lands while the first scenario traces and compiles (no persistent cache):
    exit status 130 / 143 with a resume hint, no traceback and no segmentation fault."""
    p = _popen("experiments.compare", CMP + ["--scenarios", "case2,circle", "--no-compile-cache", "--out",
                                             str(tmp_path / "c")])
    _wait(p, lambda: (tmp_path / "c" / "settings.json").exists(), "settings.json")
    time.sleep(1.0)
    p.send_signal(sig)
    out, err = p.communicate(timeout=300)
    assert p.returncode == code, (p.returncode, err[-3000:])
    assert "Traceback" not in err and "Segmentation" not in err, err[-3000:]
    assert f"--resume {tmp_path / 'c'}" in err
    assert json.loads((tmp_path / "c" / "comparison.json").read_text())["complete"] is False


def test_sweep_and_compare_resume_refuse_what_is_not_theirs(tmp_path, capsys):
    """The sweep's and the comparison's --resume share one reader (``ftcjax.cli.resumed_args``):
    a tuning run's folder, the other command's folder, a damaged settings.json, a file, a missing
    folder and a folder with no settings are each refused in one line (exit 2) saying what is
    there; nothing in the folders changes."""
    folders = {}
    for name, body in (("tune", json.dumps(dict(kind="tuning.tune", format=2, settings={}))),
                       ("cmp", json.dumps(dict(kind="experiments.compare", settings={}))),
                       ("mc", json.dumps(dict(kind="experiments.monte_carlo", settings={}))),
                       ("damaged", '{"kind": "experiments.monte_carlo", "sett')):
        (tmp_path / name).mkdir()
        (tmp_path / name / "settings.json").write_text(body)
        folders[name] = tmp_path / name
    (tmp_path / "bare").mkdir()
    (tmp_path / "afile").write_text("x")
    common = [("tune", "holds a tuning run (tuning.tune)"), ("damaged", "is damaged (not valid JSON"),
              ("afile", "is a file"), ("absent", "no such folder"), ("bare", "no settings.json there")]
    for command, own, other, other_says in ((monte_carlo, "a Monte Carlo sweep", "cmp", "holds a comparison"),
                                            (compare, "a comparison", "mc", "holds a Monte Carlo sweep")):
        for name, want in common + [(other, other_says)]:
            with pytest.raises(SystemExit) as e:
                command.main(["--resume", str(tmp_path / name)])
            line = _last_line(capsys)
            assert e.value.code == 2 and want in line, (command.__name__, name, line)
            if "holds" in want:
                assert f"not {own}" in line, line
    assert sorted(os.listdir(tmp_path / "mc")) == ["settings.json"]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")   # the swallowed exception
@pytest.mark.parametrize("sig, exc", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)])
def test_an_interrupt_python_swallowed_is_raised_at_the_next_safe_point(sig, exc):
    """Python drops an exception raised inside a garbage-collector callback ("Exception ignored
    in ..."), as it did for a Ctrl-C that landed in XLA's gc callback while a comparison compiled:
    the command then ran to the end. The commands' handlers record each signal, and the next safe
    point (a progress update, a tuner step) raises it again; the restore puts the old handlers back."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    hook_before, reported = sys.unraisablehook, []
    sys.unraisablehook = lambda u: reported.append(type(u.exc_value).__name__)   # what Python would print
    signal.signal(signal.SIGINT, signal.default_int_handler)
    restore = handle_sigterm()
    handler = signal.getsignal(sig)
    fired = []

    def in_gc(phase, info):
        if phase == "start" and not fired:
            fired.append(True)
            handler(sig, None)                       # the exception it raises is swallowed here
        elif phase == "start" and len(fired) == 1:
            fired.append(True)
            raise ValueError("another error dropped in a callback")

    gc.callbacks.append(in_gc)
    try:
        gc.collect()
        gc.collect()
        assert len(fired) == 2
        # the interrupt is not reported as an error ("Exception ignored in ..."), being raised again
        # below; any other dropped exception still reaches the hook before
        assert reported == ["ValueError"], reported
        with pytest.raises(exc):
            Progress(2, "x").update()
        raise_if_interrupted()                       # raised once, then forgotten
    finally:
        gc.callbacks.remove(in_gc)
        restore()
        restored_hook = sys.unraisablehook
        sys.unraisablehook = hook_before
        for s, h in before.items():
            signal.signal(s, h)
    assert signal.getsignal(signal.SIGTERM) is before[signal.SIGTERM]
    assert restored_hook is not hook_before and restored_hook.__name__ == "<lambda>"     # the recorder, back
