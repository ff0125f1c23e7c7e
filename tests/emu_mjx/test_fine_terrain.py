"""Fine terrain (issue 17): a user's grid at any resolution, as merged boxes or a height field.

References: the grid itself (the boxes must paint it back exactly), brute-force distances
(every box a collider can reach is in its window), the same field as 10 cm blocks (the
robot must not notice the 1 cm drawing), native MuJoCo (MJX must agree within the
tolerance of tests/emu_mjx/test_parity.py) and the project's world model (a 2 cm bump on
1 cm rubble appears in the fused height map).
"""

import jax
import numpy as np
import pytest

from emu_mjx import TerrainSpec, build_terrain, make_backend, stepfield_spec
from emu_mjx.colliders import (
    box_table,
    box_windows,
    build_box_windows,
    choose_representation,
    merge_boxes,
    row_runs,
)
from emu_mjx.sim import TerrainBatch
from emu_mjx.terrain import field_blocks, rubble_heights

B = 16


def _drawn(spec, cell_per_block=10):
    b = field_blocks(spec)
    return np.repeat(np.repeat(b, cell_per_block, 0), cell_per_block, 1)


def _gaps(a, b):
    dpos = np.hypot(*(a.pose[:, :2] - b.pose[:, :2]).T)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (a.pose[:, 2] - b.pose[:, 2])))))
    return dpos, dyaw


def test_merged_boxes_paint_the_grid_back_exactly():
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 4, (7, 9)) * 0.02
    grid = coarse.repeat(3, 0).repeat(5, 1)  # blocky, 21 x 45
    grid[4, 7] = 0.013  # one odd cell
    boxes = merge_boxes(grid)
    painted = np.zeros_like(grid)
    cover = np.zeros(grid.shape, int)
    for r0, r1, c0, c1, top in boxes:
        painted[int(r0):int(r1), int(c0):int(c1)] = top
        cover[int(r0):int(r1), int(c0):int(c1)] += 1
    np.testing.assert_array_equal(painted, grid)
    assert cover.max() == 1 and np.all((cover == 1) == (grid > 0))
    # one box per raised run of the 7 x 9 field (3 rows each), the odd cell splitting one in three
    assert len(boxes) <= row_runs(coarse) + 2


def test_every_box_a_collider_can_reach_is_in_its_window():
    rng = np.random.default_rng(1)
    grid = (rng.integers(0, 3, (6, 8)) * 0.02).repeat(4, 0).repeat(4, 1)
    cell, reach = 0.025, 0.06
    boxes = merge_boxes(grid)
    table = box_table(boxes, grid.shape, cell, reach)
    pts = rng.uniform([-0.1, -0.1], [grid.shape[1] * cell + 0.1, grid.shape[0] * cell + 0.1], (2000, 2))
    x0, x1, y0, y1 = boxes[:, 2] * cell, boxes[:, 3] * cell, boxes[:, 0] * cell, boxes[:, 1] * cell
    for x, y in pts:
        gap = np.hypot(np.maximum(np.maximum(x0 - x, x - x1), 0), np.maximum(np.maximum(y0 - y, y - y1), 0))
        i = min(max(int(np.floor(y / cell)), 0), grid.shape[0] - 1)
        j = min(max(int(np.floor(x / cell)), 0), grid.shape[1] - 1)
        assert set(np.flatnonzero(gap <= reach)) <= set(table[i, j][table[i, j] >= 0].tolist()), (x, y)


def test_box_windows_numpy_equals_jax():
    import jax.numpy as jnp

    grids = np.stack([_drawn(stepfield_spec(seed=s), 5) for s in (1, 2)]).astype(np.float32)
    w = build_box_windows(grids, np.zeros((2, 2)), 0.02, 0.08)
    rng = np.random.default_rng(3)
    centres = np.stack([rng.uniform(-0.2, 1.3, (4, 7)), rng.uniform(-0.2, 1.3, (4, 7)), np.zeros((4, 7))], -1)
    k = np.array([0, 1, 1, 0])
    want = box_windows(centres, w.geoms, w.table, np.zeros((2, 2)), k, 0.02)
    got = jax.jit(lambda c, kk: box_windows(c, jnp.asarray(w.geoms), jnp.asarray(w.table), jnp.zeros((2, 2)), kk,
                                            0.02, jnp))(centres, k)
    for a, b in zip(want, got):
        np.testing.assert_allclose(np.asarray(b), a, atol=1e-6)


def test_the_representation_follows_the_data():
    blocks = build_terrain(stepfield_spec(nx=43, seed=3))
    fine = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=_drawn(stepfield_spec(nx=43, seed=3))))
    rubble = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=200, ny=110)))

    def choose(t, override="auto"):
        tb = TerrainBatch.from_terrains([t])
        return choose_representation(tb.blocks, tb.origins, tb.block_width, 0.075, override)

    assert (choose(blocks), choose(fine), choose(rubble)) == ("blocks", "boxes", "hfield")
    assert choose(fine, "hfield") == "hfield"
    with pytest.raises(ValueError, match="representation"):
        choose(fine, "mesh")
    with pytest.raises(ValueError, match="'boxes' needs a blocky grid"):
        make_backend("native", [rubble], representation="boxes")


def _runs(backend, poses, keys):
    ti = np.zeros(len(poses), int)
    start = backend.teleport(ti, poses, keys)
    return start, backend.run_actions(ti, start.state, np.arange(len(poses)) % 8, keys)


def _poses(n, seed, x=(1.0, 2.1)):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(*x, n), rng.uniform(0.35, 0.75, n), rng.uniform(-0.5, 0.5, n)], 1)


def test_a_block_field_and_its_1cm_drawing_give_the_same_outcomes():
    spec = stepfield_spec(nx=22, seed=5)
    coarse = make_backend("native", [build_terrain(spec)])
    fine = make_backend("native", [build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=_drawn(spec)))])
    assert (coarse.representation, fine.representation) == ("blocks", "boxes")
    poses, keys = _poses(B, 4, (1.0, 3.2)), jax.random.split(jax.random.PRNGKey(4), B)
    a, b = _runs(coarse, poses, keys), _runs(fine, poses, keys)
    for j in (0, 1):
        dpos, dyaw = _gaps(a[j], b[j])
        close = (dpos < 0.01) & (dyaw < 1.0)
        assert close.mean() >= 0.75, (j, dpos, dyaw)  # test_parity.py's stepfield bound
    np.testing.assert_array_equal(a[1].outcome, b[1].outcome)
    assert a[1].tilt.max() > np.radians(3)  # the runs met the posts


@pytest.fixture(scope="module")
def fine_stepfield():
    spec = stepfield_spec(seed=3)
    return build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=_drawn(spec)))


def test_mjx_agrees_with_native_on_a_1cm_stepfield(fine_stepfield):
    poses, keys = _poses(8, 0), jax.random.split(jax.random.PRNGKey(0), 8)
    nat, mjx = make_backend("native", [fine_stepfield]), make_backend("mjx", [fine_stepfield])
    assert nat.representation == mjx.representation == "boxes"
    a, b = _runs(nat, poses, keys), _runs(mjx, poses, keys)
    dpos, dyaw = _gaps(a[0], b[0])
    assert dpos.max() < 0.01 and dyaw.max() < 1.0, (dpos, dyaw)
    dpos, dyaw = _gaps(a[1], b[1])
    assert ((dpos < 0.01) & (dyaw < 1.0)).mean() >= 0.75, (dpos, dyaw)  # float32 stepfield bound


@pytest.mark.xfail(strict=True, reason="issue 17 open: MJX's hfield contacts (4 manifold points of prism "
                   "sphere_convex tests) differ from MuJoCo's (one per penetrating prism); measured 0.1-12 degree "
                   "gaps after a teleport and different outcomes (docs/decisions.md, Fine terrain)")
def test_mjx_agrees_with_native_on_1cm_rubble():
    rubble = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=110, ny=110, seed=1)))
    poses, keys = _poses(8, 0), jax.random.split(jax.random.PRNGKey(0), 8)
    nat, mjx = make_backend("native", [rubble]), make_backend("mjx", [rubble])
    assert nat.representation == mjx.representation == "hfield"
    a, b = _runs(nat, poses, keys), _runs(mjx, poses, keys)
    for j in (0, 1):
        dpos, dyaw = _gaps(a[j], b[j])
        assert ((dpos < 0.01) & (dyaw < 1.0)).mean() >= 0.75, (j, dpos, dyaw)


def test_native_height_field_carries_the_robot_over_rubble():
    """The robot rests on the rubble under its wheels: between the lowest and the highest
    point of the grid within its reach, not on the floor below nor through the field."""
    h = rubble_heights(nx=110, ny=110, seed=2, boulders=0) + 0.03
    t = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=h))
    be = make_backend("native", [t])
    assert be.representation == "hfield"
    poses, keys = _poses(8, 1), jax.random.split(jax.random.PRNGKey(1), 8)
    start = be.teleport(np.zeros(8, int), poses, keys)
    z = start.state.qpos[:, 2] - be.robot.rest_height
    top = be.terrains.max_height_near(np.zeros(8, int), start.pose[:, :2], 0.3)
    assert np.all(z > h.min() - 0.005) and np.all(z < top + 0.005), (z, top)


def test_the_sensors_see_a_2cm_bump_on_1cm_rubble():
    from cloning.core import world_model as wm
    from emu_mjx.sensors import SensorParams, camera_arrays, rpy_to_matrix, sense_numpy

    base = rubble_heights(nx=200, ny=110, seed=4, roughness=0.003, boulders=0)
    bumped = base.copy()
    bumped[54:56, 89:91] += 0.02  # 2 x 2 cm, 2 cm high, 0.7 m ahead of the robot
    params = SensorParams().noiseless()
    cam = wm.Camera(*camera_arrays(params))
    p = np.array([0.2, 0.55, 0.10 + base[55, 20]])
    maps = []
    for heights in (base, bumped):
        t = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=heights, flat_before=0, flat_after=0))
        grid, origin = t.height_grid(t.block_width)  # the user's own grid and cell
        frame = sense_numpy(np.random.default_rng(0), grid, t.block_width, origin, p, rpy_to_matrix(0, 0, 0),
                            (0.0, 1.1, 0.0), params)
        state = wm.update(wm.init_state(), frame, cam)
        maps.append(wm.robot_grid(state).height)
    gx, gy = wm.WorldModelParams().grid_centres()
    bump_x, bump_y = (89 + 1) * 0.01 - p[0], (54 + 1) * 0.01 - p[1]
    near = (np.abs(gx[:, None] - bump_x) < 0.012) & (np.abs(gy[None, :] - bump_y) < 0.012)
    diff = maps[1] - maps[0]
    assert np.nanmax(np.where(near, diff, np.nan)) > 0.015
    far = (np.abs(gx[:, None] - bump_x) > 0.05) | (np.abs(gy[None, :] - bump_y) > 0.05)
    assert np.nanmax(np.abs(np.where(far, diff, np.nan))) < 0.005
