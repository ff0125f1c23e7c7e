"""Conformance checks every registered terrain kind passes, in the manner of scikit-learn's
estimator checks (`sklearn.utils.estimator_checks`): each check is a plain function of a
`TerrainKind`, run here for every entry of `TERRAIN_KINDS` and for a kind registered at
test time (then unregistered).

A kind must: be registered under its name with a draw of that name; draw specs of its kind
that validate, survive ``to_json`` / ``from_json`` and ``to_dict`` / ``from_dict`` unchanged
and refuse bad shared values; draw the same specs and blocks for a seed (entry i not
depending on n) and, if random, different ones across seeds; build blocks within its
declared height bound; build the block grid the corridor expects (flat ends, fields,
corridor, start pose on flat ground); be usable as a sequence's field if it has blocks;
drop a robot at rest on native MuJoCo; and be drawn by ``search.batch.terrain_specs``.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from emu_mjx import TERRAIN_KINDS, TerrainKind, TerrainSpec, build_terrain, make_backend, sequence_spec
from emu_mjx.stepfields import spawn_seeds
from emu_mjx.terrain import field_blocks
from emu_mjx.terrain_specs import (
    MAX_HEIGHT,
    check_block_counts,
    check_one_field,
    check_top_height,
    draw_names,
    register_terrain_kind,
    unregister_terrain_kind,
    whole_blocks,
)
from search.batch import terrain_specs

SEEDS = (0, 1, 7)
N = 3


def _specs(kind: TerrainKind) -> list[TerrainSpec]:
    """N specs of each of the kind's draws, for each of SEEDS."""
    return [s for draw in kind.draws.values() for seed in SEEDS for s in draw(N, seed)]


def _blocks(specs) -> list[bytes]:
    return [build_terrain(s).blocks.tobytes() for s in specs]


# ------------------------------------------------------------------------------ the checks


def check_entry(kind: TerrainKind) -> None:
    """Registered under its own name, a draw of that name among its draws; callables."""
    assert TERRAIN_KINDS[kind.name] is kind
    assert kind.name in kind.draws and all(isinstance(n, str) and n for n in kind.draws)
    assert callable(kind.check) and callable(kind.height_bound) and all(map(callable, kind.draws.values()))
    assert kind.blocks is None or callable(kind.blocks)
    assert isinstance(kind.patterns, tuple) and all(isinstance(p, str) for p in kind.patterns)
    assert isinstance(kind.random, bool)
    assert len(set(draw_names())) == len(draw_names())


def check_specs_validate_and_round_trip(kind: TerrainKind) -> None:
    """Drawn specs are of the kind, validate again unchanged (the checks are idempotent) and
    survive JSON and dict round trips with equal hashes."""
    for spec in _specs(kind):
        assert isinstance(spec, TerrainSpec) and spec.kind == kind.name
        again = TerrainSpec(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)})
        assert again == spec
        for back in (TerrainSpec.from_json(spec.to_json()), TerrainSpec.from_dict(spec.to_dict())):
            assert back == spec and hash(back) == hash(spec)


def check_refuses_bad_values(kind: TerrainKind) -> None:
    """A drawn spec with a bad shared value raises ValueError naming the field."""
    spec = kind.draws[kind.name](1, 0)[0]
    for field_, bad in (("seed", -1), ("flat_before", -1.0), ("height_unit", 0.0), ("levels", 0),
                        ("pattern", "no such pattern")):
        with pytest.raises(ValueError, match=f"TerrainSpec.{field_}"):
            dataclasses.replace(spec, **{field_: bad})
    with pytest.raises(ValueError, match="TerrainSpec.kind"):
        dataclasses.replace(spec, kind=kind.name + "-unregistered")


def check_deterministic(kind: TerrainKind) -> None:
    """The same seed draws the same specs and blocks (the first k of n are the k drawn
    alone); a random kind's draws differ across seeds, a non-random kind's do not."""
    for name, draw in kind.draws.items():
        for seed in SEEDS:
            a = draw(N, seed)
            assert a == draw(N, seed) and draw(1, seed) == a[:1], name
            assert _blocks(a) == _blocks(draw(N, seed)), name
        firsts = [_blocks(draw(1, seed))[0] for seed in SEEDS]
        assert len(set(firsts)) == (len(SEEDS) if kind.random else 1), name
    if kind.is_field:
        for spec in _specs(kind)[:N]:
            np.testing.assert_array_equal(field_blocks(spec), field_blocks(TerrainSpec.from_json(spec.to_json())))


def check_heights_within_bounds(kind: TerrainKind) -> None:
    """Blocks finite, >= 0 and at most the kind's declared bound (itself at most MAX_HEIGHT);
    a field's blocks are (ny, nx) float64."""
    for spec in _specs(kind):
        bound = kind.height_bound(spec)
        assert 0.0 <= bound <= MAX_HEIGHT
        b = build_terrain(spec).blocks
        assert np.all(np.isfinite(b)) and b.min() >= 0 and b.max() <= np.float32(bound)
        if kind.is_field:
            f = field_blocks(spec)
            assert f.shape == (spec.ny, spec.nx) and f.dtype == np.float64 and f.max() <= bound


def check_block_grid_as_the_corridor_expects(kind: TerrainKind) -> None:
    """(ny, flat + nx + flat) float32 read-only blocks at origin (0, 0), zero flat ends,
    fields end to end over nx blocks, the corridor the grid's width, the start pose on flat
    ground half way along the lead-in, centred, facing +x."""
    for spec in _specs(kind):
        t, bw = build_terrain(spec), spec.block_width
        n0 = whole_blocks(spec.flat_before, bw, "flat_before", round_up=True)
        n1 = whole_blocks(spec.flat_after, bw, "flat_after", round_up=True)
        assert t.blocks.shape == (spec.ny, n0 + spec.nx + n1) and t.blocks.dtype == np.float32
        assert not t.blocks.flags.writeable and t.origin == (0.0, 0.0) and t.block_width == bw
        assert not t.blocks[:, :n0].any() and not t.blocks[:, n0 + spec.nx:].any()
        xs = [x for f in t.fields_x for x in f]
        assert xs[0] == pytest.approx(n0 * bw) and xs[-1] == pytest.approx((n0 + spec.nx) * bw)
        assert all(a == b for a, b in zip(xs[1:-1:2], xs[2::2]))  # each field begins where the last ended
        assert len(t.fields_x) == max(1, len(spec.fields))
        c = t.corridor
        assert (c.y_min, c.y_max) == (0.0, pytest.approx(spec.ny * bw))
        assert c.x_start == pytest.approx(n0 * bw / 2) and c.x_end >= xs[-1]
        assert t.start == (c.x_start, pytest.approx(spec.ny * bw / 2), 0.0)
        assert t.height_at(t.start[0], t.start[1]) == 0.0


def check_field_of_a_sequence(kind: TerrainKind) -> None:
    """A kind with blocks is a sequence's field: two of its specs end to end build its blocks
    side by side between the flat ends."""
    if not kind.is_field:
        return
    for name, draw in kind.draws.items():
        a = draw(1, 0)[0]
        seq = sequence_spec(fields=(a, a), flat_before=0.0, flat_after=0.0)
        assert TerrainSpec.from_json(seq.to_json()) == seq
        np.testing.assert_array_equal(build_terrain(seq).blocks, np.tile(field_blocks(a), 2).astype(np.float32))


def check_builds_on_native_mujoco(kind: TerrainKind) -> None:
    """The built terrain is a native MuJoCo scene: robots dropped at the start pose settle at
    rest on the flat lead-in, and an atomic action from there ends with a finite pose."""
    t = build_terrain(kind.draws[kind.name](1, 0)[0])
    sim = make_backend("native", [t], nthread=1)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    rest = sim.teleport(np.zeros(2, int), np.tile(t.start, (2, 1)), keys)
    assert np.all(rest.at_rest) and np.all(np.isfinite(rest.state.qpos))
    res = sim.run_actions(np.zeros(2, int), rest.state, np.array([0, 3]), keys)
    assert np.all(np.isfinite(res.pose))


def check_drawn_by_terrain_specs(kind: TerrainKind) -> None:
    """``search.batch.terrain_specs(n, seed, name)`` is the kind's draw ``name``."""
    for name, draw in kind.draws.items():
        specs = terrain_specs(N, 5, name)
        assert len(specs) == N and specs == draw(N, 5) and all(s.kind == kind.name for s in specs)
        assert terrain_specs(1, 5, name) == specs[:1]


CHECKS = (check_entry, check_specs_validate_and_round_trip, check_refuses_bad_values, check_deterministic,
          check_heights_within_bounds, check_block_grid_as_the_corridor_expects, check_field_of_a_sequence,
          check_builds_on_native_mujoco, check_drawn_by_terrain_specs)


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", list(TERRAIN_KINDS))
def test_every_registered_kind_conforms(name, check):
    check(TERRAIN_KINDS[name])


# ------------------------------------------------------------- a kind added here (a washboard)


def washboard_blocks(spec: TerrainSpec) -> np.ndarray:
    """Bars across the corridor: column j's height is height_unit x a random level (PCG64)."""
    k = np.random.Generator(np.random.PCG64(spec.seed)).integers(0, spec.levels, size=spec.nx)
    return np.tile(spec.height_unit * k.astype(np.float64), (spec.ny, 1))


def check_washboard(spec: TerrainSpec) -> None:
    check_one_field(spec)
    check_block_counts(spec)
    check_top_height(spec, spec.levels - 1)


def draw_washboard(n: int, seed: int) -> tuple[TerrainSpec, ...]:
    return tuple(TerrainSpec(kind="washboard", nx=11, ny=11, levels=3, seed=s)
                 for s in spawn_seeds(n, seed, "draw_washboard"))


WASHBOARD = TerrainKind(name="washboard", check=check_washboard, blocks=washboard_blocks,
                        height_bound=lambda spec: spec.height_unit * (spec.levels - 1),
                        draws={"washboard": draw_washboard})


@pytest.fixture
def washboard():
    register_terrain_kind(WASHBOARD)
    try:
        yield WASHBOARD
    finally:
        unregister_terrain_kind("washboard")


def test_a_kind_registered_at_test_time_conforms_and_is_drawn_by_terrain_specs(washboard):
    for check in CHECKS:
        check(washboard)
    specs = terrain_specs(4, 3, "washboard")
    assert [s.kind for s in specs] == ["washboard"] * 4
    b = build_terrain(specs[0]).blocks
    assert np.all(b == b[:1]) and b.max() > 0  # washboard: every row the same
    mixed = sequence_spec(fields=(specs[0], *terrain_specs(1, 0, "small")))
    assert TerrainSpec.from_json(mixed.to_json()) == mixed


def test_an_unregistered_kind_is_refused_again():
    register_terrain_kind(WASHBOARD)
    try:
        text = draw_washboard(1, 0)[0].to_json()
    finally:
        unregister_terrain_kind("washboard")
    assert "washboard" not in TERRAIN_KINDS and "washboard" not in draw_names()
    with pytest.raises(ValueError, match=r"TerrainSpec.kind: expected one of \('flat', 'stepfield'"):
        TerrainSpec.from_json(text)
    with pytest.raises(ValueError, match=r"terrain_kind: expected one of .*'small'.*, got 'washboard'"):
        terrain_specs(1, 0, "washboard")


def test_the_registry_refuses_a_taken_name_or_draw_name(washboard):
    with pytest.raises(ValueError, match="'washboard' is registered already"):
        register_terrain_kind(WASHBOARD)
    with pytest.raises(ValueError, match=r"draw name\(s\) \['small'\]"):
        register_terrain_kind(dataclasses.replace(WASHBOARD, name="washboard2",
                                                  draws={"washboard2": draw_washboard, "small": draw_washboard}))
    with pytest.raises(ValueError, match="needs a draw of its own name"):
        register_terrain_kind(dataclasses.replace(WASHBOARD, name="washboard3"))
    assert "washboard2" not in TERRAIN_KINDS and "washboard3" not in TERRAIN_KINDS


def test_the_built_in_kinds_and_draws():
    """The five kinds of the paper's terrain and their draws, in order (old flags and
    manifests name "sequence" and "small")."""
    assert tuple(TERRAIN_KINDS)[:5] == ("flat", "stepfield", "irregular", "sequence", "grid")
    assert draw_names()[:6] == ("flat", "stepfield", "small", "irregular", "sequence", "grid")
