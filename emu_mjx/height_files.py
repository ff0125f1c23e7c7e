"""Height grids from files: a user's own terrain (e.g. a scanned physical stepfield) as a
"grid" `emu_mjx.terrain_specs.TerrainSpec`.

Bounds: a ``.npy`` file's header (dtype, shape) is checked against the spec bounds
(`emu_mjx.terrain_specs`, "Bounds") and against the file's size before its data is read;
a CSV file may be at most ``MAX_CSV_BYTES`` (64 MiB).
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np

from emu_mjx.terrain_specs import MAX_BLOCKS, TerrainSpec

MAX_CSV_BYTES = 64 << 20


def grid_spec_from_file(
    path: str | os.PathLike,
    cell: float,
    *,
    flat_before: float = 1.0,
    flat_after: float = 1.0,
) -> TerrainSpec:
    """Import a user's own height grid, e.g. to model a physical stepfield.

    Args:
        path: ``.npy`` (2-D array) or ``.csv`` / ``.txt`` (comma-separated, '#' comments)
            of block heights in m; rows = y (row 0 at the lowest y), columns = x.
        cell: m, side of one cell (the block width).
    Returns:
        a "grid" spec; the grid is laid out between flat ends like any single field.

    A ``.npy`` file's header is read first (``numpy.lib.format``, nothing else): its dtype
    must be floating point, its shape 2-D within the bounds, and the file exactly as long as
    the header says; only then is the array loaded. ValueError names the file and what is
    wrong (module docstring, "Bounds").
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npy":
        arr = _read_npy_grid(path)
    elif ext in (".csv", ".txt"):
        arr = _read_csv_grid(path)
    else:
        raise ValueError(f"grid_spec_from_file.path: expected a .npy or .csv file, got {path!r}")
    return TerrainSpec(
        kind="grid", block_width=cell, heights=arr,  # type: ignore[arg-type]
        flat_before=flat_before, flat_after=flat_after,
    )


def _read_npy_grid(path: str) -> np.ndarray:
    """The 2-D floating-point array of a .npy file, its header checked before the data is read."""
    fmt = np.lib.format
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            version = fmt.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise ValueError(f"unsupported .npy format version {version}")
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, _, dtype = read(f)
            offset = f.tell()
    except Exception as e:  # numpy's header parser raises ValueError, SyntaxError, TokenError ... for damage
        raise ValueError(f"grid_spec_from_file.path: expected a readable .npy array, {path!r}: "
                         f"{type(e).__name__}: {e}") from None
    where = f"grid_spec_from_file.path {path!r}: TerrainSpec.heights"
    if dtype.kind != "f":
        raise ValueError(f"{where}: expected a floating-point array of heights in m, got dtype {dtype}")
    if len(shape) != 2:
        raise ValueError(f"{where}: expected a 2-D grid (rows = y, columns = x), got shape {shape}")
    cells = math.prod(shape)
    if cells > MAX_BLOCKS:
        raise ValueError(f"{where}: the header says {shape[0]} x {shape[1]} = {cells} cells; at most "
                         f"MAX_BLOCKS = {MAX_BLOCKS}")
    if size - offset != cells * dtype.itemsize:
        raise ValueError(f"{where}: the header says {shape[0]} x {shape[1]} {dtype} ({cells * dtype.itemsize} "
                         f"bytes of data), the file holds {size - offset} bytes: truncated or damaged")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"grid_spec_from_file.path: expected a readable .npy array, {path!r}: {e}") from None


def _read_csv_grid(path: str) -> np.ndarray:
    """The numbers of a comma-separated text file (at most MAX_CSV_BYTES) as a 2-D float64 array."""
    try:
        size = os.path.getsize(path)
        if size > MAX_CSV_BYTES:
            raise ValueError(f"{size} bytes, at most MAX_CSV_BYTES = {MAX_CSV_BYTES}")
        with warnings.catch_warnings():  # an empty file: the grid check below names it
            warnings.simplefilter("ignore", UserWarning)
            return np.loadtxt(path, delimiter=",", ndmin=2, dtype=np.float64)
    except (OSError, ValueError) as e:  # UnicodeDecodeError (a binary file) is a ValueError
        raise ValueError(
            f"grid_spec_from_file.path: expected a rectangular CSV of numbers, {path!r}: {e}"
        ) from None
