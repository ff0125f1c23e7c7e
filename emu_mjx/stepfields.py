"""The built-in terrain kinds: their spec constructors, block generators and random sets.

Each kind ("flat", "stepfield", "irregular", "sequence", "grid") is one
`emu_mjx.terrain_specs.TerrainKind` entry at the end of this module, registered in
``TERRAIN_KINDS`` when the module is imported (the package imports it): the checks its
specs must pass, its block heights (`emu_mjx.terrain.field_blocks`), the highest block
it builds and its named random sets (``search.batch.terrain_specs``: "flat",
"stepfield", "small", "irregular", "sequence", "grid"). Also here: `rubble_heights`, a
non-blocky height grid for "grid" specs.

Randomness
----------
A stepfield's block heights come from ``numpy.random.Generator(numpy.random.PCG64(seed))``;
the same seed always gives the same field. Derived seeds (the fields of a random
sequence, many specs from one seed) come from ``numpy.random.SeedSequence(seed).spawn``,
so different top-level seeds give independent, reproducible seed sets.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from emu_mjx.terrain_specs import (
    MAX_BLOCK_WIDTH,
    MAX_BLOCKS,
    MAX_HEIGHT,
    MAX_SEQUENCES,
    MIN_BLOCK_WIDTH,
    PATTERNS,
    TERRAIN_KINDS,
    TerrainKind,
    TerrainSpec,
    as_height_rows,
    check_block_counts,
    check_finite,
    check_int,
    check_one_field,
    check_top_height,
    field_kind_names,
    register_terrain_kind,
    whole_blocks,
)

# --------------------------------------------------------------------------------------
# Seeds
# --------------------------------------------------------------------------------------


def seed_from(ss: np.random.SeedSequence) -> int:
    """A 63-bit seed from a SeedSequence: fits a signed int64 column (Parquet) and JSON exactly."""
    return int(ss.generate_state(1, np.uint64)[0]) & (2**63 - 1)


def spawn_seeds(n: int, seed: int, name: str) -> list[int]:
    """n seeds derived from one: entry i is ``seed_from(SeedSequence(seed).spawn(n)[i])``,
    so it does not depend on n. ValueError naming ``name`` for n outside [0, MAX_SEQUENCES]
    or a negative seed."""
    check_int(n, f"{name}.n", minimum=0, maximum=MAX_SEQUENCES)
    check_int(seed, f"{name}.seed", minimum=0)
    return [seed_from(c) for c in np.random.SeedSequence(seed).spawn(n)]


# --------------------------------------------------------------------------------------
# Spec constructors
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
    check_finite(length, "flat_spec.length", positive=True)
    check_finite(width, "flat_spec.width", positive=True)
    check_finite(block_width, "flat_spec.block_width", positive=True)
    nx = whole_blocks(length - flat_before - flat_after, block_width, "flat_spec.length")
    ny = whole_blocks(width, block_width, "flat_spec.width")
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
    check_int(seed, "sequence_spec.seed", minimum=0)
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
            irregular_spec(patterns[int(c)], seed=seed_from(ss), **(field_params or {}))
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
    return tuple(sequence_spec(seed=s, **kwargs) for s in spawn_seeds(n, seed, "random_sequence_specs"))


# --------------------------------------------------------------------------------------
# Block generators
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


def random_levels(spec: TerrainSpec) -> np.ndarray:
    """(spec.ny, spec.nx) int64 levels, uniform in 0..spec.levels-1, from PCG64(spec.seed)."""
    rng = np.random.Generator(np.random.PCG64(spec.seed))
    return rng.integers(0, spec.levels, size=(spec.ny, spec.nx))


def stepfield_blocks(spec: TerrainSpec) -> np.ndarray:
    """A stepfield's (ny, nx) float64 block heights in m: ``height_unit`` x random levels."""
    return spec.height_unit * random_levels(spec).astype(np.float64)


def irregular_blocks(spec: TerrainSpec) -> np.ndarray:
    """An Irregular field's (ny, nx) float64 block heights in m: the stepfield's random
    levels, overwritten by the primary pattern."""
    mask, level = primary_pattern(spec.pattern, spec.ny, spec.nx, spec.pattern_level)
    k = np.where(mask, level, random_levels(spec))
    return spec.height_unit * k.astype(np.float64)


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
    check_int(nx, "rubble_heights.nx", minimum=1, maximum=MAX_BLOCKS)
    check_int(ny, "rubble_heights.ny", minimum=1, maximum=MAX_BLOCKS)
    if nx * ny > MAX_BLOCKS:
        raise ValueError(f"rubble_heights.nx/ny: {nx} x {ny} cells; at most MAX_BLOCKS = {MAX_BLOCKS}")
    check_finite(cell, "rubble_heights.cell", minimum=MIN_BLOCK_WIDTH, maximum=MAX_BLOCK_WIDTH)
    for name, v in (("roughness", roughness), ("smoothness", smoothness), ("boulder_height", boulder_height)):
        check_finite(v, f"rubble_heights.{name}", minimum=0.0, maximum=MAX_HEIGHT)
    check_int(boulders, "rubble_heights.boulders", minimum=0, maximum=MAX_BLOCKS)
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


# --------------------------------------------------------------------------------------
# Each kind's checks (run by TerrainSpec.__post_init__; ValueError naming the field)
# --------------------------------------------------------------------------------------


def check_flat(spec: TerrainSpec) -> None:
    """A flat field: nx x ny blocks of a valid width."""
    check_one_field(spec)
    check_block_counts(spec)


def check_stepfield(spec: TerrainSpec) -> None:
    """A stepfield: nx x ny blocks, the highest level within MAX_HEIGHT."""
    check_flat(spec)
    check_top_height(spec, spec.levels - 1)


def check_irregular(spec: TerrainSpec) -> None:
    """An Irregular field: as a stepfield, the primary pattern's top within MAX_HEIGHT too."""
    check_flat(spec)
    check_top_height(spec, max(spec.levels - 1, spec.pattern_level))


def check_grid(spec: TerrainSpec) -> None:
    """A grid: its heights a valid grid (normalised to nested tuples); nx, ny taken from it."""
    check_one_field(spec)
    rows = as_height_rows(spec.heights, "TerrainSpec.heights")
    object.__setattr__(spec, "heights", rows)
    object.__setattr__(spec, "ny", len(rows))
    object.__setattr__(spec, "nx", len(rows[0]))


def check_sequence(spec: TerrainSpec) -> None:
    """A sequence: one or more field specs of one block width and one ny; its block width,
    ny and nx (the sum) are taken from them."""
    fields_ = tuple(spec.fields)
    if len(fields_) == 0:
        raise ValueError("TerrainSpec.fields: expected at least one field spec, got none")
    for n, f in enumerate(fields_):
        if not isinstance(f, TerrainSpec):
            raise ValueError(
                f"TerrainSpec.fields[{n}]: expected a TerrainSpec, got {type(f).__name__}"
            )
        kind = TERRAIN_KINDS.get(f.kind)
        if kind is None or not kind.is_field:
            raise ValueError(
                f"TerrainSpec.fields[{n}].kind: expected one of {field_kind_names()}, got {f.kind!r}"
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
    object.__setattr__(spec, "fields", fields_)
    object.__setattr__(spec, "block_width", float(bw))
    object.__setattr__(spec, "ny", int(ny))
    object.__setattr__(spec, "nx", int(sum(f.nx for f in fields_)))


# --------------------------------------------------------------------------------------
# Each kind's random sets (draw(n, seed) -> n specs, entry i not depending on n)
# --------------------------------------------------------------------------------------


def draw_flat(n: int, seed: int) -> tuple[TerrainSpec, ...]:
    """n default flat specs (:func:`flat_spec`); the seed only sizes the set."""
    return tuple(flat_spec() for _ in spawn_seeds(n, seed, "draw_flat"))


def draw_stepfields(n: int, seed: int) -> tuple[TerrainSpec, ...]:
    """n default stepfields (1.1 x 1.1 m, 0 to 6 cm), seeds spawned from ``seed``."""
    return tuple(stepfield_spec(seed=s) for s in spawn_seeds(n, seed, "draw_stepfields"))


def draw_small(n: int, seed: int) -> tuple[TerrainSpec, ...]:
    """n "small" stepfields for tests and smoke runs: a 0.3 m field of low random blocks
    (3 x 11 blocks, 0 or 2 cm) with 1 m of flat ground before and 0.4 m after."""
    return tuple(stepfield_spec(nx=3, ny=11, levels=2, seed=s, flat_after=0.4)
                 for s in spawn_seeds(n, seed, "draw_small"))


def draw_irregular(n: int, seed: int) -> tuple[TerrainSpec, ...]:
    """n Irregular fields; spec i's pattern and seed come from ``SeedSequence(seed).spawn(n)[i]``."""
    check_int(n, "draw_irregular.n", minimum=0, maximum=MAX_SEQUENCES)
    check_int(seed, "draw_irregular.seed", minimum=0)
    out = []
    for c in np.random.SeedSequence(seed).spawn(n):
        pick, field_ss = c.spawn(2)
        p = PATTERNS[int(np.random.Generator(np.random.PCG64(pick)).integers(0, len(PATTERNS)))]
        out.append(irregular_spec(p, seed=seed_from(field_ss)))
    return tuple(out)


def draw_rubble_grids(n: int, seed: int) -> tuple[TerrainSpec, ...]:
    """n "grid" specs of 1 cm rubble (:func:`rubble_heights`, 1.1 x 1.1 m), seeds spawned from ``seed``."""
    return tuple(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=110, ny=110, cell=0.01, seed=s))
                 for s in spawn_seeds(n, seed, "draw_rubble_grids"))


# --------------------------------------------------------------------------------------
# The built-in kinds
# --------------------------------------------------------------------------------------


def _grid_top(spec: TerrainSpec) -> float:
    return max(max(row) for row in spec.heights)


def _sequence_top(spec: TerrainSpec) -> float:
    return max(TERRAIN_KINDS[f.kind].height_bound(f) for f in spec.fields)


FLAT = register_terrain_kind(TerrainKind(
    name="flat", check=check_flat, blocks=lambda spec: np.zeros((spec.ny, spec.nx)),
    height_bound=lambda spec: 0.0, draws={"flat": draw_flat}, random=False,
))
STEPFIELD = register_terrain_kind(TerrainKind(
    name="stepfield", check=check_stepfield, blocks=stepfield_blocks,
    height_bound=lambda spec: spec.height_unit * (spec.levels - 1),
    draws={"stepfield": draw_stepfields, "small": draw_small},
))
IRREGULAR = register_terrain_kind(TerrainKind(
    name="irregular", check=check_irregular, blocks=irregular_blocks,
    height_bound=lambda spec: spec.height_unit * max(spec.levels - 1, spec.pattern_level),
    draws={"irregular": draw_irregular}, patterns=PATTERNS,
))
SEQUENCE = register_terrain_kind(TerrainKind(
    name="sequence", check=check_sequence, blocks=None, height_bound=_sequence_top,
    draws={"sequence": random_sequence_specs},
))
GRID = register_terrain_kind(TerrainKind(
    name="grid", check=check_grid, blocks=lambda spec: np.asarray(spec.heights, dtype=np.float64),
    height_bound=_grid_top, draws={"grid": draw_rubble_grids},
))
