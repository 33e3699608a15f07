"""The one atomic writer (ftcjax.files): a reader sees the old file or the new one, never a part,
and a failed write leaves the old file as it was and no temporary behind."""

import json
import os

import numpy as np
import pytest

from ftcjax.files import atomic_path, save_npz, temporary_name, write_json


def test_write_json_replaces_whole_and_makes_the_folder(tmp_path):
    p = tmp_path / "new" / "r.json"
    write_json(str(p), {"a": 1})
    write_json(str(p), {"a": [1.5, 2.5]})
    assert json.loads(p.read_text()) == {"a": [1.5, 2.5]}
    assert os.listdir(p.parent) == ["r.json"]


@pytest.mark.parametrize("error", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, error):
    p = tmp_path / "r.json"
    write_json(str(p), {"old": True})
    with pytest.raises(type(error)):
        with atomic_path(str(p)) as tmp:
            with open(tmp, "w") as fh:
                fh.write('{"new": tr')                 # half written when the error comes
            raise error
    assert json.loads(p.read_text()) == {"old": True}
    assert os.listdir(tmp_path) == ["r.json"]


def test_npz_keeps_its_extension_through_the_temporary(tmp_path):
    """np.savez appends .npz to a name without it; the temporary keeps the extension last, so the
    file renamed into place is the one written."""
    p = str(tmp_path / "chunk.npz")
    assert temporary_name(p) == str(tmp_path / ".chunk.tmp.npz")
    save_npz(p, x=np.arange(4.0))
    np.testing.assert_array_equal(np.load(p)["x"], np.arange(4.0))
    assert os.listdir(tmp_path) == ["chunk.npz"]
