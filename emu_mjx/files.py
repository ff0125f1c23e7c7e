"""Write-then-rename: the one way every package of the project writes a file.

A reader never sees half a file: the content goes to a temporary name in the target's
folder (same file system, so the rename is atomic), is flushed to disk, gets the mode a
user expects of an output file (0644: readable by everyone, unlike ``mkstemp``'s 0600),
and is renamed over the target. On any error the temporary file is removed and the
target is left as it was.

It sits in the lowest package (`emu_mjx`), so `search` and `cloning` can use it without
reaching up the data flow.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from typing import Iterator

__all__ = ["FILE_MODE", "atomic_target", "atomic_write", "atomic_write_json", "read_versioned_table"]

FILE_MODE = 0o644


@contextlib.contextmanager
def atomic_target(path, *, mode: int = FILE_MODE) -> Iterator[str]:
    """Yield a temporary path beside ``path``; rename it to ``path`` when the block ends.

    For writers that want a file name (pyarrow, matplotlib, rerun): write the whole file
    to the yielded path inside the ``with`` block. Missing parent folders are created.
    The yielded name keeps ``path``'s extension (some writers choose a format by it).
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    base = os.path.basename(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{base}.", suffix=f".tmp{os.path.splitext(base)[1]}")
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def atomic_write(path, data: str | bytes, *, mode: int = FILE_MODE) -> str:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns ``path``."""
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    with atomic_target(path, mode=mode) as tmp:
        with open(tmp, "wb") as f:
            f.write(raw)
    return os.fspath(path)


def _json_default(o):
    return o.tolist() if hasattr(o, "tolist") else str(o)


def atomic_write_json(path, obj, *, indent: int | None = 1, sort_keys: bool = False, mode: int = FILE_MODE) -> str:
    """Write ``obj`` as JSON (numpy arrays and scalars as lists / numbers, anything else
    unknown as its ``str``) to ``path`` atomically; returns ``path``."""
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, default=_json_default)
    return atomic_write(path, text, mode=mode)


def read_json(path):
    """The JSON value in the file at `path` (the counterpart of `atomic_write_json`)."""
    with open(path) as f:
        return json.load(f)


def read_versioned_table(path, prefix: str, fmt: str, version: int, who: str):
    """Read a Parquet file whose schema metadata names its format and version
    (``<prefix>.format``, ``<prefix>.version``); returns (table, metadata dict of str).
    A clear ValueError (naming `who` and the file) for an unreadable file or another
    format or version. Shared by the trace, dataset and robot-log readers."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises several types for a bad file
        raise ValueError(f"{who}: {path!r} is not a readable Parquet file: {e}") from e
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    if meta.get(f"{prefix}.format") != fmt:
        raise ValueError(f"{who}: {path!r}: expected format {fmt!r}, got {meta.get(prefix + '.format')!r}")
    if meta.get(f"{prefix}.version") != str(version):
        raise ValueError(f"{who}: {path!r}: expected {prefix.split('.')[-1]} version {version}, "
                         f"got {meta.get(prefix + '.version')!r}")
    return table, meta
