"""Stepfield terrain: the built block grid, :class:`Terrain`, and :func:`build_terrain`.

The parts live in their own modules: specifications, the corridor, the bounds and the
registry of terrain kinds in `emu_mjx.terrain_specs`; the built-in kinds' constructors
and block generators in `emu_mjx.stepfields`; height grids from files in
`emu_mjx.height_files`. Their public names are importable from here too (as before the
split); new code imports them from the package, ``from emu_mjx import ...``.

World layout
------------
All terrain is square blocks (the wooden posts of a NIST-style stepfield) on one
regular grid; the ground is flat at z = 0 everywhere outside the grid. World +x is the
corridor's desired direction of travel, +y is to the robot's left, z is up.

A built :class:`Terrain` always has its grid corner ``origin`` at world (0, 0) and
covers, along x::

    x = 0 ........ flat_before | field 1 | field 2 | field 3 | flat_after ........ end
        ^ start pose at x = flat_before / 2            far end x_end = end - flat_after / 2

With the defaults (three 1.1 x 1.1 m fields of 10 cm blocks, 1 m of flat ground before
and after) that is:

- fields at x in [1.0, 2.1), [2.1, 3.2), [3.2, 4.3); flat ground elsewhere, grid
  x in [0, 5.3), y in [0, 1.1) (the flat ends are zero-height blocks *inside* the grid,
  so the physics height field and the sensed height grid cover the whole corridor);
- corridor y in [0, 1.1] (the fields' width), ``x_start = 0.5`` (the start line, through
  the start pose) and ``x_end = 4.8`` (the far end: the robot's centre there puts the
  whole robot on the flat ground past the last field);
- start pose (x, y, yaw) = (0.5, 0.55, 0.0): centred, facing +x, on flat ground.

A single field (flat, stepfield, irregular or grid) is laid out the same way with one
field between the flat ends. Flat lengths that are not whole blocks are rounded up to
whole blocks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from emu_mjx.height_files import MAX_CSV_BYTES, grid_spec_from_file
from emu_mjx.stepfields import (
    flat_spec,
    irregular_spec,
    primary_pattern,
    random_sequence_specs,
    rubble_heights,
    sequence_spec,
    stepfield_spec,
)
from emu_mjx.terrain_specs import (
    EPS,
    MAX_BLOCK_WIDTH,
    MAX_BLOCKS,
    MAX_EXTENT,
    MAX_HEIGHT,
    MAX_LEVELS,
    MAX_SEED,
    MAX_SENSED_CELLS,
    MAX_SEQUENCES,
    MIN_BLOCK_WIDTH,
    MULTIPLE_TOL,
    PATTERNS,
    TERRAIN_KINDS,
    Corridor,
    TerrainKind,
    TerrainSpec,
    check_finite,
    check_heights_array,
    field_kind_names,
    whole_blocks,
)

__all__ = [
    "MAX_BLOCK_WIDTH", "MAX_BLOCKS", "MAX_CSV_BYTES", "MAX_EXTENT", "MAX_HEIGHT", "MAX_LEVELS", "MAX_SEED",
    "MAX_SENSED_CELLS", "MAX_SEQUENCES", "MIN_BLOCK_WIDTH", "PATTERNS", "TERRAIN_KINDS",
    "Corridor", "Terrain", "TerrainKind", "TerrainSpec",
    "build_terrain", "field_blocks", "flat_spec", "grid_spec_from_file", "irregular_spec", "primary_pattern",
    "random_sequence_specs", "rubble_heights", "sequence_spec", "stepfield_spec",
]


# --------------------------------------------------------------------------------------
# Terrain
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Terrain:
    """A built terrain: block top heights on a regular grid.

    Attributes:
        blocks: (ny, nx) float32, block top heights in m, >= 0, finite, read-only.
            ``blocks[i, j]`` covers x in [x0 + j*bw, x0 + (j+1)*bw),
            y in [y0 + i*bw, y0 + (i+1)*bw), with (x0, y0) = ``origin``.
        block_width: m, side of one square block; also the physics cell.
        origin: world (x, y) in m of the corner of ``blocks[0, 0]``.
        corridor: the navigation corridor.
        start: default robot start pose (x m, y m, yaw rad), on flat ground.
        spec: the spec it was built from.
        fields_x: m, the [x_begin, x_end) world x range of each field, in order.
    """

    blocks: np.ndarray
    block_width: float
    origin: tuple[float, float]
    corridor: Corridor
    start: tuple[float, float, float]
    spec: TerrainSpec
    fields_x: tuple[tuple[float, float], ...] = field(default=())

    def __post_init__(self) -> None:
        b = check_heights_array(self.blocks, "Terrain.blocks").astype(np.float32)
        b.flags.writeable = False
        object.__setattr__(self, "blocks", b)
        check_finite(self.block_width, "Terrain.block_width", positive=True)
        object.__setattr__(self, "block_width", float(self.block_width))
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))
        object.__setattr__(self, "start", tuple(float(v) for v in self.start))

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) blocks."""
        return self.blocks.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """World (x_min, x_max, y_min, y_max) in m covered by the grid."""
        ny, nx = self.blocks.shape
        x0, y0 = self.origin
        return (x0, x0 + nx * self.block_width, y0, y0 + ny * self.block_width)

    def height_at(self, x: Any, y: Any) -> np.ndarray:
        """Terrain height at world points: the top of the block containing (x, y).

        Args:
            x, y: m, world coordinates, any broadcastable shapes.
        Returns:
            float32 array of the broadcast shape, m; 0 outside the grid.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        ny, nx = self.blocks.shape
        j = np.floor((x - self.origin[0]) / self.block_width + EPS)
        i = np.floor((y - self.origin[1]) / self.block_width + EPS)
        j, i = np.broadcast_arrays(j, i)
        inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)  # NaN compares False
        ii = np.where(inside, i, 0).astype(np.intp)
        jj = np.where(inside, j, 0).astype(np.intp)
        return np.where(inside, self.blocks[ii, jj], np.float32(0.0)).astype(np.float32)

    def height_grid(self, resolution: float) -> tuple[np.ndarray, tuple[float, float]]:
        """The terrain sampled on a finer square grid for sensing.

        Args:
            resolution: m, cell side of the returned grid (e.g. 0.01 or 0.005); must
                divide ``block_width`` into a whole number of cells.
        Returns:
            (grid, origin): grid (my, mx) float32 heights in m, with
            my = ny * block_width / resolution (likewise mx); origin is world (x, y) of
            the corner of cell [0, 0] (the same corner as ``blocks[0, 0]``).
        """
        check_finite(resolution, "height_grid.resolution", positive=True)
        ratio = self.block_width / float(resolution)
        r = int(round(ratio))
        if r < 1 or abs(ratio - r) > MULTIPLE_TOL * max(1.0, ratio):
            raise ValueError(
                f"height_grid.resolution: expected a cell size that divides the block width "
                f"{self.block_width} m into whole cells, got {resolution} m "
                f"({ratio:.6g} cells per block)"
            )
        if self.blocks.size * r * r > MAX_SENSED_CELLS:
            raise ValueError(
                f"height_grid.resolution: {resolution} m cells would make {self.blocks.size * r * r} cells; "
                f"at most MAX_SENSED_CELLS = {MAX_SENSED_CELLS}"
            )
        grid = np.repeat(np.repeat(self.blocks, r, axis=0), r, axis=1)
        return grid.astype(np.float32), self.origin


# --------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------


def field_blocks(spec: TerrainSpec) -> np.ndarray:
    """Block heights of one field (not a sequence), without flat ends: its kind's
    ``TerrainKind.blocks``.

    Returns:
        (spec.ny, spec.nx) float64 heights in m.
    """
    kind = TERRAIN_KINDS.get(spec.kind)
    if kind is None or kind.blocks is None:
        raise ValueError(f"TerrainSpec.kind: expected one of {field_kind_names()} for a field, got {spec.kind!r}")
    return kind.blocks(spec)


def build_terrain(spec: TerrainSpec) -> Terrain:
    """Build a spec into blocks, corridor and start pose (layout: see module docstring)."""
    if not isinstance(spec, TerrainSpec):
        raise ValueError(f"build_terrain.spec: expected a TerrainSpec, got {type(spec).__name__}")
    bw = spec.block_width
    fields_ = spec.fields or (spec,)  # only a sequence has fields (TerrainSpec's checks)
    parts = [field_blocks(f) for f in fields_]
    ny = parts[0].shape[0]
    n_before = whole_blocks(spec.flat_before, bw, "TerrainSpec.flat_before", round_up=True)
    n_after = whole_blocks(spec.flat_after, bw, "TerrainSpec.flat_after", round_up=True)
    blocks = np.concatenate(
        [np.zeros((ny, n_before))] + parts + [np.zeros((ny, n_after))], axis=1
    )
    # Positions from whole block counts, rounded to 1 nm, so 4.8 is 4.8 not 4.800000000000001.
    fields_x, n = [], n_before
    for p in parts:
        fields_x.append((_m(n * bw), _m((n + p.shape[1]) * bw)))
        n += p.shape[1]
    nx_total = blocks.shape[1]
    width = _m(ny * bw)
    x_start = _m(n_before * bw / 2.0)
    x_end = _m((nx_total - n_after / 2.0) * bw)
    return Terrain(
        blocks=blocks.astype(np.float32),
        block_width=bw,
        origin=(0.0, 0.0),
        corridor=Corridor(x_start=x_start, x_end=x_end, y_min=0.0, y_max=width),
        start=(x_start, _m(width / 2.0), 0.0),
        spec=spec,
        fields_x=tuple(fields_x),
    )


def _m(v: float) -> float:
    """m, rounded to 1 nm."""
    return round(float(v), 9)
