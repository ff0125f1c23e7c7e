"""The A* controller on its map, planning on MJX (`MapAStar(backend="mjx")`): one compiled
backend whose map terrains are swapped each cycle.

References: the native planner on the same observations (flat ground, where the two
physics agree), a fresh MJX planner (a backend of its own) on the same cycle (the swap
must change no decision), and a counter of rollout traces (a new trace is a recompile).
Kept cheap for the CPU: a tiny search budget (one 0.4 m rung of 6 expansions, one node per
call), every backend call one chunk of 8 rollouts and every episode batch two robots (two
map slots), so every MJX planner of the module runs one program: compiled once, the later
planners' traces read it from JAX's compilation cache.
"""

import dataclasses

import numpy as np
import pytest

from cloning.evaluate.cloned import make_sensor
from cloning.evaluate.controllers import Observation
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.evaluate.map_astar import MapAStar, MapConfig, map_blocks, map_grid_shape
from emu_mjx import build_terrain, flat_spec, make_backend, sequence_spec, sim_mjx
from search.astar import SearchConfig
from search.oracle import OracleConfig, oracle_keys

FORWARD = 1
TINY = OracleConfig(search=SearchConfig(best_progress=0.15, batch_nodes=1), ladder=((0.4, 6),), chunk=8)


def _planners(rule="flat", oracle=TINY):
    return {b: MapAStar(map=MapConfig(unknown=rule), oracle=oracle, backend=b, nthread=1) for b in ("native", "mjx")}


def test_the_map_grid_shape_bounds_every_map():
    """Random poses and corridors (1.1 m wide, anywhere on the block grid): no map is
    larger than `map_grid_shape`, and some are that large."""
    g = np.random.default_rng(0)
    cfg, width = MapConfig(), 1.1
    h = np.full((192, 192), np.nan)
    shapes = set()
    for x, y, c in zip(g.uniform(0.5, 3.0, 300), g.uniform(0.1, 1.0, 300), g.uniform(-0.2, 0.2, 300)):
        shapes.add(map_blocks(h, 0.0, -0.4, 0.01, (x, c + y, 0.0), (c, c + width), cfg).blocks.shape)
    bound = map_grid_shape(cfg, width)
    assert all(s[0] <= bound[0] and s[1] <= bound[1] for s in shapes)
    assert max(s[0] for s in shapes) == bound[0] and max(s[1] for s in shapes) == bound[1]


def test_mjx_needs_block_windows_and_a_known_backend():
    with pytest.raises(ValueError, match="too fine for MJX"):
        MapAStar(map=MapConfig(block_width=0.02), backend="mjx")
    with pytest.raises(ValueError, match="MapAStar.backend"):
        MapAStar(backend="warp")


@pytest.fixture(scope="module")
def flat():
    t = build_terrain(flat_spec())
    return t, make_backend("native", [t])


def _blind(flat):
    """An observation of two robots at the start whose frames saw nothing (every pixel no
    return): all unknown."""
    t, backend = flat
    rest = backend.teleport(np.zeros(2, int), np.array([t.start] * 2), oracle_keys(0, 0, np.arange(2)))
    frames = make_sensor([t], cell=0.01, seed=0)(np.zeros(2, int), rest.state.qpos, 0, [0, 1])
    frames = [fr._replace(range=np.full_like(fr.range, np.nan)) for fr in frames]
    return Observation(pose=rest.pose, corridor=np.array([[0.0, 1.1]] * 2), frames=frames)


@pytest.fixture(scope="module")
def tiny_planners():
    """{rule: {backend: planner}} of the TINY search for the module: a planner keeps its MJX
    backend (and its traced rollout) from one test to the next; its state is each test's own."""
    return {rule: _planners(rule) for rule in ("flat", "pessimistic")}


@pytest.mark.parametrize("rule,fallbacks", [("flat", 0), ("pessimistic", 1)])
def test_the_unknown_rules_decide_on_mjx_as_on_native(flat, tiny_planners, rule, fallbacks):
    """Flat rule: a path straight on; pessimistic: walls all round, no path, the fallback."""
    obs = _blind(flat)
    out = {b: c.act(c.reset(2), obs) for b, c in tiny_planners[rule].items()}
    for a, state in out.values():
        assert np.all(a == FORWARD) and np.all(state.fallbacks == fallbacks) and np.all(state.searches == 1)
    np.testing.assert_array_equal(out["mjx"][1].expansions, out["native"][1].expansions)


def test_drives_straight_on_flat_ground_on_mjx(flat, tiny_planners):
    t, backend = flat
    r = run_episodes(tiny_planners["flat"]["mjx"], backend, np.zeros(2, int), EpisodeConfig(step_budget=2, seed=0),
                     sense=make_sensor([t], cell=0.01, seed=0))
    assert np.all(r.actions[:, :2] == FORWARD)
    assert np.all(np.abs(r.poses[:, 2, 1] - r.poses[:, 0, 1]) < 0.02) and np.all(r.poses[:, 2, 0] - r.poses[:, 0, 0] > 0.4)


def test_a_swapped_cycle_decides_as_a_fresh_backend(monkeypatch):
    """Two robots on a stepfield sequence, heading for the corridor's edges, two cycles (the
    second with robot 0 out: its slot idle; robot 1 turns back, found within 24 expansions).
    Cycle 2 on the first cycle's backend with its maps swapped in: no new trace, and the
    same actions and search counters as a planner that builds its backend afresh (and, on
    this case, as the native planner)."""
    traces = []
    drive_and_settle = sim_mjx.drive_and_settle
    monkeypatch.setattr(sim_mjx, "drive_and_settle", lambda *a: traces.append(1) or drive_and_settle(*a))
    t = build_terrain(sequence_spec(seed=7))
    world = make_backend("native", [t], nthread=1)
    sense = make_sensor([t], cell=0.01, seed=1)
    corridor = np.array([[0.0, 1.1]] * 2)
    rest = world.teleport(np.zeros(2, int), np.array([[0.8, 0.25, -0.5], [1.0, 0.85, 0.5]]),
                          oracle_keys(1, 0, np.arange(2)))
    obs1 = Observation(pose=rest.pose, corridor=corridor, step=0,
                       frames=sense(np.zeros(2, int), rest.state.qpos, 0, [0, 1]))
    oracle = dataclasses.replace(TINY, ladder=((0.4, 24),))
    ctl = _planners(oracle=oracle)["mjx"]
    a1, s1 = ctl.act(ctl.reset(2), obs1)
    assert len(traces) == 1
    moved = world.run_actions(np.zeros(2, int), rest.state, a1, oracle_keys(2, 0, np.arange(2)))
    frames = sense(np.zeros(2, int), moved.state.qpos, 1, [1])
    obs2 = Observation(pose=moved.pose, corridor=corridor, step=1, frames=[None, frames[1]])
    a2, s2 = ctl.act(s1, obs2)
    assert len(traces) == 1  # swapped in, not recompiled
    fresh = _planners(oracle=oracle)["mjx"]
    b2, f2 = fresh.act(s1, obs2)
    assert len(traces) == 2
    np.testing.assert_array_equal(a2, b2)
    for name in ("searches", "fallbacks", "expansions"):
        np.testing.assert_array_equal(getattr(s2, name), getattr(f2, name))
    # robot 1 searched in both cycles and found its turn back each time (robot 0's one search, from a
    # drop at the corridor's edge, may end in the fallback: it is out of cycle 2)
    assert s2.searches.tolist() == [1, 2] and s2.fallbacks[1] == 0 and a2[1] != FORWARD
    native = _planners(oracle=oracle)["native"]  # and here the two physics agree (measured): native's decisions
    n1, t1 = native.act(native.reset(2), obs1)
    n2, t2 = native.act(t1, obs2)
    np.testing.assert_array_equal(np.stack([a1, a2]), np.stack([n1, n2]))
    np.testing.assert_array_equal(s2.expansions, t2.expansions)
