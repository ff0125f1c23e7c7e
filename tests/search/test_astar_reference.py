"""The batched A* (`search.astar`, numpy bookkeeping) against a plain A* written out here.

The reference is the search's specification one edge at a time, in plain Python: a heap
of (f, -x, node, g) entries, weighted f = g + w h with h = max(0, goal_x - x) / best
progress (0 for goal results), the K_eff best nodes expanded per backend call (K_eff = K,
or max(K, min(cap, floor(growth x expansions so far))) with batch growth; 8 actions each,
keys ``fold_in(fold_in(key, node), action)`` from JAX), results pruned by outcome and x
limits, a result within the tolerance of a non-goal node (the lowest id, by a scan of
all nodes) being that node, reopened nodes re-relaxed from their stored edges. Both run
on the native backend through a memo that simulates each distinct rollout once (so they
see the same physics), and on a synthetic lattice world that reaches what the physics
rarely does (reopened nodes, exhausted frontiers); the paths, node ids and every counter
must agree.
"""

import heapq
import importlib
import math

import jax
import numpy as np
import pytest

import emu_mjx
from emu_mjx import TerrainSpec, build_terrain, flat_spec, random_sequence_specs
from emu_mjx.sim import Outcome, RestState, StepResult, poses_from_qpos
from search.astar import SearchConfig, astar
from search.instructor import fold_key, instructor_key
from search.multiplexer import Multiplexer, drive

PRUNED = {int(Outcome.FLIPPED): "pruned_flipped", int(Outcome.LEFT_CORRIDOR): "pruned_left_corridor",
          int(Outcome.STUCK): "pruned_no_motion"}


class _Memo:
    """The backend with each (terrain, state, action, key, goal) rollout simulated once."""

    def __init__(self, backend):
        self.backend, self.terrains, self.rows = backend, backend.terrains, {}

    def run_actions(self, k, states, actions, keys, goal_x):
        names = [(int(k[i]), states.qpos[i].tobytes(), states.qvel[i].tobytes(), int(actions[i]),
                  keys[i].tobytes(), float(goal_x[i])) for i in range(len(k))]
        todo = sorted({i for i, n in enumerate(names) if n not in self.rows})
        if todo:
            t = np.array(todo)
            r = self.backend.run_actions(k[t], states[t], actions[t], keys[t], goal_x[t])
            for j, i in enumerate(todo):
                self.rows[names[i]] = (r.state.qpos[j], r.state.qvel[j], r.pose[j], r.tilt[j], r.outcome[j],
                                       r.at_rest[j])
        q, v, p, tilt, out, rest = (np.array(c) for c in zip(*(self.rows[n] for n in names)))
        return StepResult(RestState(q, v), p, tilt, out, rest, None)


@jax.jit
def _fold_padded(key, n, a):
    return jax.vmap(lambda n1, a1: jax.random.fold_in(jax.random.fold_in(key, n1), a1))(n, a)


def _fold(key, n, a):
    """(E, 2) ``fold_in(fold_in(key, n[e]), a[e])`` (JAX's own fold_in), the E pairs padded
    to a power of two so that a few compiled shapes serve every batch size."""
    size = 1 << max(int(len(n)) - 1, 0).bit_length()
    pad = lambda v: np.concatenate([v, np.zeros(size - len(v), v.dtype)])  # noqa: E731
    return np.asarray(_fold_padded(key, pad(n), pad(a)))[: len(n)]


def reference_astar(be, k, start, goal_x, key, cfg, x_limits):
    """Plain batched weighted A* (see the module docstring). Returns a dict: status,
    actions, node_ids (the path's), qpos (its states) and the counters."""
    tol, htol, w, bp = cfg.position_tolerance, cfg.heading_tolerance, cfg.heuristic_weight, cfg.best_progress
    q0, v0 = np.asarray(start.qpos, float)[0], np.asarray(start.qvel, float)[0]
    p0 = poses_from_qpos(q0[None])[0][0]
    qpos, qvel, pose, goal = [q0], [v0], [p0], [bool(p0[0] >= goal_x)]
    g, parent, pact, expanded, child, edge_key = [0.0], [-1], [-1], [False], {}, {}
    c = dict(expansions=0, rollouts=0, calls=0, revisits=0, reopened=0, not_at_rest=0, pruned_flipped=0,
             pruned_left_corridor=0, pruned_no_motion=0, pruned_off_terrain=0, max_progress=0.0)
    heap = []

    def push(m):
        h = 0.0 if goal[m] else w * (max(0.0, goal_x - pose[m][0]) / bp)
        heapq.heappush(heap, (g[m] + h, -pose[m][0], m, g[m]))

    def relax(n, a, m):
        if g[n] + 1.0 < g[m]:
            c["reopened"] += expanded[m]
            g[m], parent[m], pact[m] = g[n] + 1.0, n, a
            push(m)

    def find(p):
        P = np.array(pose)
        near = np.flatnonzero(np.hypot(P[:, 0] - p[0], P[:, 1] - p[1]) <= tol + 1e-9)
        for m in near.tolist():  # lowest id first
            if not goal[m] and math.hypot(P[m, 0] - p[0], P[m, 1] - p[1]) <= tol and \
                    abs(math.remainder(P[m, 2] - p[2], 2 * math.pi)) <= htol:
                return m
        return -1

    push(0)
    while True:
        batch, found = [], -1
        k_eff = cfg.batch_nodes
        if cfg.batch_growth:
            k_eff = max(k_eff, min(cfg.max_batch_nodes, math.floor(cfg.batch_growth * c["expansions"])))
        while heap and len(batch) < k_eff:
            f, t, m, gm = heapq.heappop(heap)
            if gm > g[m]:
                continue
            if goal[m]:
                found = m
                break
            if expanded[m]:
                for a in range(8):
                    if child.get((m, a), -1) >= 0:
                        relax(m, a, child[(m, a)])
                continue
            if m in batch:
                continue
            if c["expansions"] + len(batch) >= cfg.max_expansions:
                heapq.heappush(heap, (f, t, m, gm))
                break
            batch.append(m)
        if found >= 0 or not batch:
            break
        edges = [(n, a) for n in batch for a in range(8)]
        keys = np.asarray(_fold(key, np.array([n for n, _ in edges], np.uint32), np.array([a for _, a in edges], np.uint32)))
        idx = np.array([n for n, _ in edges])
        res = be.run_actions(np.full(len(edges), k), RestState(np.array(qpos)[idx], np.array(qvel)[idx]),
                             np.array([a for _, a in edges], np.int32), keys, np.full(len(edges), goal_x))
        c["calls"] += 1
        c["expansions"] += len(batch)
        c["rollouts"] += len(edges)
        for n in batch:
            expanded[n] = True
        for b, (n, a) in enumerate(edges):
            edge_key[(n, a)] = keys[b]
            out, p = int(res.outcome[b]), res.pose[b]
            c["max_progress"] = max(c["max_progress"], float(p[0] - pose[n][0]))
            why = PRUNED.get(out) or (None if x_limits[0] <= p[0] <= x_limits[1] else "pruned_off_terrain")
            if why:
                c[why] += 1
                child[(n, a)] = -2
                continue
            c["not_at_rest"] += not bool(res.at_rest[b])
            m = -1 if out == Outcome.GOAL else find(p)
            if m >= 0:
                c["revisits"] += 1
            else:
                m = len(pose)
                qpos.append(res.state.qpos[b]), qvel.append(res.state.qvel[b]), pose.append(p)
                goal.append(out == Outcome.GOAL), g.append(math.inf), parent.append(-1), pact.append(-1)
                expanded.append(False)
            child[(n, a)] = m
            relax(n, a, m)
    c["nodes"] = len(pose)
    if found < 0:
        return dict(c, status="budget" if heap else "exhausted", actions=[], node_ids=[0], qpos=np.array([q0]),
                    keys=np.zeros((0, 2), np.uint32))
    path = [found]
    while parent[path[-1]] >= 0:
        path.append(parent[path[-1]])
    path = path[::-1]
    return dict(c, status="found", actions=[pact[m] for m in path[1:]], node_ids=path,
                qpos=np.array([qpos[m] for m in path]),
                keys=np.array([edge_key[(parent[m], pact[m])] for m in path[1:]], np.uint32).reshape(-1, 2))


class _Lattice:
    """A synthetic backend, no physics: an action moves the robot from its lattice cell
    (5 cm, quarter turns) to a cell drawn from a hash of (cell, action), plus a jitter
    drawn from a hash of (cell, action) again (up to 7 mm and 1.7 deg per axis, so some
    results of different edges fall within the revisit tolerance of each other and some
    just outside). Many paths of different lengths reach each cell: revisits, merges
    within one batch and reopened nodes. Some results flip (2 %), stand still (3 %),
    leave the corridor (|y| > 0.4 m) or stay moving (5 %)."""

    STEP, TURN = 0.05, math.pi / 2

    def __init__(self, seed: int):
        self.seed = seed

    def _draw(self, cell, actions, salt, n):
        """(B, n) uniforms in [0, 1) from cells (B, 3) int64, actions (B,), salt."""
        h = np.concatenate([cell, actions[:, None], np.full((len(cell), 1), salt)], axis=1).astype(np.uint64)
        out = np.zeros((len(cell), n))
        for j in range(n):
            x = np.full(len(cell), np.uint64(self.seed * 1000003 + j))
            for c in h.T:
                x = (x ^ c) * np.uint64(0x9E3779B97F4A7C15)
                x ^= x >> np.uint64(29)
            out[:, j] = (x >> np.uint64(11)).astype(np.float64) / 2.0 ** 53
        return out

    def run_actions(self, k, states, actions, keys, goal_x):
        p0 = poses_from_qpos(np.asarray(states.qpos))[0]
        cell = np.stack([np.round(p0[:, 0] / self.STEP), np.round(p0[:, 1] / self.STEP),
                         np.round(p0[:, 2] / self.TURN)], axis=1).astype(np.int64)
        u = self._draw(cell, np.asarray(actions, np.int64), 1, 7)
        step = np.stack([np.floor(u[:, 0] * 5) - 1, np.floor(u[:, 1] * 5) - 2, np.floor(u[:, 2] * 3) - 1], axis=1)
        stuck = u[:, 3] < 0.03
        step[stuck] = 0
        c1 = cell + step.astype(np.int64)
        jitter = (self._draw(c1, np.asarray(actions, np.int64) % 2, 2, 3) - 0.5) * np.array([0.014, 0.014, 0.06])
        yaw = np.mod(c1[:, 2] * self.TURN + jitter[:, 2] + math.pi, 2 * math.pi) - math.pi
        pose = np.stack([c1[:, 0] * self.STEP + jitter[:, 0], c1[:, 1] * self.STEP + jitter[:, 1], yaw], axis=1)
        pose[stuck] = p0[stuck]
        qpos = np.zeros((len(pose), 11))
        qpos[:, 0], qpos[:, 1], qpos[:, 2] = pose[:, 0], pose[:, 1], 0.1
        qpos[:, 3], qpos[:, 6] = np.cos(pose[:, 2] / 2), np.sin(pose[:, 2] / 2)
        out = np.full(len(pose), int(Outcome.GOING), np.int8)
        out[stuck] = Outcome.STUCK
        out[pose[:, 0] >= goal_x] = Outcome.GOAL
        out[np.abs(pose[:, 1]) > 0.4] = Outcome.LEFT_CORRIDOR
        out[u[:, 4] < 0.02] = Outcome.FLIPPED
        return StepResult(RestState(qpos, np.zeros((len(pose), 10))), pose, np.zeros(len(pose)), out, u[:, 5] >= 0.05)


def _lattice_start():
    q = np.zeros((1, 11))
    q[0, 2], q[0, 3] = 0.1, 1.0
    return RestState(q, np.zeros((1, 10)))


# (goal line, x limits, settings) on the lattice: an open corridor (the goal is found),
# closed pens (the goal is past the x limits): exhausted and budget-limited, with a
# greedy weight that expands nodes before their cheapest path is known (reopened)
LATTICE_CASES = [(0.6, (-0.3, 0.9), dict(batch_nodes=K, heuristic_weight=w, max_expansions=300))
                 for K in (1, 16) for w in (1.0, 2.0)] + [
    (0.6, (-0.1, 0.1), dict(batch_nodes=4, heuristic_weight=10.0)),
    (0.6, (-0.2, 0.2), dict(batch_nodes=16, heuristic_weight=10.0, max_expansions=150)),
    (0.6, (-0.2, 0.2), dict(batch_nodes=3, heuristic_weight=3.0, max_expansions=150)),
    # the batch growth off, and steep with a low cap (K_eff 2 -> 7 within the budget)
    (0.6, (-0.2, 0.2), dict(batch_nodes=2, heuristic_weight=2.0, max_expansions=150, batch_growth=0.0)),
    (0.6, (-0.2, 0.2), dict(batch_nodes=2, heuristic_weight=2.0, max_expansions=150, batch_growth=0.5,
                            max_batch_nodes=7)),
]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_search_matches_the_reference_on_a_synthetic_lattice(seed):
    """Many settings on a hash-drawn lattice world (no physics), run together: every
    counter, every path, node for node, must equal the reference's."""
    be = _Lattice(seed)
    gens, refs = [], []
    for i, (goal, x_limits, settings) in enumerate(LATTICE_CASES):
        cfg, key = SearchConfig(**settings), np.asarray(instructor_key(seed, i), np.uint32)
        gens.append(astar(0, _lattice_start(), goal, key, cfg, x_limits))
        refs.append(reference_astar(be, 0, _lattice_start(), goal, key, cfg, x_limits))
    results = drive(be, gens)
    for case, r, ref in zip(LATTICE_CASES, results, refs):
        _assert_same(r, ref, f"lattice {seed}, {case}")
    assert {r.status for r in results} == {"found", "budget", "exhausted"}
    assert sum(r.stats.reopened for r in results) > 0 and sum(r.stats.revisits for r in results) > 0


def test_a_pool_whose_searches_join_and_finish_matches_the_reference(monkeypatch):
    """Searches join one Multiplexer as others finish (as batch generation runs them),
    with different settings, and their shared graph drops finished searches' rows
    often: each search equals the reference run alone."""
    impl = importlib.import_module("search.graph")
    monkeypatch.setattr(impl, "COMPACT_ROWS", 64)
    compactions = []
    compact = impl.Graph.compact
    monkeypatch.setattr(impl.Graph, "compact", lambda self: (compactions.append(self.n), compact(self))[1])
    be = _Lattice(3)
    cases = [((-0.2, 0.2) if i % 3 else (-0.3, 0.9), dict(batch_nodes=1 + i % 5, heuristic_weight=(1.0, 2.0, 8.0)[i % 3],
                                                           max_expansions=40 + 15 * i)) for i in range(18)]
    mux, queue = Multiplexer(be), list(range(len(cases)))
    while queue or len(mux):
        while queue and len(mux) < 5:
            i = queue.pop(0)
            mux.add(i, astar(0, _lattice_start(), 0.6, np.asarray(instructor_key(7, i), np.uint32),
                             SearchConfig(**cases[i][1]), cases[i][0]))
        mux.step()
    for i, (x_limits, settings) in enumerate(cases):
        ref = reference_astar(be, 0, _lattice_start(), 0.6, np.asarray(instructor_key(7, i), np.uint32),
                              SearchConfig(**settings), x_limits)
        _assert_same(mux.finished[i], ref, f"pool search {i}, {settings}")
    assert len(compactions) >= 2
    assert {r.status for r in mux.finished.values()} >= {"found", "budget"}


def _assert_same(r, ref, where):
    assert r.status == ref["status"], where
    assert list(r.actions) == ref["actions"], where
    assert list(r.node_ids) == ref["node_ids"], where
    np.testing.assert_array_equal(r.qpos, ref["qpos"], err_msg=where)
    np.testing.assert_array_equal(r.keys, ref["keys"], err_msg=where)  # numpy Threefry = JAX's fold_in
    for name, v in r.stats.to_dict().items():
        assert v == ref[name], f"{where}: {name} {v} != {ref[name]}"


def _lane_spec():
    h = np.zeros((11, 11))
    h[0:4, :] = 0.3
    h[10, :] = 0.3
    return TerrainSpec(kind="grid", heights=h.tolist())


def _wall_spec():
    h = np.zeros((11, 11))
    h[:, 2:4] = 0.3
    return TerrainSpec(kind="grid", heights=h.tolist())


@pytest.fixture(scope="module")
def world():
    specs = (flat_spec(), _lane_spec(), _wall_spec()) + random_sequence_specs(2, 0)
    terrains = [build_terrain(s) for s in specs]
    be = _Memo(emu_mjx.make_backend("native", terrains))
    keys = np.stack([fold_key(instructor_key(0, k), 0) for k in range(len(terrains))])
    start = be.backend.teleport(np.arange(len(terrains)), np.array([t.start for t in terrains]), keys)
    return be, terrains, start


# (terrain, settings): optimal and weighted, one node and many per call, a spent budget,
# rough stepfields (revisits, reopened nodes, pruned results)
CASES = [
    (1, dict(batch_nodes=16)),
    (1, dict(batch_nodes=1, max_expansions=100)),
    (1, dict(batch_nodes=4, heuristic_weight=2.0)),
    (2, dict(batch_nodes=16, max_expansions=60)),
    (3, dict(batch_nodes=16, heuristic_weight=2.0)),
    (4, dict(batch_nodes=2, heuristic_weight=1.5, max_expansions=150)),
    (3, dict(batch_nodes=16, max_expansions=200)),
]


def test_batched_search_matches_the_plain_reference(world):
    """All cases run together through one Multiplexer (as batch generation runs them);
    each must equal the reference search run alone."""
    be, terrains, start = world
    gens, refs = [], []
    for i, (k, settings) in enumerate(CASES):
        cfg = SearchConfig(**settings)
        goal = float(start.pose[k, 0]) + 1.0
        key = np.asarray(instructor_key(1, i), np.uint32)
        x_limits = be.terrains.extent(k)[:2]
        gens.append(astar(k, start.state[[k]], goal, key, cfg, x_limits))
        refs.append(reference_astar(be, k, start.state[[k]], goal, key, cfg, x_limits))
    results = drive(be, gens)
    for (k, settings), r, ref in zip(CASES, results, refs):
        _assert_same(r, ref, f"terrain {k}, {settings}")
    assert {r.status for r in results} == {"found", "budget"}
    assert sum(r.stats.revisits for r in results) > 0
