"""Write-then-rename: the one way every package of the project writes a file.

A reader never sees half a file: the content goes to a temporary name in the target's
folder (same file system, so the rename is atomic), is flushed to disk, gets the mode a
user expects of an output file (0644: readable by everyone, unlike ``mkstemp``'s 0600),
and is renamed over the target. On any error the temporary file is removed and the
target is left as it was.

The checked readers (`read_json`, `read_npz`, `read_parquet`, `read_parquet_schema`) are the
other half: every file a command reads back (its own earlier output, or a run folder it is
pointed at) goes through one of them, and every way the file can be wrong (missing,
truncated, not the format, a JSON value of the wrong type, a missing key or column) is one
`FileError` (a ValueError) naming the file and the problem, which the CLI prints in one line.

It sits in the lowest package (`emu_mjx`), so `search` and `cloning` can use it without
reaching up the data flow.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from typing import Iterator

__all__ = ["FILE_MODE", "FileError", "atomic_target", "atomic_write", "atomic_write_json", "read_json", "read_npz",
           "read_parquet", "read_parquet_schema", "read_versioned_table"]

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


class FileError(ValueError):
    """A file that does not read as what it should be: ``path`` and ``problem`` (one line);
    its message is ``"<path>: <problem>"``."""

    def __init__(self, path, problem: str):
        self.path, self.problem = os.fspath(path), " ".join(str(problem).split())[:300]
        super().__init__(f"{self.path}: {self.problem}")


_JSON_TYPES = {dict: "a JSON object", list: "a JSON array"}


def _why(e: BaseException) -> str:
    """One line for an exception a reader caught: its kind and the start of its message."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return f"{type(e).__name__}: {str(e)[:160]}" if str(e) else type(e).__name__


def _missing(what: str, names) -> str:
    names = list(names)
    return f"missing {what} {', '.join(map(repr, names[:5]))}{' ...' if len(names) > 5 else ''}"


def read_json(path, kind: type | None = None, keys=()):
    """The JSON value in the file at `path` (the counterpart of `atomic_write_json`).

    kind: dict or list, the type the value must have; keys: names a dict must hold.
    `FileError` naming the file for a missing or unreadable file, text that is not JSON
    (truncated, empty, not UTF-8) or a value of another type or without a key."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise FileError(path, f"not a readable JSON file ({_why(e)})") from None
    if kind is None and keys:
        kind = dict
    if kind is not None and not isinstance(doc, kind):
        raise FileError(path, f"expected {_JSON_TYPES.get(kind, kind.__name__)}, got {type(doc).__name__}")
    lost = [k for k in keys if k not in doc]
    if lost:
        raise FileError(path, _missing("key", lost))
    return doc


def read_npz(path, keys=(), optional=()) -> dict:
    """The arrays of the .npz file at `path` ({name: ndarray}, read whole, no pickles):
    ``keys`` (each must be there) and those of ``optional`` it holds; every array when both
    are empty. `FileError` naming the file for a missing, truncated or non-zip file, a
    member that is not an array and a missing key."""
    import zipfile
    import zlib

    import numpy as np

    try:
        z = np.load(path, allow_pickle=False)
        if not hasattr(z, "files"):  # a .npy file (np.load gives its array) under an .npz name
            raise FileError(path, "a single .npy array, not an .npz archive")
        with z:
            lost = [k for k in keys if k not in z.files]
            if lost:
                raise FileError(path, _missing("array", lost) + f" (it holds {', '.join(z.files[:8]) or 'none'})")
            want = [k for k in (*keys, *optional) if k in z.files] if keys or optional else z.files
            return {k: z[k] for k in want}
    except FileError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error, RuntimeError, TypeError) as e:
        raise FileError(path, f"not a readable .npz file ({_why(e)})") from None


def read_parquet(path, columns=()):
    """The `pyarrow.Table` of the Parquet file at `path`; ``columns``: names it must hold.
    `FileError` naming the file for a missing, truncated or non-Parquet file and a missing column."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises several types (ArrowInvalid, OSError, ...) for a bad file
        raise FileError(path, f"not a readable Parquet file ({_why(e)})") from None
    lost = [c for c in columns if c not in table.schema.names]
    if lost:
        raise FileError(path, _missing("column", lost))
    return table


def read_parquet_schema(path):
    """The `pyarrow.Schema` of the Parquet file at `path` (its footer only); `FileError` as
    `read_parquet`."""
    import pyarrow.parquet as pq

    try:
        return pq.read_schema(path)
    except Exception as e:  # as read_parquet
        raise FileError(path, f"not a readable Parquet file ({_why(e)})") from None


def read_versioned_table(path, prefix: str, fmt: str, version: int, who: str):
    """Read a Parquet file whose schema metadata names its format and version
    (``<prefix>.format``, ``<prefix>.version``); returns (table, metadata dict of str).
    A clear ValueError (naming `who` and the file) for an unreadable file or another
    format or version. Shared by the trace, dataset and robot-log readers."""
    try:
        table = read_parquet(path)
    except FileError as e:
        raise FileError(path, f"{who}: {e.problem}") from None
    meta = {k.decode(errors="replace"): v.decode(errors="replace") for k, v in (table.schema.metadata or {}).items()}
    if meta.get(f"{prefix}.format") != fmt:
        raise FileError(path, f"{who}: expected format {fmt!r}, got {meta.get(prefix + '.format')!r}")
    if meta.get(f"{prefix}.version") != str(version):
        raise FileError(path, f"{who}: expected {prefix.split('.')[-1]} version {version}, "
                         f"got {meta.get(prefix + '.version')!r}")
    return table, meta
