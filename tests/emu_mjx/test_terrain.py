"""Tests for the terrain modules (emu_mjx.terrain_specs, stepfields, height_files, terrain): specs,
generators, layout, sampling, import and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emu_mjx import (
    Corridor,
    Terrain,
    TerrainSpec,
    build_terrain,
    flat_spec,
    grid_spec_from_file,
    irregular_spec,
    random_sequence_specs,
    sequence_spec,
    stepfield_spec,
)
from emu_mjx.terrain_specs import PATTERNS

GRID = ((0.0, 0.05, 0.1), (0.2, 0.0, 0.025))


def all_kinds() -> list[TerrainSpec]:
    return [
        flat_spec(),
        stepfield_spec(seed=3),
        *[irregular_spec(p, seed=5) for p in PATTERNS],
        sequence_spec(seed=7),
        sequence_spec(fields=(stepfield_spec(seed=1), flat_spec(1.1 + 2.0), irregular_spec("ramp"))),
        TerrainSpec(kind="grid", block_width=0.05, heights=GRID),
    ]


# ---- JSON ----------------------------------------------------------------------------


@pytest.mark.parametrize("spec", all_kinds(), ids=lambda s: s.kind + (":" + s.pattern if s.pattern else ""))
def test_json_round_trip(spec):
    back = TerrainSpec.from_json(spec.to_json())
    assert back == spec
    assert hash(back) == hash(spec)
    np.testing.assert_array_equal(build_terrain(back).blocks, build_terrain(spec).blocks)


def test_grid_spec_accepts_inline_lists_and_arrays():
    a = TerrainSpec(kind="grid", block_width=0.05, heights=[list(r) for r in GRID])
    b = TerrainSpec(kind="grid", block_width=0.05, heights=np.array(GRID))
    assert a == b
    assert (a.ny, a.nx) == (2, 3)


def test_corridor_dict_round_trip_and_contains():
    c = Corridor(x_start=0.5, x_end=4.8, y_min=0.0, y_max=1.1)
    assert Corridor.from_dict(c.to_dict()) == c
    inside = c.contains(np.array([0.0, 10.0, 1.0, 1.0]), np.array([0.0, 0.5, 1.1, -0.01]))
    np.testing.assert_array_equal(inside, [True, True, True, False])
    # only y counts; broadcasting
    assert c.contains(np.zeros((3, 1)), np.array([0.5, 2.0])).shape == (3, 2)


# ---- randomness ----------------------------------------------------------------------


def test_same_seed_same_blocks_different_seed_different():
    a = build_terrain(stepfield_spec(seed=11)).blocks
    b = build_terrain(stepfield_spec(seed=11)).blocks
    c = build_terrain(stepfield_spec(seed=12)).blocks
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    s1, s2 = sequence_spec(seed=4), sequence_spec(seed=5)
    assert s1 == sequence_spec(seed=4)
    assert not np.array_equal(build_terrain(s1).blocks, build_terrain(s2).blocks)


def test_stepfield_uses_pcg64_uniform_levels():
    spec = stepfield_spec(nx=7, ny=5, seed=9, levels=3, height_unit=0.02)
    k = np.random.Generator(np.random.PCG64(9)).integers(0, 3, size=(5, 7))
    t = build_terrain(spec)
    (x0, x1), = t.fields_x
    j0 = round(x0 / t.block_width)
    np.testing.assert_allclose(t.blocks[:, j0 : j0 + 7], (0.02 * k).astype(np.float32))


@pytest.mark.parametrize("spec", [stepfield_spec(seed=2, levels=5, height_unit=0.03),
                                  *[irregular_spec(p, seed=8) for p in PATTERNS],
                                  sequence_spec(seed=1)])
def test_heights_on_height_unit_lattice(spec):
    unit = spec.fields[0].height_unit if spec.kind == "sequence" else spec.height_unit
    b = build_terrain(spec).blocks.astype(np.float64)
    k = b / unit
    np.testing.assert_allclose(k, np.round(k), atol=1e-4)
    assert b.min() >= 0
    top = spec.levels if spec.kind == "irregular" else spec.levels - 1
    if spec.kind != "sequence":
        assert np.round(k).max() <= top


def test_irregular_primary_pattern_is_raised_and_fixed():
    for p in PATTERNS:
        a = build_terrain(irregular_spec(p, seed=1)).blocks
        b = build_terrain(irregular_spec(p, seed=2)).blocks
        same = a == b
        assert same.sum() >= 11, p  # the pattern does not depend on the seed
        spec = irregular_spec(p, seed=1)
        top = spec.levels * spec.height_unit  # the pattern stands one unit above the random blocks
        assert a.max() == pytest.approx(top), p
    rails = build_terrain(irregular_spec("rails", seed=0))
    j = slice(10, 21)
    np.testing.assert_allclose(rails.blocks[3, j], top, rtol=1e-6)
    np.testing.assert_allclose(rails.blocks[7, j], top, rtol=1e-6)


def test_random_sequence_specs_distinct_and_reproducible():
    a = random_sequence_specs(20, seed=1)
    assert a == random_sequence_specs(20, seed=1)
    assert random_sequence_specs(5, seed=1) == a[:5]
    assert len({s.seed for s in a}) == 20
    b = random_sequence_specs(20, seed=2)
    assert not {s.seed for s in a} & {s.seed for s in b}
    blocks = {build_terrain(s).blocks.tobytes() for s in a}
    assert len(blocks) == 20
    assert all(len(s.fields) == 3 and all(f.kind == "irregular" for f in s.fields) for s in a)


# ---- layout --------------------------------------------------------------------------


def test_sequence_layout():
    t = build_terrain(sequence_spec(seed=0))
    assert t.blocks.shape == (11, 53) and t.blocks.dtype == np.float32
    assert t.block_width == pytest.approx(0.1)
    assert t.origin == (0.0, 0.0)
    assert t.fields_x == ((1.0, 2.1), (2.1, 3.2), (3.2, 4.3))
    assert t.fields_x[-1][1] - t.fields_x[0][0] == pytest.approx(3.3)
    assert np.all(t.blocks[:, :10] == 0) and np.all(t.blocks[:, 43:] == 0)
    assert t.blocks[:, 10:43].max() > 0
    assert t.corridor == Corridor(x_start=0.5, x_end=4.8, y_min=0.0, y_max=1.1)
    assert t.start == (0.5, 0.55, 0.0)
    assert t.extent == pytest.approx((0.0, 5.3, 0.0, 1.1))


def test_single_field_layout_and_flat():
    t = build_terrain(irregular_spec("pillars"))
    assert t.blocks.shape == (11, 31)
    assert t.fields_x == ((1.0, 2.1),)
    assert t.start == (0.5, 0.55, 0.0)
    assert t.corridor.x_end == pytest.approx(2.6)
    f = build_terrain(flat_spec())
    assert f.blocks.shape == (11, 53) and not f.blocks.any()
    assert f.start == (0.5, 0.55, 0.0)
    assert f.corridor == Corridor(0.5, 4.8, 0.0, 1.1)


def test_flat_ends_rounded_up_to_whole_blocks():
    t = build_terrain(stepfield_spec(flat_before=0.25, flat_after=0.0))
    assert t.fields_x == ((0.3, 1.4),)
    assert t.start[0] == pytest.approx(0.15)
    assert t.corridor.x_end == pytest.approx(1.4)


def test_blocks_read_only():
    t = build_terrain(stepfield_spec())
    with pytest.raises(ValueError):
        t.blocks[0, 0] = 1.0


# ---- sampling ------------------------------------------------------------------------


@pytest.mark.parametrize("resolution", [0.1, 0.01, 0.005, 0.02])
def test_height_grid_matches_kron_and_height_at(resolution):
    t = build_terrain(sequence_spec(seed=2))
    grid, origin = t.height_grid(resolution)
    r = int(round(t.block_width / resolution))
    np.testing.assert_array_equal(grid, np.kron(t.blocks, np.ones((r, r), np.float32)))
    assert grid.dtype == np.float32 and origin == t.origin
    my, mx = grid.shape
    xc = origin[0] + (np.arange(mx) + 0.5) * resolution
    yc = origin[1] + (np.arange(my) + 0.5) * resolution
    np.testing.assert_array_equal(t.height_at(xc[None, :], yc[:, None]), grid)


def test_height_at_edges_and_outside():
    t = build_terrain(TerrainSpec(kind="grid", block_width=0.1, heights=GRID, flat_before=0, flat_after=0))
    # half-open cells: the lower edge belongs to the block, also at float-unfriendly edges
    assert t.height_at(0.1, 0.0) == pytest.approx(0.05)
    assert t.height_at(0.2, 0.1) == pytest.approx(0.025)
    assert t.height_at(0.0999, 0.0999) == pytest.approx(0.0)
    assert t.height_at(0.15, 0.15) == pytest.approx(0.0)
    outside = t.height_at(np.array([-0.01, 0.31, 0.05, 0.05, np.nan]), np.array([0.05, 0.05, -1e-3, 0.2, 0.05]))
    np.testing.assert_array_equal(outside, 0.0)
    assert np.shape(t.height_at(0.05, 0.05)) == ()


def test_height_grid_resolution_must_divide_block_width():
    t = build_terrain(stepfield_spec())
    for bad in (0.03, 0.3, 0.0, -0.01, math.nan):
        with pytest.raises(ValueError, match="resolution"):
            t.height_grid(bad)


# ---- import --------------------------------------------------------------------------


def test_grid_import_npy_and_csv(tmp_path):
    h = np.array([[0.0, 0.1, 0.2, 0.05], [0.3, 0.0, 0.0, 0.125], [0.01, 0.02, 0.03, 0.04]])
    np.save(tmp_path / "g.npy", h)
    np.savetxt(tmp_path / "g.csv", h, delimiter=",")
    for name in ("g.npy", "g.csv"):
        spec = grid_spec_from_file(tmp_path / name, cell=0.05)
        assert spec.kind == "grid" and (spec.ny, spec.nx) == (3, 4)
        np.testing.assert_array_equal(np.array(spec.heights), h)
        t = build_terrain(spec)
        (x0, x1), = t.fields_x
        assert (x0, x1) == (1.0, 1.2) and t.corridor.y_max == pytest.approx(0.15)
        np.testing.assert_allclose(t.blocks[:, 20:24], h.astype(np.float32))
        assert TerrainSpec.from_json(spec.to_json()) == spec


# ---- bad input -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: TerrainSpec(kind="grid", heights=((0.0, -0.1), (0.0, 0.0))), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=((0.0, math.nan),)), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=((math.inf,),)), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=(0.0, 0.1)), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=()), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=((),)), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=((0.0, 0.1), (0.0,))), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=np.zeros((2, 2, 2))), "heights"),
        (lambda: TerrainSpec(kind="grid", heights=(("a", "b"),)), "heights"),
        (lambda: TerrainSpec(kind="grid", block_width=0.0, heights=GRID), "block_width"),
        (lambda: stepfield_spec(block_width=-0.1), "block_width"),
        (lambda: stepfield_spec(block_width=math.nan), "block_width"),
        (lambda: stepfield_spec(levels=0), "levels"),
        (lambda: irregular_spec("rails", levels=0), "levels"),
        (lambda: stepfield_spec(nx=0), "nx"),
        (lambda: stepfield_spec(height_unit=-0.01), "height_unit"),
        (lambda: stepfield_spec(seed=-1), "seed"),
        (lambda: stepfield_spec(flat_before=-1.0), "flat_before"),
        (lambda: TerrainSpec(kind="mountain"), "kind"),
        (lambda: irregular_spec("spiral"), "pattern"),
        (lambda: sequence_spec(fields=()), "fields"),
        (lambda: sequence_spec(fields=(sequence_spec(seed=1),)), "fields[0].kind"),
        (lambda: sequence_spec(fields=(stepfield_spec(), stepfield_spec(ny=10))), "fields[1].ny"),
        (lambda: sequence_spec(fields=(stepfield_spec(), stepfield_spec(block_width=0.05, nx=22, ny=11))),
         "fields[1].block_width"),
        (lambda: flat_spec(length=5.25), "length"),
        (lambda: TerrainSpec.from_json('{"kind": "flat", "colour": 3}'), "colour"),
        (lambda: TerrainSpec.from_json("{not json"), "JSON"),
        (lambda: TerrainSpec.from_json('{"nx": 3}'), "kind"),
        (lambda: TerrainSpec.from_json('{"kind": "stepfield", "nx": "11"}'), "nx"),
        (lambda: Corridor(0.0, 1.0, 1.0, 0.0), "y_min"),
        (lambda: Corridor(0.0, math.inf, 0.0, 1.0), "x_end"),
    ],
)
def test_bad_input_raises_value_error_naming_field(make, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        make()


def test_bad_height_message_names_row_and_column():
    h = [[0.0] * 6 for _ in range(3)]
    h[2][5] = -0.1
    with pytest.raises(ValueError, match=r"TerrainSpec\.heights: expected finite heights >= 0 m, "
                                         r"got -0\.1 at row 2, column 5"):
        TerrainSpec(kind="grid", heights=h)


def test_bad_grid_files(tmp_path):
    (tmp_path / "ragged.csv").write_text("0,0.1,0.2\n0,0.1\n")
    (tmp_path / "neg.csv").write_text("0,0.1\n-0.2,0\n")
    np.save(tmp_path / "one_d.npy", np.zeros(4))
    (tmp_path / "g.xlsx").write_text("")
    with pytest.raises(ValueError, match="path"):
        grid_spec_from_file(tmp_path / "ragged.csv", 0.1)
    with pytest.raises(ValueError, match="heights.*row 1, column 0"):
        grid_spec_from_file(tmp_path / "neg.csv", 0.1)
    with pytest.raises(ValueError, match="heights.*2-D"):
        grid_spec_from_file(tmp_path / "one_d.npy", 0.1)
    with pytest.raises(ValueError, match="path"):
        grid_spec_from_file(tmp_path / "g.xlsx", 0.1)
    with pytest.raises(ValueError, match="path"):
        grid_spec_from_file(tmp_path / "missing.npy", 0.1)
    np.save(tmp_path / "ok.npy", np.zeros((2, 2)))
    with pytest.raises(ValueError, match="block_width"):
        grid_spec_from_file(tmp_path / "ok.npy", 0.0)


def test_terrain_rejects_bad_blocks():
    spec = flat_spec()
    corridor = Corridor(0.5, 4.8, 0.0, 1.1)
    with pytest.raises(ValueError, match="Terrain.blocks"):
        Terrain(np.array([[0.0, -1.0]]), 0.1, (0.0, 0.0), corridor, (0.5, 0.5, 0.0), spec)
    with pytest.raises(ValueError, match="Terrain.blocks"):
        Terrain(np.zeros(3), 0.1, (0.0, 0.0), corridor, (0.5, 0.5, 0.0), spec)
