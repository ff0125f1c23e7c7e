"""Native-backend behaviour: teleport, atomic actions, outcomes, determinism, bad input."""

import jax
import numpy as np
import pytest

from emu_mjx import Outcome, PhysicsParams, RobotParams, TerrainSpec, build_terrain, flat_spec, make_backend
from emu_mjx.scene import window_half_width, window_positions
from emu_mjx.sim import classify_outcomes, poses_from_qpos


def keys(n, seed=0):
    return jax.random.split(jax.random.PRNGKey(seed), n)


def grid_terrain(heights):
    # no flat lead-in: grid column j spans x in [0.1 j, 0.1 (j + 1))
    return build_terrain(TerrainSpec(kind="grid", heights=tuple(map(tuple, heights)), block_width=0.1,
                                     flat_before=0.0, flat_after=0.0))


@pytest.fixture(scope="module")
def flat():
    return make_backend("native", [build_terrain(flat_spec())])


@pytest.fixture(scope="module")
def flat_rest(flat):
    res = flat.teleport(np.zeros(8, int), np.tile([1.5, 0.55, 0.0], (8, 1)), keys(8))
    return res


def test_collider_positions_are_the_compiled_scenes():
    from emu_mjx.scene import collider_ids, collider_offsets, collider_positions

    be = make_backend("native", [build_terrain(flat_spec())], nthread=1)
    want = collider_offsets(be.model, collider_ids(be.model, be.robot))  # MuJoCo's kinematics at rest
    np.testing.assert_allclose(collider_positions(be.robot), want, atol=1e-9)


def test_a_drop_pose_is_just_clear_of_the_blocks_under_the_colliders():
    """MuJoCo's own contacts at drop poses on a stepfield, against the drop height less
    its 5 mm: 1 mm higher no collider touches a block, 1 mm lower one does and none is
    more than 1 mm deep (the height follows the colliders' own cells, not the highest
    block within reach)."""
    import mujoco

    from emu_mjx import random_sequence_specs
    from emu_mjx.sim import draw_run_noise, teleport_qpos

    be = make_backend("native", [build_terrain(random_sequence_specs(1, 5)[0])], nthread=1)
    rng = np.random.default_rng(2)
    poses = np.stack([rng.uniform(1.0, 3.2, 12), rng.uniform(0.35, 0.75, 12), rng.uniform(-np.pi, np.pi, 12)], 1)
    qpos = teleport_qpos(be.terrains, be.robot, np.zeros(12, int), poses, draw_run_noise(keys(12), be.physics))
    m = be._run_models(np.ones(1), np.zeros(1, int))[0]
    d = mujoco.MjData(m)

    def deepest(q, dz):
        q = q.copy()
        q[2] += dz
        be._lay_windows([m.geom_pos], [(m.geom_size, m.geom_rbound, m.geom_aabb)], np.zeros(1, int), q[None])
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        return -d.contact.dist[: d.ncon].min() if d.ncon else -np.inf

    above, below = (np.array([deepest(q, dz) for q in qpos]) for dz in (-0.004, -0.006))
    assert np.all(above <= 0), above
    assert np.all((below > 0) & (below <= 0.001 + 1e-6)), below


def test_teleport_settles_at_rest_height(flat_rest):
    p = RobotParams()
    assert np.all(flat_rest.at_rest)
    assert np.allclose(flat_rest.state.qpos[:, 2], p.rest_height, atol=0.005)
    assert np.all(np.abs(flat_rest.pose[:, :2] - [1.5, 0.55]) < 0.02)  # jitter is 5 mm
    assert np.all(flat_rest.tilt < np.radians(1))


def test_atomic_actions_on_flat_ground(flat, flat_rest):
    res = flat.run_actions(np.zeros(8, int), flat_rest.state, np.arange(8), keys(8, 1))
    d = res.pose - flat_rest.pose
    dyaw = np.degrees(np.angle(np.exp(1j * d[:, 2])))
    dx = d[:, 0]
    assert np.all(res.at_rest)
    fl, f, fr, sl, sr, bl, b, br = range(8)
    assert 0.18 < dx[f] < 0.26 and abs(dyaw[f]) < 2
    assert -0.26 < dx[b] < -0.18 and abs(dyaw[b]) < 2
    assert dyaw[sl] > 20 and dyaw[sr] < -20 and abs(dx[sl]) < 0.03 and abs(dx[sr]) < 0.03
    assert dx[fl] > 0.08 and dyaw[fl] > 5 and dx[fr] > 0.08 and dyaw[fr] < -5
    # reversing with the wheel turned left: rear swings left, heading turns clockwise
    assert dx[bl] < -0.08 and dyaw[bl] < -5 and dx[br] < -0.08 and dyaw[br] > 5
    assert np.all(res.outcome == Outcome.GOING)


def test_same_key_same_result_and_keys_matter(flat, flat_rest):
    a = np.full(8, 1)
    r1 = flat.run_actions(np.zeros(8, int), flat_rest.state, a, keys(8, 5))
    r2 = flat.run_actions(np.zeros(8, int), flat_rest.state, a, keys(8, 5))
    r3 = flat.run_actions(np.zeros(8, int), flat_rest.state, a, keys(8, 6))
    np.testing.assert_array_equal(r1.state.qpos, r2.state.qpos)
    assert np.abs(r1.state.qpos - r3.state.qpos).max() > 1e-4  # friction and motor gains differ


def test_goal_line_and_corridor_exit(flat, flat_rest):
    s = flat_rest.state[:2]
    res = flat.run_actions(np.zeros(2, int), s, np.array([1, 1]), keys(2), goal_x=np.array([1.6, 2.5]))
    assert list(res.outcome) == [Outcome.GOAL, Outcome.GOING]
    edge = flat.teleport(np.zeros(1, int), np.array([[1.5, 1.0, np.pi / 2]]), keys(1))
    out = flat.run_actions(np.zeros(1, int), edge.state, np.array([1]), keys(1))
    assert out.outcome[0] == Outcome.LEFT_CORRIDOR


def test_wall_makes_the_robot_stuck_and_belly_high_centres():
    h = np.zeros((11, 40))
    h[:, 20:] = 0.3  # a wall across the corridor at x = 2.0
    h[5, 10] = 0.095  # a pillar taller than the ground clearance, under the belly at x = 1.05
    # no pose jitter: the front wheels 2 mm from the wall (a wheel over the wall's edge drops onto its top)
    be = make_backend("native", [grid_terrain(h)], physics=PhysicsParams(pose_jitter=(0.0, 0.0)))
    p = RobotParams()
    start = be.teleport(np.zeros(2, int), np.array([[2.0 - p.wheelbase / 2 - p.wheel_radius - 0.002, 0.55, 0.0],
                                                    [1.05, 0.55, 0.0]]), keys(2))
    # on the pillar the belly carries the robot: the chassis sits well above its rest height
    assert start.state.qpos[1, 2] > p.rest_height + 0.02
    out = be.run_actions(np.zeros(1, int), start.state[:1], np.array([1]), keys(1))
    assert out.outcome[0] == Outcome.STUCK
    assert out.pose[0, 0] < 2.0 - p.wheelbase / 2


def test_classify_outcomes_flipped_and_precedence():
    q0 = np.zeros((3, 11))
    q0[:, 3] = 1.0
    q1 = q0.copy()
    q1[0, 3:7] = [0.0, 1.0, 0.0, 0.0]  # upside down
    q1[1, 0] = 2.0  # past the goal line
    q1[2, 1] = 5.0  # out of the corridor and past the goal: leaving wins
    q1[2, 0] = 2.0
    out = classify_outcomes(q0, q1, np.zeros((3, 10)), np.tile([0.0, 1.1], (3, 1)), np.full(3, 1.0))
    assert list(out) == [Outcome.FLIPPED, Outcome.GOAL, Outcome.LEFT_CORRIDOR]
    pose, tilt = poses_from_qpos(q1)
    assert np.isclose(tilt[0], np.pi)


def test_window_covers_every_block_a_collider_can_touch():
    rng = np.random.default_rng(0)
    blocks = rng.integers(1, 4, (11, 30)).astype(np.float32) * 0.025
    bw, r = 0.1, RobotParams().wheel_radius
    k = window_half_width(r, bw)
    centres = np.c_[rng.uniform(-0.2, 3.2, (200, 1)), rng.uniform(-0.2, 1.3, (200, 1)), np.zeros((200, 1))]
    for c in centres:
        pos = window_positions(c[None], blocks, np.zeros(2), bw, (k,))
        # every block whose square comes within r of the centre is in the window
        j, i = np.meshgrid(np.arange(30), np.arange(11))
        dx = np.maximum(np.abs(c[0] - (j + 0.5) * bw) - bw / 2, 0)
        dy = np.maximum(np.abs(c[1] - (i + 0.5) * bw) - bw / 2, 0)
        near = np.hypot(dx, dy) <= r
        want = {(round((jj + 0.5) * bw, 6), round((ii + 0.5) * bw, 6)) for ii, jj in zip(i[near], j[near])}
        got = {(round(x, 6), round(y, 6)) for x, y, z in pos if z > -1}
        assert want <= got


def test_window_positions_of_collider_groups_equal_one_collider_at_a_time():
    # window_positions lays consecutive colliders of one half width together
    from emu_mjx import random_sequence_specs
    from emu_mjx.sim import TerrainBatch

    tb = TerrainBatch.from_terrains([build_terrain(s) for s in random_sequence_specs(3, 5)])
    rng = np.random.default_rng(0)
    k = rng.integers(0, 3, 40)
    c = np.stack([rng.uniform(-0.5, 4.5, (40, 7)), rng.uniform(-0.5, 1.6, (40, 7)), rng.uniform(0, 0.2, (40, 7))], -1)
    for hw in ((1,) * 7, (2,) * 7, (3,) * 7, (1, 1, 2, 2, 2, 1, 3)):
        want = np.concatenate([window_positions(c[:, i:i + 1], tb.blocks[k], tb.origins[k], tb.block_width, hw[i:i + 1])
                               for i in range(7)], 1)
        got = window_positions(c, tb.blocks[k], tb.origins[k], tb.block_width, hw)
        assert np.array_equal(got, want)


def test_bad_input_gets_clear_errors(flat, flat_rest):
    z = np.zeros(1, int)
    with pytest.raises(ValueError, match=r"poses\[0\].*off terrain"):
        flat.teleport(z, np.array([[-3.0, 0.5, 0.0]]), keys(1))
    with pytest.raises(ValueError, match="poses"):
        flat.teleport(z, np.array([[np.nan, 0.5, 0.0]]), keys(1))
    with pytest.raises(ValueError, match="terrain_index"):
        flat.teleport(np.array([3]), np.array([[1.0, 0.5, 0.0]]), keys(1))
    with pytest.raises(ValueError, match="unknown atomic action 8"):
        flat.run_actions(z, flat_rest.state[:1], np.array([8]), keys(1))
    with pytest.raises(ValueError, match="actions"):
        flat.run_actions(z, flat_rest.state[:1], np.array([0.5]), keys(1))
    with pytest.raises(ValueError, match="keys"):
        flat.run_actions(z, flat_rest.state[:1], np.array([1]), np.zeros((1, 3), np.uint32))
    with pytest.raises(ValueError, match="backend"):
        make_backend("gpu-magic", [build_terrain(flat_spec())])
    with pytest.raises(ValueError, match="block_width"):
        make_backend("native", [build_terrain(flat_spec()), build_terrain(TerrainSpec(kind="flat", block_width=0.05, nx=22, ny=22))])
