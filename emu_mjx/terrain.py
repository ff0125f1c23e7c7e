"""Stepfield terrain: specifications, generators and the built block grid.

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

Bounds: a spec is refused (ValueError naming the field) before anything is allocated
when the terrain it describes would exceed these (module constants): block width in
[``MIN_BLOCK_WIDTH``, ``MAX_BLOCK_WIDTH``] = [1 mm, 10 m]; the built grid, flat ends
included, at most ``MAX_BLOCKS`` (1,000,000) blocks and ``MAX_EXTENT`` (1000 m) along x
and along y; block heights finite, in [0, ``MAX_HEIGHT``] = [0, 10 m] (random fields:
``height_unit`` x the highest level); ``levels`` and ``pattern_level`` at most
``MAX_LEVELS`` (10,000); seeds at most ``MAX_SEED`` (2**63 - 1, an int64 column). A height
grid holds real numbers only: a floating-point array (float16/32/64), or lists of JSON /
Python numbers; bool, integer, complex, string, object and datetime arrays are refused (an
integer array is more likely pixel values or millimetres than metres). A ``.npy`` file's
header (dtype, shape) is checked against these bounds and against the file's size before
its data is read; a CSV file may be at most ``MAX_CSV_BYTES`` (64 MiB). ``height_grid``
makes at most ``MAX_SENSED_CELLS`` (10**8) cells.

Randomness: a stepfield's block heights come from
``numpy.random.Generator(numpy.random.PCG64(seed))``; the same seed always gives the
same field. Derived seeds (the fields of a random sequence, many sequences from one
seed) come from ``numpy.random.SeedSequence(seed).spawn``, so different top-level seeds
give independent, reproducible seed sets.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

KINDS = ("flat", "stepfield", "irregular", "sequence", "grid")
FIELD_KINDS = ("flat", "stepfield", "irregular", "grid")
PATTERNS = ("rails", "pillars", "steps", "ramp", "diagonal")

# Bounds (module docstring, "Bounds").
MIN_BLOCK_WIDTH = 0.001  # m
MAX_BLOCK_WIDTH = 10.0  # m
MAX_BLOCKS = 1_000_000  # blocks of a built grid, flat ends included
MAX_EXTENT = 1000.0  # m, a built grid's length and its width
MAX_HEIGHT = 10.0  # m
MAX_LEVELS = 10_000
MAX_SEED = 2**63 - 1
MAX_SEQUENCES = 1_000_000  # random_sequence_specs(n)
MAX_CSV_BYTES = 64 << 20
MAX_SENSED_CELLS = 10**8  # Terrain.height_grid

# Tolerance, in blocks, for deciding which block a world coordinate falls in and
# whether lengths are whole multiples of the block width (0.3 / 0.1 = 2.999...).
_EPS = 1e-9
_MULTIPLE_TOL = 1e-6


# --------------------------------------------------------------------------------------
# Corridor
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Corridor:
    """The navigation corridor: a band of world y that the robot must stay inside.

    Attributes:
        x_start: m, the start line (world x); it passes through the default start pose.
        x_end: m, the far end of the corridor (world x), where the task is complete.
        y_min: m, right-hand edge of the corridor (world y).
        y_max: m, left-hand edge of the corridor (world y).
    """

    x_start: float
    x_end: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        for name in ("x_start", "x_end", "y_min", "y_max"):
            v = getattr(self, name)
            _check_finite(v, f"Corridor.{name}")
            object.__setattr__(self, name, float(v))
        if not self.y_min < self.y_max:
            raise ValueError(
                f"Corridor.y_min/y_max: expected y_min < y_max, got {self.y_min} and {self.y_max}"
            )
        if not self.x_start <= self.x_end:
            raise ValueError(
                f"Corridor.x_start/x_end: expected x_start <= x_end, "
                f"got {self.x_start} and {self.x_end}"
            )

    def contains(self, x: Any, y: Any) -> np.ndarray:
        """Whether positions are inside the corridor (numpy broadcasting).

        Only the y bounds count: leaving through a side (y outside [y_min, y_max],
        bounds inclusive) is the failure; being behind the start line or past the far
        end is not. ``x`` is accepted for symmetry and broadcast against ``y``.

        Args:
            x, y: m, world coordinates, any broadcastable shapes.
        Returns:
            bool array of the broadcast shape.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        inside = (y >= self.y_min) & (y <= self.y_max)
        return np.broadcast_to(inside, np.broadcast_shapes(x.shape, y.shape)).copy()

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Corridor":
        _check_keys("Corridor", d, {f.name for f in dataclasses.fields(cls)})
        return cls(**d)


# --------------------------------------------------------------------------------------
# TerrainSpec
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TerrainSpec:
    """A description of a terrain, JSON round-trippable (``to_json`` / ``from_json``).

    One record for every kind; fields a kind does not use keep their defaults.

    Attributes:
        kind: "flat" | "stepfield" | "irregular" | "sequence" | "grid".
        block_width: m, side of one square block (for "grid": the cell size).
            For "sequence" it is derived from the fields.
        nx, ny: blocks along x and y of one field ("flat", "stepfield", "irregular").
            Derived from ``heights`` ("grid") or from the fields ("sequence": sum of nx).
        height_unit: m, the height step of the random blocks.
        levels: random block heights are ``height_unit * k``, k uniform in 0..levels-1.
        seed: seed of the random blocks (PCG64); for "sequence", the seed it was
            generated from (informational: the fields themselves are stored).
        pattern: the Irregular primary pattern, one of ``PATTERNS`` ("irregular" only).
        pattern_level: the primary pattern's top height in height units ("irregular").
        heights: ("grid" only) block heights, rows = y, columns = x, m, nested tuples.
        fields: ("sequence" only) the field specs laid end to end along +x.
        flat_before, flat_after: m of flat ground before and after the field(s),
            rounded up to whole blocks; ignored for a spec used as a sequence's field.

    Every value is checked against the module's bounds (module docstring, "Bounds")
    before anything is built: a spec whose grid would be too large, too wide or too high
    raises ValueError naming the field.
    """

    kind: str
    block_width: float = 0.1
    nx: int = 11
    ny: int = 11
    height_unit: float = 0.02
    levels: int = 4
    seed: int = 0
    pattern: str = ""
    pattern_level: int = 4
    heights: tuple[tuple[float, ...], ...] = ()
    fields: tuple["TerrainSpec", ...] = ()
    flat_before: float = 1.0
    flat_after: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"TerrainSpec.kind: expected one of {KINDS}, got {self.kind!r:.60}")
        _check_finite(self.flat_before, "TerrainSpec.flat_before", minimum=0.0, maximum=MAX_EXTENT)
        _check_finite(self.flat_after, "TerrainSpec.flat_after", minimum=0.0, maximum=MAX_EXTENT)
        object.__setattr__(self, "flat_before", float(self.flat_before))
        object.__setattr__(self, "flat_after", float(self.flat_after))
        _check_int(self.seed, "TerrainSpec.seed", minimum=0, maximum=MAX_SEED)
        self._check_random_settings()
        if self.kind == "sequence":
            self._normalise_sequence()
        else:
            if self.fields:
                raise ValueError(
                    f"TerrainSpec.fields: only a 'sequence' has fields, got {len(self.fields)} "
                    f"for kind {self.kind!r}"
                )
            _check_finite(self.block_width, "TerrainSpec.block_width", minimum=MIN_BLOCK_WIDTH,
                          maximum=MAX_BLOCK_WIDTH)
            object.__setattr__(self, "block_width", float(self.block_width))
            if self.kind == "grid":
                rows = _as_height_rows(self.heights, "TerrainSpec.heights")
                object.__setattr__(self, "heights", rows)
                object.__setattr__(self, "ny", len(rows))
                object.__setattr__(self, "nx", len(rows[0]))
            else:
                if self.heights:
                    raise ValueError(
                        f"TerrainSpec.heights: only a 'grid' has heights, got kind {self.kind!r}"
                    )
                _check_int(self.nx, "TerrainSpec.nx", minimum=1, maximum=MAX_BLOCKS)
                _check_int(self.ny, "TerrainSpec.ny", minimum=1, maximum=MAX_BLOCKS)
            if self.kind in ("stepfield", "irregular"):
                self._check_random_heights()
        self._check_layout()

    def _check_random_settings(self) -> None:
        """height_unit, levels, pattern and pattern_level, which every kind carries (used or
        not), hold values of their type and range, so that any spec is JSON and means one thing."""
        _check_finite(self.height_unit, "TerrainSpec.height_unit", positive=True, maximum=MAX_HEIGHT)
        object.__setattr__(self, "height_unit", float(self.height_unit))
        _check_int(self.levels, "TerrainSpec.levels", minimum=1, maximum=MAX_LEVELS)
        _check_int(self.pattern_level, "TerrainSpec.pattern_level", minimum=0, maximum=MAX_LEVELS)
        allowed = PATTERNS if self.kind == "irregular" else ("",) + PATTERNS
        if not isinstance(self.pattern, str) or self.pattern not in allowed:
            raise ValueError(f"TerrainSpec.pattern: expected one of {allowed}, got {self.pattern!r:.60}")

    def _check_random_heights(self) -> None:
        """A random field's highest block (height_unit x the top level) within MAX_HEIGHT."""
        top = max(self.levels - 1, self.pattern_level if self.kind == "irregular" else 0)
        if self.height_unit * top > MAX_HEIGHT:
            raise ValueError(
                f"TerrainSpec.height_unit/levels: the highest block would be {self.height_unit} m x {top} = "
                f"{self.height_unit * top:.6g} m; at most MAX_HEIGHT = {MAX_HEIGHT} m"
            )

    def _check_layout(self) -> None:
        """The built grid (flat ends included) within MAX_BLOCKS blocks and MAX_EXTENT m."""
        bw = self.block_width
        n_before = _whole_blocks(self.flat_before, bw, "TerrainSpec.flat_before", round_up=True)
        n_after = _whole_blocks(self.flat_after, bw, "TerrainSpec.flat_after", round_up=True)
        nx = n_before + self.nx + n_after
        if nx * self.ny > MAX_BLOCKS:
            raise ValueError(
                f"TerrainSpec.nx/ny: the built grid would have {nx} x {self.ny} = {nx * self.ny} blocks "
                f"(flat ends included); at most MAX_BLOCKS = {MAX_BLOCKS}"
            )
        if max(nx, self.ny) * bw > MAX_EXTENT:
            raise ValueError(
                f"TerrainSpec.nx/ny: the built grid would span {nx * bw:.6g} x {self.ny * bw:.6g} m "
                f"(flat ends included); at most MAX_EXTENT = {MAX_EXTENT} m a side"
            )

    def _normalise_sequence(self) -> None:
        fields_ = tuple(self.fields)
        if len(fields_) == 0:
            raise ValueError("TerrainSpec.fields: expected at least one field spec, got none")
        for n, f in enumerate(fields_):
            if not isinstance(f, TerrainSpec):
                raise ValueError(
                    f"TerrainSpec.fields[{n}]: expected a TerrainSpec, got {type(f).__name__}"
                )
            if f.kind not in FIELD_KINDS:
                raise ValueError(
                    f"TerrainSpec.fields[{n}].kind: expected one of {FIELD_KINDS}, got {f.kind!r}"
                )
        bw, ny = fields_[0].block_width, fields_[0].ny
        for n, f in enumerate(fields_[1:], start=1):
            if not math.isclose(f.block_width, bw, rel_tol=1e-9):
                raise ValueError(
                    f"TerrainSpec.fields[{n}].block_width: expected the same block width as "
                    f"fields[0] ({bw} m), got {f.block_width} m"
                )
            if f.ny != ny:
                raise ValueError(
                    f"TerrainSpec.fields[{n}].ny: expected the same width as fields[0] "
                    f"({ny} blocks), got {f.ny}"
                )
        object.__setattr__(self, "fields", fields_)
        object.__setattr__(self, "block_width", float(bw))
        object.__setattr__(self, "ny", int(ny))
        object.__setattr__(self, "nx", int(sum(f.nx for f in fields_)))

    # ---- JSON ----------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of JSON types (nested field specs as dicts, tuples as lists)."""
        d = dataclasses.asdict(self)
        d["heights"] = [list(r) for r in self.heights]
        d["fields"] = [f.to_dict() for f in self.fields]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TerrainSpec":
        if not isinstance(d, dict):
            raise ValueError(f"TerrainSpec: expected a JSON object, got {type(d).__name__}")
        _check_keys("TerrainSpec", d, {f.name for f in dataclasses.fields(cls)})
        if "kind" not in d:
            raise ValueError(f"TerrainSpec.kind: expected one of {KINDS}, got no kind")
        d = dict(d)
        if "heights" in d:
            d["heights"] = _as_height_rows(d["heights"], "TerrainSpec.heights", allow_empty=True)
        if "fields" in d:
            if not isinstance(d["fields"], (list, tuple)):
                raise ValueError("TerrainSpec.fields: expected a list of field specs")
            for n, f in enumerate(d["fields"]):  # one level only: a field is never a sequence
                if isinstance(f, dict) and f.get("fields"):
                    raise ValueError(f"TerrainSpec.fields[{n}].kind: expected one of {FIELD_KINDS} (a field has "
                                     f"no fields of its own), got {f.get('kind')!r:.60}")
            d["fields"] = tuple(cls.from_dict(f) for f in d["fields"])
        return cls(**d)

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, s: str) -> "TerrainSpec":
        try:
            d = json.loads(s)
        except RecursionError:
            raise ValueError("TerrainSpec.from_json: expected JSON text, got JSON nested too deeply") from None
        except ValueError as e:  # JSONDecodeError; an integer of more than 4300 digits
            raise ValueError(f"TerrainSpec.from_json: expected JSON text, got invalid JSON ({e})") from None
        return cls.from_dict(d)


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
        b = _check_heights_array(self.blocks, "Terrain.blocks").astype(np.float32)
        b.flags.writeable = False
        object.__setattr__(self, "blocks", b)
        _check_finite(self.block_width, "Terrain.block_width", positive=True)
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
        j = np.floor((x - self.origin[0]) / self.block_width + _EPS)
        i = np.floor((y - self.origin[1]) / self.block_width + _EPS)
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
        _check_finite(resolution, "height_grid.resolution", positive=True)
        ratio = self.block_width / float(resolution)
        r = int(round(ratio))
        if r < 1 or abs(ratio - r) > _MULTIPLE_TOL * max(1.0, ratio):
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
# Generators (functions returning a TerrainSpec)
# --------------------------------------------------------------------------------------


def flat_spec(
    length: float = 5.3,
    width: float = 1.1,
    *,
    block_width: float = 0.1,
    flat_before: float = 1.0,
    flat_after: float = 1.0,
) -> TerrainSpec:
    """All-zero terrain of ``length`` x ``width`` m, laid out like a sequence.

    The middle ``length - flat_before - flat_after`` m is a zero-height "field", so the
    corridor and start pose sit exactly where they would for a stepfield sequence of
    the same length (defaults: grid x in [0, 5.3), start x = 0.5, far end x = 4.8).
    """
    _check_finite(length, "flat_spec.length", positive=True)
    _check_finite(width, "flat_spec.width", positive=True)
    _check_finite(block_width, "flat_spec.block_width", positive=True)
    nx = _whole_blocks(length - flat_before - flat_after, block_width, "flat_spec.length")
    ny = _whole_blocks(width, block_width, "flat_spec.width")
    if nx < 1:
        raise ValueError(
            f"flat_spec.length: expected more than flat_before + flat_after "
            f"({flat_before + flat_after} m), got {length} m"
        )
    return TerrainSpec(
        kind="flat", block_width=block_width, nx=nx, ny=ny,
        flat_before=flat_before, flat_after=flat_after,
    )


def stepfield_spec(
    nx: int = 11,
    ny: int = 11,
    block_width: float = 0.1,
    height_unit: float = 0.02,
    levels: int = 4,
    seed: int = 0,
    *,
    flat_before: float = 1.0,
    flat_after: float = 1.0,
) -> TerrainSpec:
    """A random NIST-style stepfield: each block's height is ``height_unit * k``.

    k is uniform in 0..levels-1, drawn as one (ny, nx) array from
    ``Generator(PCG64(seed))``; same seed -> same field. Default: 1.1 x 1.1 m of 10 cm
    blocks, 0 to 6 cm high.
    """
    return TerrainSpec(
        kind="stepfield", block_width=block_width, nx=nx, ny=ny, height_unit=height_unit,
        levels=levels, seed=seed, flat_before=flat_before, flat_after=flat_after,
    )


def irregular_spec(
    pattern: str = "rails",
    seed: int = 0,
    *,
    nx: int = 11,
    ny: int = 11,
    block_width: float = 0.1,
    height_unit: float = 0.02,
    levels: int = 4,
    pattern_level: int | None = None,
    flat_before: float = 1.0,
    flat_after: float = 1.0,
) -> TerrainSpec:
    """One of the paper's "Irregular" stepfields: a raised primary pattern with random
    blocks around it.

    Primary patterns (see :func:`primary_pattern`): "rails" (two rails along x, 0.4 m
    apart), "pillars" (a 3-block lattice of single pillars), "steps" (a 5-block-wide
    staircase up and down along x), "ramp" (a 5-block-wide ramp rising in steps along
    x), "diagonal" (a rail across the field corner to corner). The pattern's top is
    ``pattern_level`` height units (default ``levels``: one unit above the highest
    random block, so the pattern stands out, 8 cm by default); the other blocks are
    random as in :func:`stepfield_spec` (the same draw, then overwritten by the pattern).
    """
    if pattern_level is None:
        pattern_level = levels if isinstance(levels, int) else 0
    return TerrainSpec(
        kind="irregular", block_width=block_width, nx=nx, ny=ny, height_unit=height_unit,
        levels=levels, seed=seed, pattern=pattern, pattern_level=pattern_level,
        flat_before=flat_before, flat_after=flat_after,
    )


def sequence_spec(
    fields: Sequence[TerrainSpec] | None = None,
    seed: int = 0,
    *,
    flat_before: float = 1.0,
    flat_after: float = 1.0,
    patterns: Sequence[str] = PATTERNS,
    field_params: dict | None = None,
) -> TerrainSpec:
    """The paper's stepfield sequence: fields end to end along +x, flat ground either end.

    Args:
        fields: the field specs (the paper uses three 1.1 x 1.1 m fields: 1.1 x 3.3 m);
            None -> three random Irregular fields derived from ``seed``: patterns drawn
            from ``patterns`` and field seeds from ``SeedSequence(seed).spawn``.
        seed: seed for the default fields (also recorded in the spec).
        flat_before, flat_after: m of flat ground before the first / after the last field.
        field_params: keyword arguments for the default fields' :func:`irregular_spec`
            (e.g. ``height_unit``, ``levels``, ``pattern_level``).
    """
    _check_int(seed, "sequence_spec.seed", minimum=0)
    if fields is None:
        patterns = tuple(patterns)
        for p in patterns:
            if p not in PATTERNS:
                raise ValueError(f"sequence_spec.patterns: expected names from {PATTERNS}, got {p!r}")
        if not patterns:
            raise ValueError("sequence_spec.patterns: expected at least one pattern, got none")
        pick, *field_ss = np.random.SeedSequence(seed).spawn(4)
        choice = np.random.Generator(np.random.PCG64(pick)).integers(0, len(patterns), size=3)
        fields = tuple(
            irregular_spec(patterns[int(c)], seed=_seed_from(ss), **(field_params or {}))
            for c, ss in zip(choice, field_ss)
        )
    return TerrainSpec(
        kind="sequence", fields=tuple(fields), seed=seed,
        flat_before=flat_before, flat_after=flat_after,
    )


def random_sequence_specs(n: int, seed: int, **kwargs: Any) -> tuple[TerrainSpec, ...]:
    """``n`` different random sequence specs from one seed.

    Sequence i gets the seed derived from ``SeedSequence(seed).spawn(n)[i]`` (63-bit), so
    the list is reproducible, its first k entries do not depend on n, and seed sets
    drawn from different top-level seeds are independent (use e.g. seed=1 for training
    terrains, seed=2 for held-out evaluation). ``kwargs`` go to :func:`sequence_spec`.
    """
    _check_int(n, "random_sequence_specs.n", minimum=0, maximum=MAX_SEQUENCES)
    _check_int(seed, "random_sequence_specs.seed", minimum=0)
    children = np.random.SeedSequence(seed).spawn(n)
    return tuple(sequence_spec(seed=_seed_from(c), **kwargs) for c in children)


def rubble_heights(nx: int = 430, ny: int = 110, cell: float = 0.01, seed: int = 0, *, roughness: float = 0.015,
                   smoothness: float = 0.08, boulders: int = 40, boulder_height: float = 0.06) -> np.ndarray:
    """A non-blocky rubble field: smooth noise plus boulders, as a user's scan might be.

    Args:
        nx, ny: cells along x and y; cell: m, the cell side.
        seed: PCG64 seed (same seed, same field).
        roughness: m, standard deviation of the smooth noise (Gaussian, correlation
            length ``smoothness`` m), shifted so its lowest point is 0.
        boulders: how many round boulders (spherical caps, radius U(5, 15) cm, height
            U(0.3, 1) x ``boulder_height`` m) stand on it; they add to the noise.
    Returns:
        (ny, nx) float64 heights in m, >= 0.
    """
    _check_int(nx, "rubble_heights.nx", minimum=1, maximum=MAX_BLOCKS)
    _check_int(ny, "rubble_heights.ny", minimum=1, maximum=MAX_BLOCKS)
    if nx * ny > MAX_BLOCKS:
        raise ValueError(f"rubble_heights.nx/ny: {nx} x {ny} cells; at most MAX_BLOCKS = {MAX_BLOCKS}")
    _check_finite(cell, "rubble_heights.cell", minimum=MIN_BLOCK_WIDTH, maximum=MAX_BLOCK_WIDTH)
    for name, v in (("roughness", roughness), ("smoothness", smoothness), ("boulder_height", boulder_height)):
        _check_finite(v, f"rubble_heights.{name}", minimum=0.0, maximum=MAX_HEIGHT)
    _check_int(boulders, "rubble_heights.boulders", minimum=0, maximum=MAX_BLOCKS)
    rng = np.random.Generator(np.random.PCG64(seed))
    white = rng.standard_normal((ny, nx))
    fy = np.fft.fftfreq(ny, d=cell)[:, None]
    fx = np.fft.rfftfreq(nx, d=cell)[None, :]
    smooth = np.fft.irfft2(np.fft.rfft2(white) * np.exp(-2 * (np.pi * smoothness) ** 2 * (fx**2 + fy**2)), s=(ny, nx))
    h = roughness * (smooth - smooth.mean()) / max(float(smooth.std()), 1e-12)
    h -= h.min()
    y, x = (np.arange(ny)[:, None] + 0.5) * cell, (np.arange(nx)[None, :] + 0.5) * cell
    for _ in range(boulders):
        cx, cy = rng.uniform(0, nx * cell), rng.uniform(0, ny * cell)
        r, top = rng.uniform(0.05, 0.15), boulder_height * rng.uniform(0.3, 1.0)
        d2 = (x - cx) ** 2 + (y - cy) ** 2
        h = h + np.where(d2 < r * r, top * np.sqrt(np.maximum(1 - d2 / (r * r), 0.0)), 0.0)
    return np.minimum(h, MAX_HEIGHT)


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


# --------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------


def primary_pattern(pattern: str, ny: int, nx: int, pattern_level: int) -> tuple[np.ndarray, np.ndarray]:
    """The raised primary pattern of an Irregular stepfield.

    Returns:
        (mask, level): mask (ny, nx) bool, True where the pattern fixes the block;
        level (ny, nx) int, the block height in height units where mask is True.
    """
    i, j = np.mgrid[0:ny, 0:nx]
    c = ny // 2
    top = np.full((ny, nx), pattern_level, dtype=np.int64)
    band = np.abs(i - c) <= 2  # 5 blocks = 0.5 m, wider than the 0.40 m robot
    if pattern == "rails":
        mask = (i == c - 2) | (i == c + 2)
        level = top
    elif pattern == "pillars":
        mask = (i % 3 == 1) & (j % 3 == 1)
        level = top
    elif pattern == "steps":
        mask = band
        level = np.clip(np.minimum(j, nx - 1 - j), 0, pattern_level)
    elif pattern == "ramp":
        mask = band
        level = (j * (pattern_level + 1)) // nx
    elif pattern == "diagonal":
        diag = np.rint(j * (ny - 1) / max(nx - 1, 1)).astype(np.int64)
        mask = i == diag
        level = top
    else:
        raise ValueError(f"TerrainSpec.pattern: expected one of {PATTERNS}, got {pattern!r}")
    return mask, level.astype(np.int64)


def field_blocks(spec: TerrainSpec) -> np.ndarray:
    """Block heights of one field (not a sequence), without flat ends.

    Returns:
        (ny, nx) float64 heights in m.
    """
    if spec.kind == "flat":
        return np.zeros((spec.ny, spec.nx))
    if spec.kind == "grid":
        return np.asarray(spec.heights, dtype=np.float64)
    if spec.kind in ("stepfield", "irregular"):
        rng = np.random.Generator(np.random.PCG64(spec.seed))
        k = rng.integers(0, spec.levels, size=(spec.ny, spec.nx))
        if spec.kind == "irregular":
            mask, level = primary_pattern(spec.pattern, spec.ny, spec.nx, spec.pattern_level)
            k = np.where(mask, level, k)
        return spec.height_unit * k.astype(np.float64)
    raise ValueError(f"TerrainSpec.kind: expected one of {FIELD_KINDS} for a field, got {spec.kind!r}")


def build_terrain(spec: TerrainSpec) -> Terrain:
    """Build a spec into blocks, corridor and start pose (layout: see module docstring)."""
    if not isinstance(spec, TerrainSpec):
        raise ValueError(f"build_terrain.spec: expected a TerrainSpec, got {type(spec).__name__}")
    bw = spec.block_width
    fields_ = spec.fields if spec.kind == "sequence" else (spec,)
    parts = [field_blocks(f) for f in fields_]
    ny = parts[0].shape[0]
    n_before = _whole_blocks(spec.flat_before, bw, "TerrainSpec.flat_before", round_up=True)
    n_after = _whole_blocks(spec.flat_after, bw, "TerrainSpec.flat_after", round_up=True)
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


# --------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------


def _m(v: float) -> float:
    return round(float(v), 9)


def _seed_from(ss: np.random.SeedSequence) -> int:
    # 63 bits: fits a signed int64 column (Parquet) and JSON exactly in Python.
    return int(ss.generate_state(1, np.uint64)[0]) & (2**63 - 1)


def _check_keys(name: str, d: dict[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ValueError(f"{name}: unknown field(s) {unknown}; expected some of {sorted(allowed)}")


def _check_finite(v: Any, name: str, *, positive: bool = False, minimum: float | None = None,
                  maximum: float | None = None) -> None:
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
    if ok:
        try:
            ok = math.isfinite(float(v))
        except OverflowError:  # an integer beyond a double
            ok = False
    if ok and positive:
        ok = float(v) > 0
    if ok and minimum is not None:
        ok = float(v) >= minimum
    if ok and maximum is not None:
        ok = float(v) <= maximum
    if not ok:
        bounds = (["> 0"] if positive else []) + ([f">= {minimum}"] if minimum is not None else []) + (
            [f"<= {maximum}"] if maximum is not None else [])
        want = "a finite number" + (" " + " and ".join(bounds) if bounds else "")
        raise ValueError(f"{name}: expected {want} (m), got {v!r:.60}")


def _check_int(v: Any, name: str, *, minimum: int, maximum: int | None = None) -> None:
    ok = isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) and v >= minimum
    if not ok or (maximum is not None and v > maximum):
        want = f"an integer >= {minimum}" if maximum is None else f"an integer in [{minimum}, {maximum}]"
        raise ValueError(f"{name}: expected {want}, got {v!r:.60}")


def _whole_blocks(length: float, bw: float, name: str, *, round_up: bool = False) -> int:
    """Number of blocks of width ``bw`` in ``length`` m (exact multiple unless round_up)."""
    if round_up:
        _check_finite(length, name, minimum=0.0)
    ratio = float(length) / bw
    n = int(round(ratio))
    if abs(ratio - n) <= _MULTIPLE_TOL * max(1.0, abs(ratio)):
        return n
    if round_up:
        return int(math.ceil(ratio))
    raise ValueError(f"{name}: expected a whole number of {bw} m blocks, got {length} m")


def _check_heights_array(a: Any, name: str) -> np.ndarray:
    """A 2-D, non-empty grid of at most MAX_BLOCKS finite heights in [0, MAX_HEIGHT] m
    (float64); an array must be floating point. Else ValueError naming ``name``."""
    if isinstance(a, np.ndarray):
        if a.dtype.kind != "f":
            raise ValueError(f"{name}: expected real heights in m (a floating-point array), got dtype {a.dtype}")
        if a.size > MAX_BLOCKS:
            raise ValueError(f"{name}: expected at most MAX_BLOCKS = {MAX_BLOCKS} cells, got shape {a.shape}")
    try:
        with np.errstate(over="ignore"):  # float128 beyond float64: inf, refused below
            arr = np.asarray(a, dtype=np.float64)
    except (ValueError, TypeError, OverflowError) as e:
        raise ValueError(f"{name}: expected a rectangular 2-D grid of numbers (m), got {e}")
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D grid (rows = y, columns = x), got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: expected a non-empty grid, got shape {arr.shape}")
    if arr.size > MAX_BLOCKS:
        raise ValueError(f"{name}: expected at most MAX_BLOCKS = {MAX_BLOCKS} cells, got shape {arr.shape}")
    bad = ~np.isfinite(arr) | (arr < 0)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: expected finite heights >= 0 m, got {float(arr[r, c])!r} at row {r}, column {c}"
        )
    if (arr > MAX_HEIGHT).any():
        r, c = (int(v) for v in np.argwhere(arr > MAX_HEIGHT)[0])
        raise ValueError(
            f"{name}: expected heights <= MAX_HEIGHT = {MAX_HEIGHT} m, got {float(arr[r, c])!r} at row {r}, column {c}"
        )
    return arr


def _as_height_rows(a: Any, name: str, *, allow_empty: bool = False) -> tuple[tuple[float, ...], ...]:
    """Nested tuples of float from a nested list / tuple / array; checks shape and values
    (lists hold real numbers only: no bool, no strings)."""
    if allow_empty and isinstance(a, (list, tuple)) and len(a) == 0:
        return ()
    if isinstance(a, (list, tuple)):
        if len(a) == 0:
            raise ValueError(f"{name}: expected a non-empty grid, got an empty one")
        for r, row in enumerate(a):
            if not isinstance(row, (list, tuple, np.ndarray)):
                raise ValueError(
                    f"{name}: expected a 2-D grid (rows = y, columns = x), row {r} is {row!r:.60}"
                )
        lengths = {len(row) for row in a}
        if len(lengths) > 1:
            raise ValueError(
                f"{name}: expected rows of equal length (a rectangular grid), got lengths "
                f"{[len(row) for row in a][:20]}"
            )
        if len(a) * len(a[0]) > MAX_BLOCKS:
            raise ValueError(f"{name}: expected at most MAX_BLOCKS = {MAX_BLOCKS} cells, got {len(a)} x {len(a[0])}")
        _check_real_numbers(a, name)
    arr = _check_heights_array(a, name)
    return tuple(tuple(float(v) for v in row) for row in arr)


def _check_real_numbers(rows: Sequence, name: str) -> None:
    """Rows of Python / numpy floating numbers (not bool, str, integer arrays' scalars ...)."""
    for r, row in enumerate(rows):
        if isinstance(row, np.ndarray):
            if row.dtype.kind != "f":
                raise ValueError(f"{name}: expected real heights in m, row {r} has dtype {row.dtype}")
            continue
        for c, v in enumerate(row):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.floating)):
                raise ValueError(f"{name}: expected real numbers (m), got {v!r:.40} at row {r}, column {c}")
