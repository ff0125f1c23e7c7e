"""emu_mjx.files' checked readers: every damaged file one `FileError` naming it and the
problem, on one line; a good file read back as written. (A separate file from
test_files.py, whose test count `emu test`'s own test checks.)"""

import os

import numpy as np
import pytest

from emu_mjx.files import FileError, atomic_write_json, read_json, read_npz, read_parquet, read_parquet_schema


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
