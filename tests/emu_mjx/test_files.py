"""emu_mjx.files: the one write-then-rename helper."""

import json
import os
import stat

import numpy as np
import pytest

from emu_mjx.files import FILE_MODE, atomic_target, atomic_write, atomic_write_json


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_written_files_are_0644_and_complete(tmp_path):
    p = atomic_write(tmp_path / "sub" / "a.txt", "héllo\n")
    assert open(p, encoding="utf-8").read() == "héllo\n" and _mode(p) == FILE_MODE == 0o644
    q = atomic_write_json(tmp_path / "b.json", {"x": np.arange(3), "y": np.float32(1.5)})
    assert json.load(open(q)) == {"x": [0, 1, 2], "y": 1.5} and _mode(q) == 0o644
    assert sorted(os.listdir(tmp_path)) == ["b.json", "sub"]  # no temporary left behind


def test_json_matches_json_dump(tmp_path):
    obj = {"b": [1, 2.5], "a": {"n": None}}
    atomic_write_json(tmp_path / "c.json", obj)
    assert (tmp_path / "c.json").read_text() == json.dumps(obj, indent=1)


def test_a_failed_write_leaves_the_old_file(tmp_path):
    target = tmp_path / "d.bin"
    atomic_write(target, b"old")
    with pytest.raises(RuntimeError):
        with atomic_target(target) as tmp:
            assert os.path.dirname(tmp) == str(tmp_path) and tmp.endswith(".bin")
            open(tmp, "wb").write(b"half")
            raise RuntimeError("writer died")
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["d.bin"]
