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
* nodes per round: a search pops its K best frontier nodes per backend call, and more
  once it has run long (`round_nodes`: max(K, min(max_batch_nodes, floor(batch_growth x
  expansions so far)))), so that the few long searches a batch run ends with do not
  cost one backend call's latency per K nodes. The rule reads only the search's own
  counter: a search's path depends on its key and config alone, not on which other
  searches share its calls.

Frozen stochasticity
--------------------
The simulator is stochastic between runs. Inside one search every (node, action)
result is simulated once, with a PRNG key derived from the search key, the node id and
the action (``fold_in(fold_in(key, node), action)``), and kept in the graph. A result
within ``position_tolerance`` (1 cm, Euclidean in x, y) and ``heading_tolerance``
(2 deg) of an existing node *is* that node (a revisit): it takes that node's stored
rest state and, once expanded, its stored action results, never re-simulating. The
graph is rebuilt for each 1 m run. Same key and config (K included) -> same path.

Bookkeeping
-----------
A search's nodes and cached results are rows of a `search.graph.Graph` (one slot per
search); `search.graph.absorb` stores a round's results of many searches at once, each
search's taken in its own order as one-at-a-time processing would take them. Edge keys
are numpy Threefry-2x32, bit for bit JAX's ``fold_in``, computed ahead for blocks of node
ids (`search.keys`). tests/search/test_astar_reference.py checks paths and counters
against a plain A* that takes one edge at a time.

Protocol
--------
`astar` is a generator: it yields `Request` batches (rollouts it needs) and receives
the backend's `StepResult` for each; its return value is the `SearchResult`.
`search.multiplexer.drive` / `search.multiplexer.Multiplexer` run many such generators
(searches on different terrains, whole instructor sequences) together, one backend call
per round for all of them (`search.multiplexer.search`: one search on a backend).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from typing import Generator

import numpy as np

from emu_mjx.sim import RestState, StepResult
from emu_mjx.terrain_specs import check_memory
from search.graph import Graph, absorb
from search.keys import N_ACTIONS, node_edge_keys

__all__ = [
    "ABSORBED",
    "ROLLOUT_BYTES",
    "FLAT_FORWARD_PROGRESS",
    "PROGRESS_MARGIN",
    "Gen",
    "SearchConfig",
    "round_nodes",
    "SearchStats",
    "SearchResult",
    "Request",
    "SearchRequest",
    "astar",
    "measure_flat_forward",
]

# Bytes one rollout of a backend call holds for certain (native backend): its request
# (terrain index int64 8, key 2 x uint32 8, qpos 11 + qvel 10 float64 168, action int32 4,
# goal_x float64 8) and its result (the rest state 168, pose 3 x float64 24, tilt 8,
# outcome int8 1, at_rest bool 1): 196 + 202 (a test sums a real call's arrays).
ROLLOUT_BYTES = 398
FLAT_FORWARD_PROGRESS = 0.225  # m: mean "forward" on flat ground (measure_flat_forward, 16 runs; max 0.229)
PROGRESS_MARGIN = 1.35  # best single-action progress = margin x flat forward distance (0.30 m; 0.268 m seen on a stepfield)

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
      batch_nodes: K, frontier nodes expanded per backend call (K x 8 rollouts) while
        the search is short.
      heuristic_weight: w >= 1 of weighted A* (f = g + w h); 1 = optimal A*.
      batch_growth: >= 0; after e node expansions the search pops
        max(K, min(max_batch_nodes, floor(batch_growth x e))) nodes per call
        (`round_nodes`); 0: always K. At 1/8 a search passes K = 2 after 24 expansions and
        reaches 64 nodes per call at 512.
      max_batch_nodes: >= 1, the most nodes one search pops per call under batch_growth.
    Older records (no batch_growth) are searches with batch_growth 0; `to_dict` leaves
    both fields out at 0 so such a record still reads as the same settings.
    """

    goal_distance: float = 1.0
    position_tolerance: float = 0.01
    heading_tolerance: float = math.radians(2.0)
    best_progress: float = FLAT_FORWARD_PROGRESS * PROGRESS_MARGIN
    max_expansions: int = 4000
    batch_nodes: int = 16
    heuristic_weight: float = 1.0
    batch_growth: float = 0.125
    max_batch_nodes: int = 64

    def __post_init__(self):
        for name in ("goal_distance", "position_tolerance", "heading_tolerance", "best_progress"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SearchConfig.{name}: expected a finite number > 0, got {v!r}")
        w = self.heuristic_weight
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 1.0):
            raise ValueError(f"SearchConfig.heuristic_weight: expected a finite number >= 1, got {w!r}")
        b = self.batch_growth
        if not (isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) and b >= 0):
            raise ValueError(f"SearchConfig.batch_growth: expected a finite number >= 0, got {b!r}")
        for name in ("max_expansions", "batch_nodes", "max_batch_nodes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"SearchConfig.{name}: expected an integer >= 1, got {v!r}")
        n = self.call_nodes()
        check_memory("SearchConfig.batch_nodes", self.round_bytes(),
                     f"a backend call of {n} nodes ({n * N_ACTIONS} rollouts of {ROLLOUT_BYTES} B)")

    def call_nodes(self) -> int:
        """Nodes in a search's first backend call, which every search makes: K, and never more
        than the node budget (`_Search.next_batch` pops at most what is left of it). Later
        calls of a long search may hold up to max_batch_nodes (`round_nodes`)."""
        return min(self.batch_nodes, self.max_expansions)

    def round_bytes(self) -> int:
        """Bytes the arrays of a search's first backend call hold at least (`ROLLOUT_BYTES`
        per rollout, 8 rollouts per node)."""
        return self.call_nodes() * N_ACTIONS * ROLLOUT_BYTES

    def to_dict(self) -> dict:
        """The settings as a dict; without batch_growth and max_batch_nodes when batch_growth
        is 0 (a record written before they existed reads the same)."""
        d = dataclasses.asdict(self)
        if not self.batch_growth:
            del d["batch_growth"], d["max_batch_nodes"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SearchConfig":
        """The inverse of `to_dict` (a dict without batch_growth: 0, as written before it existed)."""
        return cls(**({"batch_growth": 0.0} | dict(d)))


def round_nodes(expansions: int, config: SearchConfig) -> int:
    """K_eff: how many frontier nodes a search pops for its next backend call.

    K_eff = max(K, min(max_batch_nodes, floor(batch_growth x expansions))), K =
    config.batch_nodes, `expansions` the node expansions the search has made so far (>= 0).
    A short search (the usual 1 m run: tens of expansions) keeps K; a long one (the tail
    of a batch run, hundreds to thousands of expansions at K = 2, one call each) pops a
    share of what it has expanded, so its rounds grow with the logarithm of its
    expansions, not linearly. The frontier's size and the node budget cap the batch too
    (`_Search.next_batch`). Depends on the search's own counter only, so a terrain's
    trace does not depend on the pool or the other searches. Returns a count >= K.
    """
    k = config.batch_nodes
    if not config.batch_growth:
        return k
    return max(k, min(config.max_batch_nodes, math.floor(config.batch_growth * expansions)))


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

def _heuristic(x: float, goal_x: float, best_progress: float) -> float:
    return max(0.0, goal_x - x) / best_progress


def _footprint(parent: np.ndarray, g: np.ndarray, pose: np.ndarray, path: np.ndarray) -> np.ndarray:
    """(len(path) - 1,) m: sensing footprint of each path node except the last (see
    `SearchResult.footprint`), from a search's N nodes: parent (N,) ids (-1: none), g
    (N,), pose (N, 3), path (S + 1,) ids."""
    N = len(parent)
    on_path = np.full(N, -1, np.int64)
    on_path[path] = np.arange(len(path))
    reach = g < np.inf
    anc = np.where(on_path >= 0, on_path, -1)
    cur = parent.copy()
    todo = (anc < 0) & reach & (cur >= 0)
    while todo.any():
        idx = np.nonzero(todo)[0]
        hit = on_path[cur[idx]] >= 0
        anc[idx[hit]] = on_path[cur[idx[hit]]]
        todo[idx[hit]] = False
        nxt = cur[idx[~hit]]
        cur[idx[~hit]] = parent[nxt]
        todo[idx[~hit][parent[nxt] < 0]] = False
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


@dataclasses.dataclass(frozen=True, eq=False)
class SearchRequest(Request):
    """A search's `Request`, with the search that made it (so a
    `search.multiplexer.Multiplexer` can absorb the results of many searches together).
    search: the `astar` generator's search state (its ``graph``, ``pending``, ``move_to``)."""

    search: object = None


class _Search:
    """The mutable state of one search (private to its `astar` generator): its slot of a
    graph, the frontier (a heap of (f, -x, row, g)), the counters, the batch in flight
    (rows) and the edge keys of node ids 0 .. len(keys) - 1 (keys (N, 8, 2) uint32,
    computed ahead in growing blocks: ids are consecutive, so one numpy call covers many
    batches)."""

    def __init__(self, start: RestState, goal_x: float, key: np.ndarray, cfg: SearchConfig,
                 x_limits: tuple[float, float]):
        from emu_mjx.sim import poses_from_qpos

        self.cfg, self.goal_x, self.key, self.x_limits = cfg, goal_x, key, (float(x_limits[0]), float(x_limits[1]))
        self.graph = graph = Graph(64, cfg.position_tolerance, cfg.heading_tolerance)
        self.slot = graph.new_slot(self, goal_x, cfg.heuristic_weight, cfg.best_progress)
        self.keys = np.zeros((0, N_ACTIONS, 2), np.uint32)
        most = min(max(cfg.batch_nodes, cfg.max_batch_nodes if cfg.batch_growth else 1), cfg.max_expansions)
        self.actions = np.tile(np.arange(N_ACTIONS, dtype=np.int32), most)  # (8 K_eff,) node-major
        q0 = np.asarray(start.qpos, np.float64)[0]
        v0 = np.asarray(start.qvel, np.float64)[0]
        p0 = poses_from_qpos(q0[None])[0][0]
        self.start = graph.add(q0, v0, p0, bool(p0[0] >= goal_x), self.slot)
        graph.g[self.start] = 0.0
        self.stats = dict(SearchStats().to_dict())
        self.heap: list[tuple[float, float, int, float]] = []
        self.goal_node = -1
        self.batch: list[int] = []
        self.pending: Request | None = None
        self.push(self.start)

    def move_to(self, graph: Graph) -> bool:
        """Move a search that has only its start node into `graph` (same tolerances);
        False (and nothing moved) otherwise."""
        old = self.graph
        if old is graph or old.n != 1 or (old.tol, old.htol) != (graph.tol, graph.htol):
            return False
        slot = graph.new_slot(self, self.goal_x, self.cfg.heuristic_weight, self.cfg.best_progress)
        row = graph.add(old.qpos[0], old.qvel[0], old.pose[0], bool(old.goal[0]), slot)
        graph.g[row], graph.expanded[row] = old.g[0], old.expanded[0]
        old.release(self.slot)
        self.graph, self.slot = graph, slot
        self.renumber(np.array([row]))
        return True

    def renumber(self, new: np.ndarray) -> None:
        """Rows changed: row r is now new[r] (heap, start, goal, batch in flight)."""
        self.heap = [(f, t, int(new[m]), g) for f, t, m, g in self.heap]  # in order: still a heap
        self.start = int(new[self.start])
        self.goal_node = int(new[self.goal_node]) if self.goal_node >= 0 else -1
        self.batch = [int(new[m]) for m in self.batch]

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
        """Up to K_eff (`round_nodes`) frontier rows to expand, best first; [] when a goal
        result is the best (`goal_node` set), the frontier is empty or the node budget is
        spent."""
        graph, heap, batch, taken = self.graph, self.heap, [], set()
        k = round_nodes(self.stats["expansions"], self.cfg)
        room = min(k, self.cfg.max_expansions - self.stats["expansions"])
        while heap and len(batch) < k:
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
            if m in taken:
                continue
            if len(batch) >= room:
                heapq.heappush(heap, (f, tie, m, g))
                break
            batch.append(m)
            taken.add(m)
        return batch

    def request(self, terrain_index: int, batch: list[int]) -> Request:
        """The rollouts of every action from every row of `batch` (node-major)."""
        graph = self.graph
        b = np.array(batch, np.int64)
        ids = graph.local[b]
        need = int(ids.max()) + 1
        if need > len(self.keys):
            hi = max(need, 2 * len(self.keys), 128)
            self.keys = np.concatenate([self.keys, node_edge_keys(self.key, len(self.keys), hi)])
        nodes = b.repeat(N_ACTIONS)
        B = len(nodes)
        self.batch = batch
        self.pending = SearchRequest("actions", np.full(B, int(terrain_index), np.int64), self.keys[ids].reshape(B, 2),
                                      states=RestState(graph.qpos[nodes], graph.qvel[nodes]),
                                      actions=self.actions[:B].copy(), goal_x=np.full(B, self.goal_x), search=self)
        return self.pending

    def root_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(8,) int8 outcome and (8,) m result x of each action from the start (see
        `SearchResult.root_outcome`, `root_child_x`)."""
        graph, s = self.graph, self.start
        child = graph.edge_child[s]
        outcome = np.where(child == -1, -1, graph.edge_outcome[s]).astype(np.int8)
        x = np.where(child >= 0, graph.pose[np.maximum(child, 0), 0], np.nan)
        return outcome, x

    def result(self, status: str) -> SearchResult:
        """The `SearchResult` of the finished search (the path to `goal_node` if found);
        frees the search's slot."""
        graph, s = self.graph, self.start
        rows = graph.slot_rows(self.slot)
        self.stats["nodes"] = len(rows)
        stats, explored = SearchStats(**self.stats), graph.pose[rows]
        root = self.root_edges()
        if status != "found":
            e = np.zeros((0,), np.int32)
            out = SearchResult(status, self.goal_x, e, np.zeros((0, 2), np.uint32), e.astype(np.int8),
                               graph.qpos[[s]], graph.qvel[[s]], graph.pose[[s]], np.zeros(0),
                               graph.local[[s]], stats, explored, *root)
        else:
            path = [self.goal_node]
            while graph.parent[path[-1]] >= 0:
                path.append(int(graph.parent[path[-1]]))
            path = np.array(path[::-1], np.int64)
            acts = graph.parent_action[path[1:]].astype(np.int32)
            parent = graph.parent[rows]
            parent = np.where(parent >= 0, graph.local[np.maximum(parent, 0)], -1)
            ids = graph.local[path]
            out = SearchResult("found", self.goal_x, acts, graph.edge_key[path[:-1], acts],
                               graph.edge_outcome[path[:-1], acts], graph.qpos[path], graph.qvel[path],
                               graph.pose[path], _footprint(parent, graph.g[rows], explored, ids), ids, stats,
                               explored, *root)
        graph.release(self.slot)
        return out


# The value a `search.multiplexer.Multiplexer` sends a search whose results it has absorbed
# itself (`search.graph.absorb`, with the other searches of its graph)
ABSORBED = object()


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
    Yields `Request` ("actions"), receives `StepResult`; returns a `SearchResult`. (A
    generator that passes these requests on must pass the results back unchanged, as
    ``yield from`` does: a `search.multiplexer.Multiplexer` may absorb them for the
    search and send `ABSORBED` instead.)
    """
    if len(start) != 1:
        raise ValueError(f"start: expected the rest state of one run, got {len(start)}")
    key = np.asarray(key, np.uint32)
    if key.shape != (2,):
        raise ValueError(f"key: expected a (2,) uint32 raw PRNG key, got shape {key.shape}")
    search = _Search(start, float(goal_x), key, config, x_limits)
    while True:
        batch = search.next_batch()
        if search.goal_node >= 0:
            return search.result("found")
        if not batch:
            return search.result("budget" if search.heap else "exhausted")
        res = yield search.request(terrain_index, batch)
        if res is not ABSORBED:
            absorb([search], [res])


def measure_flat_forward(backend_name: str = "native", n: int = 16, seed: int = 0) -> dict:
    """Measure one atomic action's progress along +x on flat ground (the heuristic's base).

    Returns {"forward_mean", "forward_max", "max_any_action"} in m over n runs per action.
    """
    import jax

    import emu_mjx
    from emu_mjx import build_terrain, flat_spec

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
