"""The A* controller on the robot's own map: its map against a loop reference and the true
terrain, straight driving on flat ground, and the unknown-cell rules."""

import numpy as np
import pytest

from cloning.evaluate.cloned import make_sensor
from cloning.evaluate.controllers import Observation
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.evaluate.map_astar import MapAStar, MapConfig, map_blocks
from emu_mjx import build_terrain, flat_spec, make_backend, sequence_spec
from search.oracle import oracle_keys

FORWARD = 1


def _loop_reference(h, x0, y0, cell, pose, corridor, cfg):
    """map_blocks, one block at a time with np.median (before the shift to >= 0)."""
    bw = cfg.block_width
    ox = np.floor((pose[0] - cfg.behind) / bw + 1e-9) * bw
    oy = np.floor((corridor[0] - cfg.side_margin) / bw + 1e-9) * bw
    nx = int(np.ceil((pose[0] + cfg.ahead - ox) / bw - 1e-9))
    ny = int(np.ceil((corridor[1] + cfg.side_margin - oy) / bw - 1e-9))
    cx = x0 + (np.arange(h.shape[0]) + 0.5) * cell
    cy = y0 + (np.arange(h.shape[1]) + 0.5) * cell
    out = np.zeros((ny, nx))
    for i in range(ny):
        for j in range(nx):
            a = (cx >= ox + j * bw) & (cx < ox + (j + 1) * bw)
            b = (cy >= oy + i * bw) & (cy < oy + (i + 1) * bw)
            v = h[np.ix_(a, b)]
            v = v[np.isfinite(v)]
            centre = (ox + (j + 0.5) * bw, oy + (i + 0.5) * bw)
            if len(v) >= cfg.min_known * (bw / cell) ** 2:
                out[i, j] = np.median(v)
            elif np.hypot(centre[0] - pose[0], centre[1] - pose[1]) <= cfg.footprint_radius:
                out[i, j] = 0.0
            else:
                out[i, j] = 0.0 if cfg.unknown == "flat" else cfg.wall_height
    return out


@pytest.mark.parametrize("rule", ["flat", "pessimistic"])
def test_map_blocks_match_a_loop_reference(rule):
    g = np.random.default_rng(0)
    n, cell = 192, 0.01
    h = np.repeat(np.repeat(g.integers(0, 5, (20, 20)) * 0.02 - 0.03, 10, 0), 10, 1)[:n, :n]
    h = np.pad(h, ((0, n - h.shape[0]), (0, n - h.shape[1])), constant_values=np.nan)
    h = h + g.normal(0, 0.003, h.shape)
    h[g.random(h.shape) < 0.5] = np.nan  # observed here and there
    h[100:, :] = np.nan  # nothing seen far ahead
    x0, y0, pose, corridor = 0.3, -0.2, np.array([1.04, 0.55, 0.1]), (0.0, 1.1)
    cfg = MapConfig(unknown=rule)
    mb = map_blocks(h, x0, y0, cell, pose, corridor, cfg)
    ref = _loop_reference(h, x0, y0, cell, pose, corridor, cfg)
    np.testing.assert_allclose(mb.blocks - mb.level, ref, atol=1e-6)
    assert mb.blocks.min() >= 0 and mb.known.any() and not mb.known.all()


def test_the_sensed_map_has_the_true_block_heights():
    """One frame on a random Irregular sequence, the robot level on the flat start: the known
    blocks' heights above the map's flat floor are the terrain's block heights. (The floor
    sits about 1 cm off the robot's nominal base plane: the chassis rests lower than the
    world model's base_height; a constant offset changes no plan.)"""
    t = build_terrain(sequence_spec(seed=7))
    backend = make_backend("native", [t])
    pose = np.array([[0.75, 0.55, 0.0]])
    rest = backend.teleport(np.zeros(1, int), pose, oracle_keys(0, 0, np.arange(1)))
    frame = make_sensor([t], cell=0.01, seed=1)(np.zeros(1, int), rest.state.qpos, 0, [0])[0]
    ctl = MapAStar()
    state, active, maps = ctl.maps(ctl.reset(1), Observation(pose=rest.pose, corridor=np.array([[0.0, 1.1]]),
                                                                frames=[frame]))
    mb = maps[0]
    ny, nx = mb.blocks.shape
    cx = mb.origin[0] + (np.arange(nx) + 0.5) * mb.block_width
    cy = mb.origin[1] + (np.arange(ny) + 0.5) * mb.block_width
    truth = t.height_at(cx[None, :], cy[:, None])
    floor = np.median(mb.blocks[mb.known & (truth == 0)])
    assert abs(floor - mb.level) < 0.02
    err = np.abs((mb.blocks - floor) - truth)[mb.known]
    assert mb.known.sum() >= 30 and np.sum(truth[mb.known] > 0.03) >= 5  # it sees part of the first field
    assert np.mean(err < 0.015) > 0.9, np.sort(err)[-10:]


@pytest.fixture(scope="module")
def flat():
    t = build_terrain(flat_spec())
    return t, make_backend("native", [t])


def test_drives_straight_on_flat_ground(flat):
    t, backend = flat
    r = run_episodes(MapAStar(nthread=1), backend, np.zeros(1, int), EpisodeConfig(step_budget=3, seed=0),
                     sense=make_sensor([t], cell=0.01, seed=0))
    assert np.all(r.actions[0, :3] == FORWARD)
    assert abs(r.poses[0, 3, 1] - r.poses[0, 0, 1]) < 0.02 and r.poses[0, 3, 0] - r.poses[0, 0, 0] > 0.6


def _blind_decision(flat, rule):
    """One decision with a frame that saw nothing (every pixel no return): all unknown."""
    t, backend = flat
    rest = backend.teleport(np.zeros(1, int), np.array([t.start]), oracle_keys(0, 0, np.arange(1)))
    fr = make_sensor([t], cell=0.01, seed=0)(np.zeros(1, int), rest.state.qpos, 0, [0])[0]
    fr = fr._replace(range=np.full_like(fr.range, np.nan))
    ctl = MapAStar(map=MapConfig(unknown=rule), nthread=1)
    obs = Observation(pose=rest.pose, corridor=np.array([[0.0, 1.1]]), frames=[fr])
    _, _, maps = ctl.maps(ctl.reset(1), obs)
    a, state = ctl.act(ctl.reset(1), obs)
    return maps[0], int(a[0]), state


def test_unknown_cells_follow_the_flat_rule(flat):
    mb, a, state = _blind_decision(flat, "flat")
    assert not mb.known.any() and np.all(mb.blocks == mb.level)  # flat ground at the robot's level
    assert a == FORWARD and state.fallbacks[0] == 0  # planned as on flat ground: straight on


def test_unknown_cells_follow_the_pessimistic_rule(flat):
    mb, a, state = _blind_decision(flat, "pessimistic")
    cfg = MapConfig()
    walls = np.abs(mb.blocks - mb.level - cfg.wall_height) < 1e-6
    assert not mb.known.any() and walls.sum() == mb.blocks.size - np.sum(mb.blocks == mb.level) and walls.mean() > 0.9
    assert a == FORWARD and state.fallbacks[0] == 1  # walls all round: no path, the fallback action
