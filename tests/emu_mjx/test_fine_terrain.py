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

from emu_mjx import TerrainSpec, build_terrain, make_backend, rubble_heights, stepfield_spec
from emu_mjx.colliders import (
    HFIELD_PHYSICS_CELL,
    box_table,
    box_windows,
    build_box_windows,
    choose_representation,
    hfield_stride,
    merge_boxes,
    row_runs,
)
from emu_mjx.scene import HFIELD_SOLVER_ITERATIONS
from emu_mjx.sim import TerrainBatch
from emu_mjx.terrain import field_blocks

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


def test_the_physics_field_cell_follows_the_grid():
    """"auto" gives a height field about HFIELD_PHYSICS_CELL (2 cm) cells under a finer
    grid and the grid's own cells otherwise; `hfield_cell=<the grid's cell>` asks for the
    exact grid. Both backends take the stride from `colliders.hfield_stride`."""
    assert HFIELD_PHYSICS_CELL == 0.02
    assert [hfield_stride(c) for c in (0.01, 0.015, 0.02, 0.05, 0.005)] == [2, 1, 1, 1, 4]
    assert (hfield_stride(0.01, 0.01), hfield_stride(0.01, 0.03), hfield_stride(0.01, 0.001)) == (1, 3, 1)
    with pytest.raises(ValueError, match="hfield_cell"):
        hfield_stride(0.01, 0.0)
    for cell, kw, stride in ((0.01, {}, 2), (0.01, {"hfield_cell": 0.01}, 1), (0.015, {}, 1), (0.02, {}, 1)):
        n = int(round(1.1 / cell))
        t = build_terrain(TerrainSpec(kind="grid", block_width=cell, heights=rubble_heights(nx=n, ny=n, cell=cell)))
        be = make_backend("native", [t], nthread=1, **kw)
        assert (be.representation, be.hfield_stride) == ("hfield", stride), (cell, kw)
        assert be.model.hfield_nrow[0] == -(-n // stride) + 2 * int(np.ceil(0.5 / (stride * cell) - 1e-9)), (cell, kw)
        assert be.terrains.block_width == cell  # the sensors' grid (Terrain.blocks at its cell) is the user's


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


@pytest.fixture(scope="module")
def fine_mjx(fine_stepfield):
    """One MJX backend (merged boxes) of `fine_stepfield` for the module: its rollout program
    (batches of up to 8 pad to 8) is traced and compiled once for both tests that use it."""
    return make_backend("mjx", [fine_stepfield])


def test_mjx_agrees_with_native_on_a_1cm_stepfield(fine_stepfield, fine_mjx):
    poses, keys = _poses(8, 0), jax.random.split(jax.random.PRNGKey(0), 8)
    nat, mjx = make_backend("native", [fine_stepfield]), fine_mjx
    assert nat.representation == mjx.representation == "boxes"
    a, b = _runs(nat, poses, keys), _runs(mjx, poses, keys)
    dpos, dyaw = _gaps(a[0], b[0])
    assert dpos.max() < 0.01 and dyaw.max() < 1.0, (dpos, dyaw)
    dpos, dyaw = _gaps(a[1], b[1])
    assert ((dpos < 0.01) & (dyaw < 1.0)).mean() >= 0.75, (dpos, dyaw)  # float32 stepfield bound


def test_height_field_contacts_match_native_mujoco():
    """`hfield_sphere_contacts` (float32, as MJX runs it) against MuJoCo's own contacts
    for a wheel sphere pressed into 1 cm and 2 cm rubble fields: one contact per
    penetrating prism, the same depths, points and normals."""
    import jax.numpy as jnp
    import mujoco
    from mujoco.mjx._src import mesh
    from mujoco.mjx._src.collision_types import GeomInfo

    from emu_mjx.mjx_collision import hfield_sphere_contacts

    t = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=200, ny=110, seed=1)))
    fn = jax.jit(hfield_sphere_contacts, static_argnums=(2, 3))
    rng = np.random.default_rng(0)
    compared = 0
    for cell in (0.01, 0.02):
        be = make_backend("native", [t], hfield_cell=cell, nthread=1)
        m = be._run_models(np.ones(1), np.zeros(1, int))[0]
        d = mujoco.MjData(m)
        field, wheel = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "terrain"), int(be._collider_ids[0])
        r = float(m.geom_size[wheel, 0])
        sub = tuple(int(np.ceil(2 * r / (2 * m.hfield_size[0, i] / (n - 1)))) + 1
                    for i, n in ((0, m.hfield_ncol[0]), (1, m.hfield_nrow[0])))
        for _ in range(40):
            xy = rng.uniform([0.4, 0.2], [2.6, 0.9])
            clear = be.terrains.sphere_clearance(np.zeros(1, int), xy[None], r)[0]
            d.qpos[:] = 0
            d.qpos[3] = 1
            d.qpos[:3] = np.r_[xy, clear - rng.uniform(0.0, 0.008)] - be._offsets[0]
            mujoco.mj_forward(m, d)
            mine = [i for i in range(d.ncon) if wheel in (d.contact.geom1[i], d.contact.geom2[i])]
            want = np.array([np.r_[d.contact.dist[i], d.contact.pos[i], d.contact.frame[i, :3]] for i in mine])
            hf = mesh.hfield(m, 0).replace(pos=jnp.asarray(d.geom_xpos[field], jnp.float32),
                                           mat=jnp.asarray(d.geom_xmat[field].reshape(3, 3), jnp.float32))
            sphere = GeomInfo(jnp.asarray(d.geom_xpos[wheel], jnp.float32), jnp.eye(3), jnp.asarray(m.geom_size[wheel]))
            dist, pos, n = (np.asarray(a, np.float64) for a in fn(hf, sphere, sub, 50))
            got = np.c_[dist, pos, n][dist < 0]
            if len(want) >= 50:  # MuJoCo's cap (mjMAXCONPAIR) keeps the first 50 it meets, we the deepest
                continue
            assert len(got) == len(want) or np.any(np.abs(want[:, 0]) < 1e-5), (len(got), len(want))
            if len(got) != len(want) or not len(want):
                continue
            free = list(range(len(got)))  # match each native contact with the nearest of ours
            for w in want:
                j = min(free, key=lambda i: np.abs(got[i] - w).max())
                free.remove(j)
                np.testing.assert_allclose(got[j], w, atol=2e-5)
            compared += len(want)
    assert compared > 100


@pytest.fixture(scope="module")
def rubble_runs():
    """Native and MJX teleports + actions on 1 cm rubble on the field a user gets ("auto":
    2 cm physics cells)."""
    rubble = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=200, ny=110, seed=1),
                                       flat_before=0.5, flat_after=0.5))
    poses, keys = _poses(B, 0, (0.6, 2.4)), jax.random.split(jax.random.PRNGKey(0), B)
    nat, mjx = make_backend("native", [rubble]), make_backend("mjx", [rubble])
    assert nat.representation == mjx.representation == "hfield" and nat.hfield_stride == mjx.hfield_stride == 2
    assert nat.model.opt.iterations == mjx.mj_model.opt.iterations == HFIELD_SOLVER_ITERATIONS > nat.physics.iterations
    return _runs(nat, poses, keys), _runs(mjx, poses, keys)


def test_mjx_agrees_with_native_on_rubble_teleports(rubble_runs):
    (a0, a1), (b0, b1) = rubble_runs
    dpos, dyaw = _gaps(a0, b0)
    assert ((dpos < 0.01) & (dyaw < 1.0)).mean() >= 0.75, (dpos, dyaw)  # the float32 parity bound
    np.testing.assert_array_equal(a1.outcome, b1.outcome)


def test_mjx_agrees_with_native_on_rubble_actions(rubble_runs):
    """After an action (1 s drive, 0.5 s braked) on the default rubble field, within the
    block parity bound: both solvers converge there at `HFIELD_SOLVER_ITERATIONS` (at the
    block fields' 4 iterations 7 of these 16 runs were within it; docs/decisions.md)."""
    (_, a1), (_, b1) = rubble_runs
    dpos, dyaw = _gaps(a1, b1)
    assert ((dpos < 0.01) & (dyaw < 1.0)).mean() >= 0.75, (dpos, dyaw)


def test_mjx_action_fn_runs_merged_boxes_as_run_actions(fine_mjx):
    """The one-robot rollout of `MjxBackend.action_fn` (cloning.evaluate.episodes_jax) on
    a 1 cm stepfield (merged boxes) ends where `run_actions` ends."""
    import jax.numpy as jnp

    be = fine_mjx
    poses, keys = _poses(2, 6), jax.random.split(jax.random.PRNGKey(6), 2)
    start, want = _runs(be, poses, keys)
    from emu_mjx.robot import ATOMIC_ACTIONS
    from emu_mjx.sim import draw_run_noise

    noise = draw_run_noise(keys, be.physics)
    speeds = np.array([(a.left, a.right) for a in ATOMIC_ACTIONS])[np.arange(2) % 8] * be.robot.max_wheel_speed
    targets = speeds * np.stack([noise.gain_left, noise.gain_right], 1)
    terrain = jax.tree.map(lambda x: x[0], be.action_terrains())
    fn = jax.jit(jax.vmap(be.action_fn(), in_axes=(None, None, 0, 0, 0, 0)))
    f = jnp.float32
    qpos, _, _ = fn(terrain, jnp.asarray(be.terrains.origins[0], f), jnp.asarray(start.state.qpos, f),
                    jnp.asarray(start.state.qvel, f), jnp.asarray(targets, f), jnp.asarray(noise.friction, f))
    np.testing.assert_allclose(np.asarray(qpos)[:, :3], want.state.qpos[:, :3], atol=2e-3)
    assert np.abs(want.state.qpos[:, :2] - start.state.qpos[:, :2]).max() > 0.05  # the actions moved the robot


def _rubble(seed):
    h = rubble_heights(nx=200, ny=110, seed=seed)
    return build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=h, flat_before=0.5, flat_after=0.5))


@pytest.mark.parametrize("seed", [1, 2])
def test_the_auto_field_gives_the_exact_1cm_fields_outcomes(seed):
    """The default ("auto", 2 cm physics cells under 1 cm rubble) against the exact 1 cm
    field (`hfield_cell=0.01`, the reference): every outcome code of 16 teleports + actions
    equal (here all "going": no run flips, sticks or leaves on one field and not on the
    other), rest poses near. Not within 1 cm / 1 degree: the 1 cm field is not within that
    of itself raised 0.1 mm either (docs/decisions.md, Fine terrain)."""
    t = _rubble(seed)
    poses, keys = _poses(B, 0, (0.6, 2.4)), jax.random.split(jax.random.PRNGKey(0), B)
    exact, auto = make_backend("native", [t], hfield_cell=0.01), make_backend("native", [t])
    assert (exact.hfield_stride, auto.hfield_stride) == (1, 2)
    a, b = _runs(exact, poses, keys), _runs(auto, poses, keys)
    for j in (0, 1):
        np.testing.assert_array_equal(a[j].outcome, b[j].outcome)
        dpos, dyaw = _gaps(a[j], b[j])
        assert np.median(dpos) < 0.03 and np.median(dyaw) < 5.0, (j, dpos, dyaw)
    travel = np.hypot(*(a[1].pose[:, :2] - a[0].pose[:, :2]).T)
    assert np.median(travel) > 0.05  # the actions moved the robots over the rubble


def _thrown(poses, start):
    """(B,) bool: a drop of a few cm onto rubble that ends flipped, more than 30 cm away or
    below the floor: a blown-up step, not physics."""
    moved = np.hypot(*(start.pose[:, :2] - poses[:, :2]).T)
    return (start.tilt > np.radians(70)) | (moved > 0.3) | (start.state.qpos[:, 2] < 0)


def test_dropped_robots_stay_on_the_rubble():
    """128 drops at any yaw on the default (2 cm) field. Dropped from above the highest cell
    within reach (before 2026-12-18), runs 22, 55 and 116 here fell up to 12 cm onto a
    boulder and were thrown 35-83 cm (10 ms steps: the wheels bounce off at 1.3 m/s)."""
    t = _rubble(4)
    poses = _poses(128, 9, (0.8, 2.2))
    poses[:, 2] = np.random.default_rng(10).uniform(-np.pi, np.pi, 128)
    start = make_backend("native", [t]).teleport(np.zeros(128, int), poses, jax.random.split(jax.random.PRNGKey(9), 128))
    assert not np.any(_thrown(poses, start)), np.flatnonzero(_thrown(poses, start))


def test_sensing_grid_keeps_a_grid_whose_cell_does_not_divide_the_sensing_cell():
    from cloning.evaluate.cloned import make_sensor
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import SensorParams, sense_numpy, sensing_grid

    blocks = build_terrain(stepfield_spec(nx=12, seed=1))
    h, origin, cell = sensing_grid(blocks, 0.01)
    want, _ = blocks.height_grid(0.01)
    assert cell == 0.01 and h.shape == (110, 120 + 200)
    np.testing.assert_array_equal(h, want)
    scan = build_terrain(TerrainSpec(kind="grid", block_width=0.015, heights=rubble_heights(nx=80, ny=74, cell=0.015)))
    with pytest.raises(ValueError, match="divides the block width"):
        scan.height_grid(0.01)
    h, origin, cell = sensing_grid(scan, 0.01)
    assert cell == 0.015
    np.testing.assert_array_equal(h, scan.blocks.astype(np.float32))
    qpos = np.array([[0.6, 0.55, 0.1 + scan.blocks.max(), 1, 0, 0, 0, 0, 0, 0, 0]])
    frame = make_sensor([scan], cell=0.01, params=SensorParams().noiseless())(np.zeros(1, int), qpos, 0, [0])[0]
    goal = np.array([scan.corridor.y_min, scan.corridor.y_max, 0.0])
    ref = sense_numpy(np.random.default_rng(0), scan.blocks, 0.015, scan.origin, qpos[0, :3],
                      quat_to_matrix(qpos[:, 3:7], np)[0], goal, SensorParams().noiseless())
    np.testing.assert_array_equal(frame.range, ref.range)
    assert np.isfinite(frame.range).mean() > 0.5


@pytest.mark.parametrize("hfield_cell", [None, 0.01])
def test_native_height_field_carries_the_robot_over_rubble(hfield_cell):
    """The robot rests on the rubble under its wheels: between the lowest and the highest
    point of the grid within its reach, not on the floor below nor through the field (the
    auto 2 cm field and the exact 1 cm one)."""
    h = rubble_heights(nx=110, ny=110, seed=2, boulders=0) + 0.03
    t = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=h))
    be = make_backend("native", [t], hfield_cell=hfield_cell)
    assert be.representation == "hfield"
    poses, keys = _poses(8, 1), jax.random.split(jax.random.PRNGKey(1), 8)
    start = be.teleport(np.zeros(8, int), poses, keys)
    z = start.state.qpos[:, 2] - be.robot.rest_height
    tb = be.terrains
    centres = (np.indices(tb.blocks.shape[1:])[::-1].reshape(2, -1).T + 0.5) * tb.block_width + tb.origins[0]
    near = np.hypot(*(centres[None] - start.pose[:, None, :2]).transpose(2, 0, 1)) < 0.3
    top = np.where(near, tb.blocks[0].reshape(-1)[None], 0.0).max(1)  # the highest cell within 30 cm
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
