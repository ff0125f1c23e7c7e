"""emu_mjx.files: the one write-then-rename helper, and the checked readers (every damaged
file one `FileError` naming it and the problem)."""

import json
import os
import stat

import numpy as np
import pytest

from emu_mjx.files import (
    FILE_MODE,
    FileError,
    atomic_target,
    atomic_write,
    atomic_write_json,
    read_json,
    read_npz,
    read_parquet,
    read_parquet_schema,
)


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


def _damaged(tmp_path):
    """(file, reader call, what the message must say) for each way a file can be wrong."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    good = {"controller": np.array("x"), "steps": np.arange(3)}
    np.savez(tmp_path / "good.npz", **good)
    raw = (tmp_path / "good.npz").read_bytes()
    (tmp_path / "half.npz").write_bytes(raw[: len(raw) // 2])
    np.savez(tmp_path / "other.npz", a=np.arange(3))  # a zip of other arrays
    np.save(tmp_path / "single.npy", np.arange(3))
    os.replace(tmp_path / "single.npy", tmp_path / "single.npz")  # one .npy named .npz
    np.savez(tmp_path / "pickled.npz", controller=np.array([{"a": 1}], dtype=object), steps=np.arange(3))
    (tmp_path / "text.npz").write_text("not a zip")
    (tmp_path / "list.json").write_text("[]")
    (tmp_path / "half.json").write_text('{"a": [1, 2')
    (tmp_path / "empty.json").write_text("")
    (tmp_path / "latin.json").write_bytes(b'{"a": "\xff"}')
    (tmp_path / "nokey.json").write_text('{"b": 1}')
    pq.write_table(pa.table({"a": [1, 2]}), tmp_path / "t.parquet")
    (tmp_path / "half.parquet").write_bytes((tmp_path / "t.parquet").read_bytes()[:40])
    (tmp_path / "text.parquet").write_text("hello, I am text")
    keys = ("controller", "steps")
    return [
        ("missing.npz", lambda p: read_npz(p, keys), "not a readable .npz file (No such file or directory)"),
        ("half.npz", lambda p: read_npz(p, keys), "not a readable .npz file (BadZipFile"),
        ("other.npz", lambda p: read_npz(p, keys), "missing array 'controller', 'steps' (it holds a)"),
        ("single.npz", lambda p: read_npz(p, keys), "a single .npy array, not an .npz archive"),
        ("pickled.npz", lambda p: read_npz(p, keys), "not a readable .npz file (ValueError: Object arrays"),
        ("text.npz", lambda p: read_npz(p, keys), "not a readable .npz file"),
        ("missing.json", read_json, "not a readable JSON file (No such file or directory)"),
        ("list.json", lambda p: read_json(p, dict), "expected a JSON object, got list"),
        ("half.json", read_json, "not a readable JSON file (JSONDecodeError"),
        ("empty.json", read_json, "not a readable JSON file (JSONDecodeError"),
        ("latin.json", read_json, "not a readable JSON file (UnicodeDecodeError"),
        ("nokey.json", lambda p: read_json(p, keys=("a",)), "missing key 'a'"),
        ("list.json", lambda p: read_json(p, keys=("a",)), "expected a JSON object, got list"),
        ("t.parquet", lambda p: read_parquet(p, ("a", "action")), "missing column 'action'"),
        ("half.parquet", read_parquet, "not a readable Parquet file (ArrowInvalid"),
        ("text.parquet", read_parquet, "not a readable Parquet file (ArrowInvalid"),
        ("text.parquet", read_parquet_schema, "not a readable Parquet file (ArrowInvalid"),
        ("missing.parquet", read_parquet, "not a readable Parquet file"),
    ]


def test_every_damaged_file_is_one_file_error_naming_it(tmp_path):
    cases = _damaged(tmp_path)
    for name, read, want in cases:
        path = str(tmp_path / name)
        with pytest.raises(FileError) as e:
            read(path)
        msg = str(e.value)
        assert isinstance(e.value, ValueError) and e.value.path == path, (name, msg)
        assert msg.startswith(f"{path}: ") and want in msg and "\n" not in msg, (name, msg)


def test_the_readers_return_what_was_written(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    np.savez(tmp_path / "g.npz", a=np.arange(3), b=np.array(["x", "y"]), c=np.ones((2, 2)))
    z = read_npz(tmp_path / "g.npz", ("a", "b"), ("c", "absent"))
    assert sorted(z) == ["a", "b", "c"] and z["b"].tolist() == ["x", "y"] and z["a"].tolist() == [0, 1, 2]
    assert sorted(read_npz(tmp_path / "g.npz")) == ["a", "b", "c"]  # no keys: every array
    atomic_write_json(tmp_path / "g.json", {"a": [1, 2], "b": None})
    assert read_json(tmp_path / "g.json", dict, ("a", "b")) == {"a": [1, 2], "b": None}
    atomic_write_json(tmp_path / "l.json", [1, 2])
    assert read_json(tmp_path / "l.json", list) == [1, 2]
    t = pa.table({"a": [1, 2], "s": ["x", "y"]})
    pq.write_table(t, tmp_path / "g.parquet")
    assert read_parquet(tmp_path / "g.parquet", ("a", "s")).equals(t)
    assert read_parquet_schema(tmp_path / "g.parquet").names == ["a", "s"]
