"""Batched A*: the obvious flat path, a lane between walls, a failing wall, determinism."""

import math

import numpy as np
import pytest

import emu_mjx
from emu_mjx import TerrainSpec, build_terrain, flat_spec
from search.astar import FLAT_FORWARD_PROGRESS, SearchConfig, astar
from search.graph import Graph
from search.instructor import fold_key, instructor_key
from search.multiplexer import Multiplexer, search

LANE = (0.4, 1.0)  # m: the passable lane's y bounds (walls y < 0.4 and y >= 1.0)


def _lane_spec():
    h = np.zeros((11, 11))
    h[0:4, :] = 0.3  # 30 cm walls: four wheel radii, no climbing
    h[10, :] = 0.3
    return TerrainSpec(kind="grid", heights=h.tolist())


def _wall_spec():
    h = np.zeros((11, 11))
    h[:, 2:4] = 0.3  # across the whole corridor
    return TerrainSpec(kind="grid", heights=h.tolist())


@pytest.fixture(scope="module")
def world():
    terrains = [build_terrain(s) for s in (flat_spec(), _lane_spec(), _wall_spec())]
    be = emu_mjx.make_backend("native", terrains)
    keys = np.stack([fold_key(instructor_key(0, k), 0) for k in range(3)])
    start = be.teleport(np.arange(3), np.array([t.start for t in terrains]), keys)
    return be, terrains, start


@pytest.fixture(scope="module")
def lane(world):
    """The default search along the lane (terrain 1, seed 0), run once for the tests that read it."""
    return _search(world, 1)


def _search(world, k, seed=0, **cfg):
    be, terrains, start = world
    goal = terrains[k].start[0] + 1.0
    return search(be, k, start.state[[k]], goal, instructor_key(seed, 100 + k), SearchConfig(**cfg))


def test_flat_path_is_straight_forward(world):
    r = _search(world, 0)
    assert r.found
    n_min = math.ceil(1.0 / 0.235)  # fewest actions: 1 m at most ~0.23 m per action
    assert r.cost == n_min == 5
    assert list(r.actions) == [1] * 5  # "forward" five times
    assert r.outcomes[-1] == emu_mjx.Outcome.GOAL and np.all(r.outcomes[:-1] == emu_mjx.Outcome.GOING)
    assert r.poses[-1, 0] >= r.goal_x
    assert abs(r.poses[-1, 1] - r.poses[0, 1]) < 0.05
    # footprint: how far ahead the search ranged from each node, shrinking to the goal
    assert np.all(np.diff(r.footprint) < 0) and r.footprint[0] >= 1.0 and r.footprint[-1] > 0.1
    assert r.stats.max_progress < SearchConfig().best_progress  # the heuristic stays admissible


def test_lane_between_walls_is_used(world, lane):
    r = lane
    assert r.found, r.stats
    be, terrains, _ = world
    field_x0 = terrains[1].fields_x[0][0]
    half = 0.195  # m: half the robot's width over the wheels
    inside = r.poses[:, 0] > field_x0 - 0.2  # the robot's front is over the walled field
    assert inside.sum() >= 2
    assert np.all(r.poses[inside, 1] - half > LANE[0] - 0.02)
    assert np.all(r.poses[inside, 1] + half < LANE[1] + 0.02)
    assert r.poses[-1, 0] >= r.goal_x


def test_weighted_astar_expands_fewer_nodes_and_keeps_the_bound(world, lane):
    """Weighted A* (w = 2) on the lane: a path within w times the optimum, fewer expansions."""
    opt = lane
    fast = _search(world, 1, heuristic_weight=2.0)
    assert opt.found and fast.found
    assert opt.cost <= fast.cost <= 2.0 * opt.cost
    assert fast.stats.expansions < opt.stats.expansions
    flat = _search(world, 0, heuristic_weight=2.0)
    assert list(flat.actions) == [1] * 5  # on flat ground it is still the obvious path


def test_wall_too_high_fails_within_budget(world):
    r = _search(world, 2, max_expansions=120)
    assert not r.found and r.status == "budget"
    assert r.stats.expansions <= 120 and r.cost == -1
    assert len(r.actions) == 0


def test_same_seed_same_path(world, lane):
    a = lane  # the lane's search (seed 0), run before, and the same search run again
    b = _search(world, 1, seed=0)
    assert a.found and b.found
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.footprint, b.footprint)


def test_padded_batches_give_the_same_search(world):
    """Padding each call to a minimum batch (as batch generation does on MJX) only adds
    repeated rollouts that are thrown away: the same path, node for node."""
    be, terrains, start = world
    x_limits = be.terrains.extent(0)[:2]
    paths = []
    for pad, min_batch in ((False, 8), (True, 32)):
        mux = Multiplexer(be, pad=pad, min_batch=min_batch)
        mux.add(0, astar(0, start.state[[0]], terrains[0].start[0] + 1.0, instructor_key(0, 100),
                         SearchConfig(batch_nodes=2, batch_growth=0.0), x_limits))  # calls <= 16 rollouts
        while len(mux):
            mux.step()
        paths.append((mux.finished[0], mux.rollouts, mux.backend_calls))
    (a, ra, ca), (b, rb, cb) = paths
    assert a.found and b.found and ca == cb
    assert rb == 32 * cb > ra  # every call padded to 32 rollouts
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    assert a.stats.expansions == b.stats.expansions


def test_revisit_tolerance():
    g = Graph(4, 0.01, math.radians(2.0))
    m = g.add(np.zeros(11), np.zeros(10), np.array([1.0, 0.5, math.pi - 0.01]), goal=False)
    assert g.find(np.array([1.006, 0.505, -math.pi + 0.01])) == m  # 7.8 mm, 1.1 deg across +-pi
    assert g.find(np.array([1.012, 0.5, math.pi - 0.01])) == -1  # 12 mm away
    assert g.find(np.array([1.0, 0.5, math.pi - 0.01 - math.radians(3)])) == -1  # 3 deg away
    g.add(np.zeros(11), np.zeros(10), np.array([2.0, 0.5, 0.0]), goal=True)
    assert g.find(np.array([2.0, 0.5, 0.0])) == -1  # goal results are never merged


def test_config_errors():
    with pytest.raises(ValueError, match="heuristic_weight"):
        SearchConfig(heuristic_weight=0.5)
    with pytest.raises(ValueError, match="max_expansions"):
        SearchConfig(max_expansions=0)
    with pytest.raises(ValueError, match="position_tolerance"):
        SearchConfig(position_tolerance=-1.0)
    assert SearchConfig().best_progress > 1.3 * FLAT_FORWARD_PROGRESS


def test_edge_keys_are_the_folded_search_key_with_or_without_a_held_function():
    import jax

    from search.keys import edge_keys, fold_edge_keys

    key = np.asarray(instructor_key(3, 7), np.uint32)
    nodes, acts = np.array([0, 0, 5, 1023, 40000]), np.array([0, 7, 3, 1, 6])
    ref = np.array([np.asarray(jax.random.fold_in(jax.random.fold_in(key, n), a)) for n, a in zip(nodes, acts)])
    held = jax.jit(fold_edge_keys)
    np.testing.assert_array_equal(edge_keys(key, nodes, acts), ref)
    np.testing.assert_array_equal(edge_keys(key, nodes, acts, held), ref)
    np.testing.assert_array_equal(edge_keys(key, nodes[:3], acts[:3], held), ref[:3])
