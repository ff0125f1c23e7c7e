"""Batched A* over teleported rollouts: the autonomous instructor's 1 m search (paper II-C).

Nodes are robot *rest states* (qpos, qvel after an atomic action has settled, so that
setting the state again reproduces the robot exactly); edges are the eight atomic
actions. A *node expansion* starts the simulated robot at the node's rest state (the
"teleport") and tries every action. Many frontier nodes are expanded in one batched
backend call (K nodes x 8 actions), so the search is limited by rollouts per call, not
by Python.

Search problem of one 1 m run
-----------------------------
* start: a rest state; goal line: ``goal_x`` (world x, m), normally 1 m ahead of the
  start, inside the navigation corridor. An action whose result has its chassis centre
  at x >= goal_x reaches the goal (`Outcome.GOAL`, classified by the backend).
* cost: the number of actions (every edge costs 1; no extra terms).
  Ties in f = g + h are broken by the larger x (the node farther ahead: smaller h, and
  among goal results the one that passes the goal line farthest, so on flat ground five
  forwards beat four forwards and a turn), then by the smaller node id, so the search
  is deterministic.
* heuristic: h(n) = max(0, goal_x - x_n) / best_progress, with best_progress the best
  single-action progress along +x: the robot's measured flat-ground forward distance
  (`FLAT_FORWARD_PROGRESS`, 0.225 m) times a margin (`PROGRESS_MARGIN`, 1.35), 0.30 m.
  No action can carry the robot farther than the wheels' surface travel at full speed
  with the +5 % motor-gain jitter (3 rad/s x 0.075 m x 1 s x 1.05 = 0.236 m) unless it
  slides down a block (0.268 m is the most seen on a stepfield sequence); the margin
  covers that. Since every edge costs 1 and no edge
  advances more than best_progress, h is admissible and consistent. `SearchStats`
  records the largest progress any action actually made (``max_progress``) so a
  violation would be visible.
* weighted A* (optional): with ``heuristic_weight`` w > 1 the search orders its frontier
  by f = g + w h. It then expands far fewer nodes on rough terrain, and the path it
  finds costs at most w times the optimum (Pohl's bound; the heuristic is consistent).
  The default w = 1 is plain, optimal A*; batch generation may trade optimality for
  throughput (docs/instructor.md measures both).
* pruning: results that flipped (tilt > 70 deg), left the corridor (chassis centre
  outside its y bounds), did not move (< 1 cm and < 2 deg: `Outcome.STUCK`) or ended
  off the terrain grid in x are not added to the graph.
* budget: at most ``max_expansions`` node expansions; a search that reaches it ends
  with status "budget" (and one whose frontier empties with "exhausted").

Frozen stochasticity
--------------------
The simulator is stochastic between runs. Inside one search every (node, action)
result is simulated once, with a PRNG key derived from the search key, the node id and
the action (``fold_in(fold_in(key, node), action)``), and kept in the graph. A result
within ``position_tolerance`` (1 cm, Euclidean in x, y) and ``heading_tolerance``
(2 deg) of an existing node *is* that node (a revisit): it takes that node's stored
rest state and, once expanded, its stored action results, never re-simulating. The
graph is rebuilt for each 1 m run. Same key and config (K included) -> same path.

Protocol
--------
`astar` is a generator: it yields `Request` batches (rollouts it needs) and receives
the backend's `StepResult` for each; its return value is the `SearchResult`. `drive` /
`Multiplexer` run many such generators (searches on different terrains, whole
instructor sequences) together, one backend call per round for all of them.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import time
from typing import Generator, Iterable, Sequence

import numpy as np

from emu_mjx.robot import ATOMIC_ACTIONS
from emu_mjx.sim import Outcome, RestState, StepResult, padded_batch

__all__ = [
    "FLAT_FORWARD_PROGRESS",
    "PROGRESS_MARGIN",
    "SearchConfig",
    "SearchStats",
    "SearchResult",
    "Request",
    "astar",
    "search",
    "drive",
    "Multiplexer",
    "edge_keys",
    "measure_flat_forward",
]

FLAT_FORWARD_PROGRESS = 0.225  # m: mean "forward" on flat ground (measure_flat_forward, 16 runs; max 0.229)
PROGRESS_MARGIN = 1.35  # best single-action progress = margin x flat forward distance (0.30 m; 0.268 m seen on a stepfield)
N_ACTIONS = len(ATOMIC_ACTIONS)

Gen = Generator["Request", StepResult, object]


# --------------------------------------------------------------------------------------
# Configuration, requests, results
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Static settings of one 1 m A* search.

    Attributes:
      goal_distance: m, how far ahead of the start (world +x) the goal line is.
      position_tolerance: m, a result this close (x, y) to a node with ...
      heading_tolerance: rad, ... a heading this close is a revisit of that node.
      best_progress: m, the heuristic's best single-action progress along +x.
      max_expansions: node budget; the search fails with status "budget" past it.
      batch_nodes: K, frontier nodes expanded per backend call (K x 8 rollouts).
      heuristic_weight: w >= 1 of weighted A* (f = g + w h); 1 = optimal A*.
    """

    goal_distance: float = 1.0
    position_tolerance: float = 0.01
    heading_tolerance: float = math.radians(2.0)
    best_progress: float = FLAT_FORWARD_PROGRESS * PROGRESS_MARGIN
    max_expansions: int = 4000
    batch_nodes: int = 16
    heuristic_weight: float = 1.0

    def __post_init__(self):
        for name in ("goal_distance", "position_tolerance", "heading_tolerance", "best_progress"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SearchConfig.{name}: expected a finite number > 0, got {v!r}")
        w = self.heuristic_weight
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 1.0):
            raise ValueError(f"SearchConfig.heuristic_weight: expected a finite number >= 1, got {w!r}")
        for name in ("max_expansions", "batch_nodes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"SearchConfig.{name}: expected an integer >= 1, got {v!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SearchConfig":
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class Request:
    """A batch of B rollouts that a search generator needs from the backend.

    Attributes:
      kind: "teleport" (poses) or "actions" (states + actions + goal_x).
      terrain_index: (B,) int64 terrain of each run.
      keys: (B, 2) uint32 PRNG key of each run.
      poses: (B, 3) x, y (m), yaw (rad) for a teleport, else None.
      states: `RestState` of B runs for actions, else None.
      actions: (B,) int32 atomic action indices, else None.
      goal_x: (B,) m goal line of each run, else None.
    """

    kind: str
    terrain_index: np.ndarray
    keys: np.ndarray
    poses: np.ndarray | None = None
    states: RestState | None = None
    actions: np.ndarray | None = None
    goal_x: np.ndarray | None = None

    def __len__(self) -> int:
        return int(len(self.terrain_index))


@dataclasses.dataclass(frozen=True)
class SearchStats:
    """Counters of one search. expansions: nodes expanded by simulation; rollouts:
    action rollouts simulated; calls: backend requests; nodes: graph nodes (start and
    goal results included); revisits: results merged into an existing node; reopened:
    nodes whose cost improved after expansion (re-relaxed from the graph, no rollouts);
    pruned_*: results dropped; not_at_rest: kept results still moving; max_progress: m,
    the largest +x advance of any single action."""

    expansions: int = 0
    rollouts: int = 0
    calls: int = 0
    nodes: int = 0
    revisits: int = 0
    reopened: int = 0
    pruned_flipped: int = 0
    pruned_left_corridor: int = 0
    pruned_no_motion: int = 0
    pruned_off_terrain: int = 0
    not_at_rest: int = 0
    max_progress: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class SearchResult:
    """Outcome of one 1 m search.

    Attributes:
      status: "found", "budget" (node budget spent) or "exhausted" (frontier empty).
      goal_x: m, the goal line.
      actions: (S,) int32 the path's atomic actions (S = 0 unless found).
      keys: (S, 2) uint32 the PRNG key each path action was simulated with.
      outcomes: (S,) int8 `Outcome` of each path action (GOAL for the last).
      qpos, qvel: (S + 1, 11), (S + 1, 10) the path's rest states, start first; state i
        is node i's stored state (a revisit keeps the first-found state, within the
        tolerance of the result that led there).
      poses: (S + 1, 3) x, y (m), yaw (rad) of those states.
      footprint: (S,) m, the sensing footprint of the search from each path node: how
        far ahead of the node's pose, along its heading, the nodes of the search subtree
        rooted at it (search-tree parents; the goal result included) reached.
      node_ids: (S + 1,) graph ids of the path nodes.
      stats: `SearchStats`.
      explored: (N, 3) poses of every graph node (for pictures and the footprint).
      root_outcome: (8,) int8 `Outcome` of each action from the start (-1: not simulated,
        the start was past the goal line).
      root_child_x: (8,) m x of each action's result from the start; NaN where it was
        pruned (flipped, left the corridor, did not move, off the terrain) or not simulated.
    """

    status: str
    goal_x: float
    actions: np.ndarray
    keys: np.ndarray
    outcomes: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    poses: np.ndarray
    footprint: np.ndarray
    node_ids: np.ndarray
    stats: SearchStats
    explored: np.ndarray
    root_outcome: np.ndarray = dataclasses.field(default_factory=lambda: np.full(N_ACTIONS, -1, np.int8))
    root_child_x: np.ndarray = dataclasses.field(default_factory=lambda: np.full(N_ACTIONS, np.nan))

    @property
    def found(self) -> bool:
        return self.status == "found"

    @property
    def cost(self) -> int:
        """Number of actions of the path (-1 if none was found)."""
        return int(len(self.actions)) if self.found else -1


# --------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------

def _fold_edge_keys(k, n, a):
    """(B, 2) ``fold_in(fold_in(k, n[b]), a[b])`` (JAX; k (2,), n, a (B,) uint32)."""
    import jax

    return jax.vmap(lambda n1, a1: jax.random.fold_in(jax.random.fold_in(k, n1), a1))(n, a)


def edge_keys(search_key, node_ids, actions, fold=None) -> np.ndarray:
    """(B, 2) uint32 keys ``fold_in(fold_in(search_key, node_id), action)``.

    search_key: (2,) uint32 raw key; node_ids, actions: (B,) ints. Batches are padded to
    a power of two so the jitted function compiles for few sizes. fold: a held
    ``jax.jit(_fold_edge_keys)`` (a search keeps one); None jits it for this call (JAX
    keeps the compiled sizes of this module-level function, by shape).
    """
    import jax
    import jax.numpy as jnp

    fold = jax.jit(_fold_edge_keys) if fold is None else fold
    n = np.asarray(node_ids, np.uint32)
    a = np.asarray(actions, np.uint32)
    B = len(n)
    P = padded_batch(B)
    npad = np.zeros(P, np.uint32)
    apad = np.zeros(P, np.uint32)
    npad[:B], apad[:B] = n, a
    out = fold(jnp.asarray(np.asarray(search_key, np.uint32)), npad, apad)
    return np.asarray(out, np.uint32)[:B]


# --------------------------------------------------------------------------------------
# The graph (mutable, private to one search)
# --------------------------------------------------------------------------------------


class _Graph:
    """Nodes (rest states, poses, costs, search-tree parents) and cached edge results.

    edge_child[n, a]: -1 not simulated yet, -2 pruned, else the child node id.
    """

    def __init__(self, capacity: int, tol: float, htol: float):
        self.n = 0
        self.qpos = np.zeros((capacity, 11))
        self.qvel = np.zeros((capacity, 10))
        self.pose = np.zeros((capacity, 3))
        self.g = np.full(capacity, np.inf)
        self.parent = np.full(capacity, -1, np.int64)
        self.parent_action = np.full(capacity, -1, np.int64)
        self.goal = np.zeros(capacity, bool)
        self.expanded = np.zeros(capacity, bool)
        self.edge_child = np.full((capacity, N_ACTIONS), -1, np.int64)
        self.edge_outcome = np.zeros((capacity, N_ACTIONS), np.int8)
        self.edge_key = np.zeros((capacity, N_ACTIONS, 2), np.uint32)
        self.tol, self.htol = float(tol), float(htol)
        self.n_hbins = max(1, int(math.floor(2 * math.pi / self.htol)))
        self.cells: dict[tuple[int, int, int], list[int]] = {}

    def _grow(self) -> None:
        for name in ("qpos", "qvel", "pose", "g", "parent", "parent_action", "goal", "expanded",
                     "edge_child", "edge_outcome", "edge_key"):
            a = getattr(self, name)
            fill = {"g": np.inf, "parent": -1, "parent_action": -1, "edge_child": -1}.get(name, 0)
            b = np.full((2 * a.shape[0],) + a.shape[1:], fill, a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)

    def _cell(self, pose) -> tuple[int, int, int]:
        h = int(math.floor((pose[2] % (2 * math.pi)) / (2 * math.pi) * self.n_hbins)) % self.n_hbins
        return int(math.floor(pose[0] / self.tol)), int(math.floor(pose[1] / self.tol)), h

    def find(self, pose) -> int:
        """Id of a non-goal node within the tolerance of pose (3,), or -1 (lowest id wins)."""
        cx, cy, ch = self._cell(pose)
        best = -1
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dh in (-1, 0, 1):
                    for m in self.cells.get((cx + dx, cy + dy, (ch + dh) % self.n_hbins), ()):
                        p = self.pose[m]
                        if math.hypot(p[0] - pose[0], p[1] - pose[1]) <= self.tol and \
                                abs(math.remainder(p[2] - pose[2], 2 * math.pi)) <= self.htol:
                            if best < 0 or m < best:
                                best = m
        return best

    def add(self, qpos, qvel, pose, goal: bool) -> int:
        if self.n == self.qpos.shape[0]:
            self._grow()
        m = self.n
        self.n += 1
        self.qpos[m], self.qvel[m], self.pose[m], self.goal[m] = qpos, qvel, pose, goal
        if not goal:
            self.cells.setdefault(self._cell(pose), []).append(m)
        return m


def _heuristic(x: float, goal_x: float, best_progress: float) -> float:
    return max(0.0, goal_x - x) / best_progress


def _footprint(graph: _Graph, path: np.ndarray) -> np.ndarray:
    """(len(path) - 1,) m: sensing footprint of each path node except the last (see
    `SearchResult.footprint`)."""
    N = graph.n
    on_path = np.full(N, -1, np.int64)
    on_path[path] = np.arange(len(path))
    reach = graph.g[:N] < np.inf
    anc = np.where(on_path >= 0, on_path, -1)
    cur = graph.parent[:N].copy()
    todo = (anc < 0) & reach & (cur >= 0)
    while todo.any():
        idx = np.nonzero(todo)[0]
        hit = on_path[cur[idx]] >= 0
        anc[idx[hit]] = on_path[cur[idx[hit]]]
        todo[idx[hit]] = False
        nxt = cur[idx[~hit]]
        cur[idx[~hit]] = graph.parent[nxt]
        todo[idx[~hit][graph.parent[nxt] < 0]] = False
    pose = graph.pose[:N]
    out = np.zeros(len(path) - 1)
    for i in range(len(path) - 1):
        sel = anc >= i
        p = pose[path[i]]
        ahead = (pose[sel, 0] - p[0]) * math.cos(p[2]) + (pose[sel, 1] - p[1]) * math.sin(p[2])
        out[i] = max(0.0, float(ahead.max()))
    return out


# --------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------


class _Search:
    """The mutable state of one search (private to its `astar` generator): the graph, the
    frontier (a heap of (f, -x, node, g)), the counters and the held key function."""

    def __init__(self, start: RestState, goal_x: float, key: np.ndarray, cfg: SearchConfig):
        import jax

        from emu_mjx.sim import poses_from_qpos

        self.cfg, self.goal_x, self.key = cfg, goal_x, key
        self.fold = jax.jit(_fold_edge_keys)
        self.graph = graph = _Graph(1024, cfg.position_tolerance, cfg.heading_tolerance)
        q0 = np.asarray(start.qpos, np.float64)[0]
        v0 = np.asarray(start.qvel, np.float64)[0]
        p0 = poses_from_qpos(q0[None])[0][0]
        self.start = graph.add(q0, v0, p0, goal=bool(p0[0] >= goal_x))
        graph.g[self.start] = 0.0
        self.stats = dict(SearchStats().to_dict())
        self.heap: list[tuple[float, float, int, float]] = []
        self.goal_node = -1
        self.push(self.start)

    def push(self, m: int) -> None:
        graph, cfg = self.graph, self.cfg
        h = 0.0 if graph.goal[m] else cfg.heuristic_weight * _heuristic(graph.pose[m, 0], self.goal_x, cfg.best_progress)
        heapq.heappush(self.heap, (graph.g[m] + h, -graph.pose[m, 0], m, graph.g[m]))

    def relax(self, n: int, a: int, m: int) -> None:
        graph = self.graph
        gm = graph.g[n] + 1.0
        if gm < graph.g[m]:
            if graph.expanded[m]:
                self.stats["reopened"] += 1
            graph.g[m], graph.parent[m], graph.parent_action[m] = gm, n, a
            self.push(m)

    def next_batch(self) -> list[int]:
        """Up to K frontier nodes to expand, best first; [] when a goal result is the best
        (`goal_node` set), the frontier is empty or the node budget is spent."""
        graph, heap, batch = self.graph, self.heap, []
        while heap and len(batch) < self.cfg.batch_nodes:
            f, tie, m, g = heapq.heappop(heap)
            if g > graph.g[m]:
                continue  # stale entry
            if graph.goal[m]:
                self.goal_node = m
                return []
            if graph.expanded[m]:  # reopened: re-relax its children from the graph
                for a in range(N_ACTIONS):
                    c = graph.edge_child[m, a]
                    if c >= 0:
                        self.relax(m, a, int(c))
                continue
            if m in batch:
                continue
            if self.stats["expansions"] + len(batch) >= self.cfg.max_expansions:
                heapq.heappush(heap, (f, tie, m, g))
                break
            batch.append(m)
        return batch

    def request(self, terrain_index: int, batch: list[int]) -> Request:
        """The rollouts of every action from every node of `batch` (node-major)."""
        nodes = np.repeat(np.array(batch, np.int64), N_ACTIONS)
        acts = np.tile(np.arange(N_ACTIONS, dtype=np.int32), len(batch))
        keys = edge_keys(self.key, nodes, acts, self.fold)
        B = len(nodes)
        return Request("actions", np.full(B, int(terrain_index), np.int64), keys,
                       states=RestState(self.graph.qpos[nodes], self.graph.qvel[nodes]), actions=acts,
                       goal_x=np.full(B, self.goal_x))

    def absorb(self, batch: list[int], req: Request, res: StepResult, x_limits: tuple[float, float]) -> None:
        """Store the results of `request(batch)`: prune, merge revisits, add and relax."""
        graph, stats = self.graph, self.stats
        B = len(req)
        stats["calls"] += 1
        stats["expansions"] += len(batch)
        stats["rollouts"] += B
        for n in batch:
            graph.expanded[n] = True
        for b in range(B):
            n, a = int(batch[b // N_ACTIONS]), int(req.actions[b])
            graph.edge_key[n, a] = req.keys[b]
            out = int(res.outcome[b])
            graph.edge_outcome[n, a] = out
            pose = res.pose[b]
            stats["max_progress"] = max(stats["max_progress"], float(pose[0] - graph.pose[n, 0]))
            pruned = _PRUNED.get(out)
            if pruned is None and not (x_limits[0] <= pose[0] <= x_limits[1]):
                pruned = "pruned_off_terrain"
            if pruned is not None:
                stats[pruned] += 1
                graph.edge_child[n, a] = -2
                continue
            if not bool(res.at_rest[b]):
                stats["not_at_rest"] += 1
            is_goal = out == Outcome.GOAL
            m = -1 if is_goal else graph.find(pose)
            if m >= 0:
                stats["revisits"] += 1
            else:
                m = graph.add(res.state.qpos[b], res.state.qvel[b], pose, is_goal)
            graph.edge_child[n, a] = m
            self.relax(n, a, m)

    def root_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(8,) int8 outcome and (8,) m result x of each action from the start (see
        `SearchResult.root_outcome`, `root_child_x`)."""
        graph, s = self.graph, self.start
        child = graph.edge_child[s]
        outcome = np.where(child == -1, -1, graph.edge_outcome[s]).astype(np.int8)
        x = np.where(child >= 0, graph.pose[np.maximum(child, 0), 0], np.nan)
        return outcome, x

    def result(self, status: str) -> SearchResult:
        """The `SearchResult` of the finished search (the path to `goal_node` if found)."""
        graph, s = self.graph, self.start
        self.stats["nodes"] = graph.n
        stats, explored = SearchStats(**self.stats), graph.pose[: graph.n].copy()
        root = self.root_edges()
        if status != "found":
            e = np.zeros((0,), np.int32)
            return SearchResult(status, self.goal_x, e, np.zeros((0, 2), np.uint32), e.astype(np.int8),
                                graph.qpos[[s]], graph.qvel[[s]], graph.pose[[s]], np.zeros(0),
                                np.array([s]), stats, explored, *root)
        path = [self.goal_node]
        while graph.parent[path[-1]] >= 0:
            path.append(int(graph.parent[path[-1]]))
        path = np.array(path[::-1], np.int64)
        acts = graph.parent_action[path[1:]].astype(np.int32)
        keys = graph.edge_key[path[:-1], acts]
        outs = graph.edge_outcome[path[:-1], acts]
        return SearchResult("found", self.goal_x, acts, keys, outs, graph.qpos[path], graph.qvel[path],
                            graph.pose[path], _footprint(graph, path), path, stats, explored, *root)


# the counter of each pruning outcome (off-terrain is decided by x_limits)
_PRUNED = {int(Outcome.FLIPPED): "pruned_flipped", int(Outcome.LEFT_CORRIDOR): "pruned_left_corridor",
           int(Outcome.STUCK): "pruned_no_motion"}


def astar(terrain_index: int, start: RestState, goal_x: float, key, config: SearchConfig = SearchConfig(),
          x_limits: tuple[float, float] = (-math.inf, math.inf)) -> Gen:
    """Generator of one batched A* search from a rest state to the goal line.

    Args:
      terrain_index: which terrain of the backend the search runs on.
      start: `RestState` of one run (qpos (1, 11), qvel (1, 10)), the start node.
      goal_x: m, world x of the goal line.
      key: (2,) uint32 raw PRNG key of this search (the frozen stochasticity's seed).
      config: `SearchConfig`.
      x_limits: m, results whose chassis centre leaves [x_min, x_max] are pruned (the
        terrain grid's extent).
    Yields `Request` ("actions"), receives `StepResult`; returns a `SearchResult`.
    """
    if len(start) != 1:
        raise ValueError(f"start: expected the rest state of one run, got {len(start)}")
    key = np.asarray(key, np.uint32)
    if key.shape != (2,):
        raise ValueError(f"key: expected a (2,) uint32 raw PRNG key, got shape {key.shape}")
    search = _Search(start, float(goal_x), key, config)
    while True:
        batch = search.next_batch()
        if search.goal_node >= 0:
            return search.result("found")
        if not batch:
            return search.result("budget" if search.heap else "exhausted")
        req = search.request(terrain_index, batch)
        res: StepResult = yield req
        search.absorb(batch, req, res, x_limits)


# --------------------------------------------------------------------------------------
# Running generators against a backend
# --------------------------------------------------------------------------------------


def _slice_result(res: StepResult, sl: slice) -> StepResult:
    return StepResult(res.state[sl], res.pose[sl], res.tilt[sl], res.outcome[sl], res.at_rest[sl], None)


def _pad(idx_len: int, pad: bool, min_batch: int = 8) -> int:
    if not pad:
        return idx_len
    return padded_batch(idx_len, max(8, int(min_batch)))


class Multiplexer:
    """Advances many request generators together: each `step` makes at most one
    teleport call and one actions call to the backend for all pending requests.

    Args:
      backend: an `emu_mjx.sim.Backend`.
      pad: pad every call's batch to a power of two (>= 8) by repeating the first run, so
        MJX compiles for few batch sizes; None -> pad when the backend is MJX.
      min_batch: with padding, the smallest batch of a call. An MJX call below about a
        thousand rollouts costs its latency, not its size, so a batch run that sees
        every size as its searches finish saves the compilations of the small sizes
        (about 10 s each) by padding them to one.
    """

    def __init__(self, backend, pad: bool | None = None, min_batch: int = 8):
        self.backend = backend
        self.pad = (type(backend).__name__ == "MjxBackend") if pad is None else bool(pad)
        self.min_batch = int(min_batch)
        self.pending: dict[object, tuple[Gen, Request]] = {}
        self.finished: dict[object, object] = {}
        self.backend_calls = 0
        self.rollouts = 0
        self.backend_s = 0.0  # wall time inside backend calls (s), results fetched to the host

    def add(self, name, gen: Gen) -> None:
        """Start a generator; its return value lands in `finished[name]`."""
        self._advance(name, gen, None, first=True)

    def _advance(self, name, gen: Gen, value, first: bool = False) -> None:
        try:
            req = next(gen) if first else gen.send(value)
        except StopIteration as stop:
            self.finished[name] = stop.value
            return
        if not isinstance(req, Request) or len(req) == 0:
            raise ValueError(f"generator {name!r}: expected a non-empty Request, got {req!r}")
        self.pending[name] = (gen, req)

    def __len__(self) -> int:
        return len(self.pending)

    def step(self) -> None:
        """One round: run every pending request, send each generator its results."""
        items = list(self.pending.items())
        self.pending = {}
        for kind in ("teleport", "actions"):
            group = [(n, g, r) for n, (g, r) in items if r.kind == kind]
            if not group:
                continue
            results = self._call(kind, [r for _, _, r in group])
            for (name, gen, _), res in zip(group, results):
                self._advance(name, gen, res)

    def _call(self, kind: str, reqs: Sequence[Request]) -> list[StepResult]:
        sizes = [len(r) for r in reqs]
        B = sum(sizes)
        P = _pad(B, self.pad, self.min_batch)
        idx = np.concatenate([np.arange(B), np.zeros(P - B, np.int64)])
        t0 = time.perf_counter()
        k = np.concatenate([r.terrain_index for r in reqs])[idx]
        keys = np.concatenate([r.keys for r in reqs])[idx]
        if kind == "teleport":
            res = self.backend.teleport(k, np.concatenate([r.poses for r in reqs])[idx], keys)
        else:
            states = RestState.concatenate([r.states for r in reqs])[idx]
            res = self.backend.run_actions(k, states, np.concatenate([r.actions for r in reqs])[idx], keys,
                                           np.concatenate([r.goal_x for r in reqs])[idx])
        self.backend_calls += 1
        self.rollouts += P
        self.backend_s += time.perf_counter() - t0
        out, o = [], 0
        for s in sizes:
            out.append(_slice_result(res, slice(o, o + s)))
            o += s
        return out


def drive(backend, gens: Iterable[Gen], pad: bool | None = None) -> list:
    """Run generators to completion together; returns their return values in order."""
    mux = Multiplexer(backend, pad)
    gens = list(gens)
    for i, g in enumerate(gens):
        mux.add(i, g)
    while len(mux):
        mux.step()
    return [mux.finished[i] for i in range(len(gens))]


def search(backend, terrain_index: int, start: RestState, goal_x: float, key,
           config: SearchConfig = SearchConfig()) -> SearchResult:
    """One A* search on `backend` (see `astar`); x_limits = the terrain grid's extent."""
    x0, x1, _, _ = backend.terrains.extent(int(terrain_index))
    return drive(backend, [astar(terrain_index, start, goal_x, key, config, (x0, x1))])[0]


def measure_flat_forward(backend_name: str = "native", n: int = 16, seed: int = 0) -> dict:
    """Measure one atomic action's progress along +x on flat ground (the heuristic's base).

    Returns {"forward_mean", "forward_max", "max_any_action"} in m over n runs per action.
    """
    import jax

    import emu_mjx
    from emu_mjx.terrain import build_terrain, flat_spec

    t = build_terrain(flat_spec())
    be = emu_mjx.make_backend(backend_name, [t])
    B = n * N_ACTIONS
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(seed), 2 * B), np.uint32)
    start = be.teleport(np.zeros(B, np.int64), np.tile(np.array(t.start), (B, 1)), keys[:B])
    acts = np.tile(np.arange(N_ACTIONS, dtype=np.int32), n)
    res = be.run_actions(np.zeros(B, np.int64), start.state, acts, keys[B:], np.full(B, np.inf))
    dx = res.pose[:, 0] - start.pose[:, 0]
    fwd = dx[acts == 1]
    return {"forward_mean": float(fwd.mean()), "forward_max": float(fwd.max()), "max_any_action": float(dx.max())}
