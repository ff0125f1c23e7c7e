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
A `Multiplexer` keeps the graphs of all the searches it drives in one set of numpy
arrays (`_Graph`, one slot per search) and absorbs a round's results of all of them at
once (`_absorb`: K nodes x 8 actions of each search), each search's results taken in
its own order (node-major) as one-at-a-time processing would take them: pruning;
revisits, looked up for all results at once in a sorted array of the nodes' int64 cell
codes (see `_CELL_OFFSET`), then among the batch's own earlier results; new nodes; and
relaxation (a node's g the least over its new edges, its parent the first edge that
gives it; edges that would lower an expanded node's g are relaxed one by one). The
frontier is still a heap per search (its pops and pushes were about a tenth of the
remaining overhead in a profile; an array frontier was not tried). Edge keys are numpy
Threefry-2x32, bit for bit JAX's ``fold_in``, computed ahead for blocks of node ids.
tests/search/test_astar_reference.py checks paths and counters against a plain A* that
takes one edge at a time.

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
    "round_nodes",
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


# --------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------

def _fold_edge_keys(k, n, a):
    """(B, 2) ``fold_in(fold_in(k, n[b]), a[b])`` (JAX; k (2,), n, a (B,) uint32)."""
    import jax

    return jax.vmap(lambda n1, a1: jax.random.fold_in(jax.random.fold_in(k, n1), a1))(n, a)


# Threefry-2x32's rotations (Salmon et al. 2011; JAX's `threefry2x32`), two sets of four
_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_THREEFRY_PARITY = 0x1BD11BDA


def _threefry2x32(k0, k1, x0, x1) -> tuple[np.ndarray, np.ndarray]:
    """Threefry-2x32 with 20 rounds, bit for bit JAX's ``threefry2x32`` (numpy).

    k0, k1: the key's two uint32 words; x0, x1: the count's two uint32 words; all
    arrays that broadcast to one shape (S,). Returns the two (S,) uint32 output words.
    """
    k0, k1 = np.asarray(k0, np.uint32), np.asarray(k1, np.uint32)
    ks = (k0, k1, k0 ^ k1 ^ np.uint32(_THREEFRY_PARITY))
    x0 = np.add(x0, ks[0], dtype=np.uint32)
    x1 = np.add(x1, ks[1], dtype=np.uint32)
    x0, x1 = np.broadcast_arrays(x0, x1)
    x0, x1 = x0.copy(), x1.copy()
    t = np.empty_like(x1)
    for i in range(5):
        for r in _THREEFRY_ROTATIONS[i % 2]:
            np.add(x0, x1, out=x0)
            np.left_shift(x1, np.uint32(r), out=t)
            np.right_shift(x1, np.uint32(32 - r), out=x1)
            np.bitwise_or(x1, t, out=x1)
            np.bitwise_xor(x1, x0, out=x1)
        np.add(x0, ks[(i + 1) % 3], out=x0)
        np.add(x1, ks[(i + 2) % 3], out=x1)
        np.add(x1, np.uint32(i + 1), out=x1)
    return x0, x1


def _fold_in(k0, k1, data) -> tuple[np.ndarray, np.ndarray]:
    """``jax.random.fold_in`` of raw threefry keys (k0, k1) with uint32 data, all (S,)
    or broadcastable: the key's Threefry of the count (0, data). Returns (S,) words."""
    data = np.asarray(data, np.uint32)
    return _threefry2x32(k0, k1, np.zeros_like(data), data)


def _node_edge_keys(search_key, lo: int, hi: int) -> np.ndarray:
    """(hi - lo, 8, 2) uint32 edge keys of nodes lo..hi-1 and every action (numpy)."""
    k = np.asarray(search_key, np.uint32)
    n0, n1 = _fold_in(k[0], k[1], np.arange(lo, hi, dtype=np.uint32))
    a = np.arange(N_ACTIONS, dtype=np.uint32)[None, :]
    o0, o1 = _fold_in(n0[:, None], n1[:, None], a)
    return np.stack([o0, o1], axis=-1)


def edge_keys(search_key, node_ids, actions, fold=None) -> np.ndarray:
    """(B, 2) uint32 keys ``fold_in(fold_in(search_key, node_id), action)``.

    search_key: (2,) uint32 raw (threefry) key; node_ids, actions: (B,) ints. fold: a
    held ``jax.jit(_fold_edge_keys)`` to compute them with JAX (batches padded to a power
    of two so it compiles for few sizes); None computes them in numpy (the same bits,
    `_threefry2x32`), without a JAX call.
    """
    n = np.asarray(node_ids, np.uint32)
    a = np.asarray(actions, np.uint32)
    if fold is None:
        k = np.asarray(search_key, np.uint32)
        n0, n1 = _fold_in(k[0], k[1], n)
        return np.stack(_fold_in(n0, n1, a), axis=-1)
    import jax.numpy as jnp

    B = len(n)
    P = padded_batch(B)
    npad = np.zeros(P, np.uint32)
    apad = np.zeros(P, np.uint32)
    npad[:B], apad[:B] = n, a
    out = fold(jnp.asarray(np.asarray(search_key, np.uint32)), npad, apad)
    return np.asarray(out, np.uint32)[:B]


# --------------------------------------------------------------------------------------
# The graph (mutable: one search's, or a Multiplexer's for all its searches)
# --------------------------------------------------------------------------------------


# Revisit lookup. A node's cell: x, y in tolerance steps and its heading bin (bins of at
# least the heading tolerance); a node within the tolerance of a result is looked for
# among the nodes of the 27 neighbour cells of the result's cell. They are indexed by
# coarse cells (two x two steps in x, y, one heading bin), so that the 3 x 3 x 3 fine
# neighbours lie in 2 x 2 x 3 coarse cells, and filtered by their fine cells. A coarse
# cell's int64 code is distinct for cells within +-2^20 steps (+-20 km at 1 cm) of the
# origin and heading bins below 2^11; farther cells may share codes (int64 arithmetic
# wraps the same way for a node and its neighbours), which only adds candidates that
# the fine-cell and tolerance tests drop.
_CELL_OFFSET = 1 << 20
_CELL_SPAN = 1 << 21
# the 4 coarse (x, y) neighbours (which of the two coarse cells in x, in y) and the
# 3 heading steps of the 12 coarse neighbour cells
_COARSE_XY = np.array([i * _CELL_SPAN + j for i in (0, 1) for j in (0, 1)], np.int64)
_COARSE_H = np.array([-1, 0, 1], np.int64)


def _within_tolerance(stored: np.ndarray, query: np.ndarray, stored_cell: np.ndarray, query_cell: np.ndarray,
                      tol: float, htol: float) -> np.ndarray:
    """(C,) bool: stored pose c (C, 3), in a fine cell (C, 2) (x, y steps) next to the
    query's (C, 2), is within tol (m, Euclidean in x, y) and htol (rad) of query pose c
    (C, 3), decided as ``math.hypot`` and ``math.remainder`` decide it.

    The heading difference (of yaws in [-pi, pi]) minus the nearest multiple of 2 pi is
    exact (Sterbenz), so it is the IEEE remainder (up to its sign at +-pi); numpy's
    hypot may differ from Python's in the last bit, so pairs within 1e-9 (relative) of
    the distance bound are tested again with ``math.hypot``."""
    diff = stored - query
    dh = diff[:, 2]
    d = np.hypot(diff[:, 0], diff[:, 1])
    ok = (d <= tol) & (np.abs(dh - 2 * math.pi * np.rint(dh / (2 * math.pi))) <= htol) & \
        (np.abs(stored_cell - query_cell).max(axis=1) <= 1)
    near = np.abs(d - tol) <= 1e-9 * tol
    if near.any():
        for i in near.nonzero()[0]:
            ok[i] = math.hypot(diff[i, 0], diff[i, 1]) <= tol and \
                abs(math.remainder(dh[i], 2 * math.pi)) <= htol and bool(np.abs(stored_cell[i] - query_cell[i]).max() <= 1)
    return ok


def _cell_candidates(neighbour_codes: np.ndarray, codes: np.ndarray, ids: np.ndarray):
    """Every (query, id) pair whose cell is a neighbour cell of the query's.

    neighbour_codes: (Q, J) int64 the queries' neighbour cells; codes: (M,) int64
    sorted cell codes of the indexed items and ids: (M,) their ids. Returns (P,) query
    indices, ascending, and (P,) ids (an id once per neighbour cell it sits in)."""
    q = neighbour_codes.ravel()
    lo = codes.searchsorted(q)
    hit = (codes[np.minimum(lo, len(codes) - 1)] == q).nonzero()[0] if len(codes) else lo[:0]
    if len(hit) == 0:
        e = np.zeros(0, np.int64)
        return e, e
    lo = lo[hit]
    cnt = codes.searchsorted(q[hit], "right") - lo
    owner = hit // neighbour_codes.shape[1]
    if len(hit) == int(cnt.sum()):  # one item in each cell hit: the usual case
        return owner, ids[lo]
    total = int(cnt.sum())
    first = (lo - (cnt.cumsum() - cnt)).repeat(cnt)
    return owner.repeat(cnt), ids[first + np.arange(total)]


class _Graph:
    """Nodes of one or more searches (rest states, poses, costs, search-tree parents) and
    their cached edge results, in rows of shared arrays.

    A search owns a slot: slot[r] is row r's slot, local[r] its node id in that search (0
    the start; a slot's rows increase with its ids, so "lowest id" and "lowest row" agree
    within a search). edge_child[r, a]: -1 not simulated yet, -2 pruned, else the child's
    row; cell[r]: the fine cell (x, y steps). Revisit index (see `_CELL_OFFSET`):
    cell_codes (M,) int64, sorted, the coarse cell codes (slot included) of the M non-goal
    rows, cell_ids (M,) their rows. One search's graph is private to it; a `Multiplexer`
    moves the searches it drives into one graph (per tolerance), so that a round's results
    of all of them are absorbed together (`_absorb`), and drops the rows of finished
    searches now and then (`compact`).
    """

    _ARRAYS = {"qpos": (11,), "qvel": (10,), "pose": (3,), "cell": (2,), "slot": (), "local": (), "g": (),
               "parent": (), "parent_action": (), "goal": (), "expanded": (), "edge_child": (N_ACTIONS,),
               "edge_outcome": (N_ACTIONS,), "edge_key": (N_ACTIONS, 2)}
    _DTYPES = {"cell": np.int64, "slot": np.int64, "local": np.int64, "parent": np.int64, "parent_action": np.int64,
               "goal": bool, "expanded": bool, "edge_child": np.int64, "edge_outcome": np.int8, "edge_key": np.uint32}
    _FILL = {"slot": -1, "local": -1, "g": np.inf, "parent": -1, "parent_action": -1, "edge_child": -1}

    def __init__(self, capacity: int, tol: float, htol: float):
        self.n = 0
        for name, shape in self._ARRAYS.items():
            setattr(self, name, np.full((capacity,) + shape, self._FILL.get(name, 0), self._DTYPES.get(name, float)))
        self.tol, self.htol = float(tol), float(htol)
        self.n_hbins = max(1, int(math.floor(2 * math.pi / self.htol)))
        self.cell_codes = np.zeros(0, np.int64)
        self.cell_ids = np.zeros(0, np.int64)
        # per slot: nodes made, goal line (m), weight and best progress of the heuristic
        self.slot_count = np.zeros(0, np.int64)
        self.slot_goal_x = np.zeros(0)
        self.slot_weight = np.zeros(0)
        self.slot_progress = np.ones(0)
        self.searches: dict[int, "_Search"] = {}  # the live slots' searches
        self.free: list[int] = []
        self.dead = 0  # rows of released slots

    def _grow(self, need: int) -> None:
        """Double the arrays until they hold `need` rows."""
        cap = self.qpos.shape[0]
        while cap < need:
            cap *= 2
        for name in self._ARRAYS:
            a = getattr(self, name)
            b = np.full((cap,) + a.shape[1:], self._FILL.get(name, 0), a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)

    def _more_slots(self) -> int:
        """Add a slot to the per-slot arrays; returns it."""
        self.slot_count, self.slot_goal_x = np.append(self.slot_count, 0), np.append(self.slot_goal_x, 0.0)
        self.slot_weight, self.slot_progress = np.append(self.slot_weight, 1.0), np.append(self.slot_progress, 1.0)
        return len(self.slot_count) - 1

    def new_slot(self, search=None, goal_x: float = 0.0, weight: float = 1.0, progress: float = 1.0) -> int:
        """A slot for a search (its heuristic: goal line goal_x, m; weight; best progress, m)."""
        s = self.free.pop() if self.free else self._more_slots()
        self.slot_count[s], self.slot_goal_x[s], self.slot_weight[s], self.slot_progress[s] = 0, goal_x, weight, progress
        if search is not None:
            self.searches[s] = search
        return s

    def release(self, s: int) -> None:
        """Free slot s: its rows become dead (slot -1, never matched) until `compact`."""
        rows = self.slot_rows(s)
        self.slot[rows] = -1
        self.dead += len(rows)
        self.slot_count[s] = 0
        self.searches.pop(s, None)
        self.free.append(s)

    def slot_rows(self, s: int) -> np.ndarray:
        """(N,) the rows of slot s, by node id."""
        return (self.slot[: self.n] == s).nonzero()[0]

    def cells_of(self, poses: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cells of poses (Q, 3) of slots (Q,): (Q, 2) int64 fine cells (x, y steps), (Q,)
        int64 coarse cell codes and (Q, 12) the codes of the coarse cells of their 27
        neighbours (a slot's codes are shifted by slot x 2^53, wrapping)."""
        nh = self.n_hbins
        fine = np.floor(poses[:, :2] / self.tol).astype(np.int64)
        ch = np.floor(np.mod(poses[:, 2], 2 * math.pi) / (2 * math.pi) * nh).astype(np.int64) % nh
        shift = slots << 53
        c = (((fine[:, 0] >> 1) + _CELL_OFFSET) * _CELL_SPAN + (fine[:, 1] >> 1) + _CELL_OFFSET) * nh + ch + shift
        # the coarse cells of the fine neighbours: the one of fine - 1 and the next, in x and y
        lo = (((fine[:, 0] - 1) >> 1) + _CELL_OFFSET) * _CELL_SPAN + ((fine[:, 1] - 1) >> 1) + _CELL_OFFSET
        neigh = ((lo[:, None] + _COARSE_XY) * nh + shift[:, None])[:, :, None] + ((ch[:, None] + _COARSE_H) % nh)[:, None, :]
        return fine, c, neigh.reshape(len(poses), 12)

    def find_many(self, poses: np.ndarray, slots: np.ndarray, fine: np.ndarray, neigh: np.ndarray) -> np.ndarray:
        """(Q,) int64 for each pose (Q, 3) of slots (Q,), with fine (Q, 2) and neigh (Q, 12)
        its cells (`cells_of`): the lowest row of a non-goal node of its slot within the
        tolerance, or -1."""
        best = np.full(len(poses), -1, np.int64)
        owner, cand = _cell_candidates(neigh, self.cell_codes, self.cell_ids)
        if len(cand):
            ok = _within_tolerance(self.pose[cand], poses[owner], self.cell[cand], fine[owner], self.tol, self.htol) & \
                (self.slot[cand] == slots[owner])
            owner, cand = owner[ok], cand[ok]
            if len(owner) > 1 and (owner[1:] == owner[:-1]).any():  # several: the lowest row
                low = np.full(len(poses), np.iinfo(np.int64).max)
                np.minimum.at(low, owner, cand)
                cand = low[owner]
            best[owner] = cand
        return best

    def add_many(self, qpos, qvel, poses, goal, slots, fine, codes) -> int:
        """Add nodes qpos (k, 11), qvel (k, 10), poses (k, 3), goal (k,) bool of slots (k,)
        with cells fine (k, 2) and codes (k,) (`cells_of`; non-goal nodes are indexed for
        revisits); their rows are consecutive: returns the first. Node ids follow each
        slot's count, in order."""
        k, n = len(poses), self.n
        if k == 0:
            return n
        if n + k > self.qpos.shape[0]:
            self._grow(n + k)
        sl = slice(n, n + k)
        self.qpos[sl], self.qvel[sl], self.pose[sl], self.goal[sl] = qpos, qvel, poses, goal
        self.cell[sl], self.slot[sl] = fine, slots
        order = slots.argsort(kind="stable")
        s = slots[order]
        first = np.ones(k, bool)
        first[1:] = s[1:] != s[:-1]
        start = first.nonzero()[0]
        rank = np.arange(k) - np.repeat(start, np.diff(np.append(start, k)))
        self.local[n + order] = self.slot_count[s] + rank
        np.add.at(self.slot_count, s[start], np.diff(np.append(start, k)))
        self.n += k
        keep = (~goal).nonzero()[0]
        if len(keep):
            self._index(codes[keep], keep + n)
        return n

    def _index(self, codes: np.ndarray, rows: np.ndarray) -> None:
        """Insert rows (k,) with cell codes (k,) into the sorted revisit index."""
        order = codes.argsort(kind="stable")
        new_codes, new_ids = codes[order], rows[order]
        at = self.cell_codes.searchsorted(new_codes, "right") + np.arange(len(rows))
        M = len(self.cell_codes) + len(rows)
        old = np.ones(M, bool)
        old[at] = False
        codes_out, ids_out = np.empty(M, np.int64), np.empty(M, np.int64)
        codes_out[at], ids_out[at] = new_codes, new_ids
        codes_out[old], ids_out[old] = self.cell_codes, self.cell_ids
        self.cell_codes, self.cell_ids = codes_out, ids_out

    def compact(self) -> None:
        """Drop the rows of released slots; the live searches' rows are renumbered (in
        order, so every tie-break keeps)."""
        n = self.n
        keep = self.slot[:n] >= 0
        new = np.cumsum(keep) - 1
        m = int(keep.sum())
        for name in self._ARRAYS:
            a = getattr(self, name)
            a[:m] = a[:n][keep]
            a[m:n] = self._FILL.get(name, 0)
        for a in (self.parent[:m], self.edge_child[:m]):
            a[a >= 0] = new[a[a >= 0]]
        alive = keep[self.cell_ids]
        self.cell_codes, self.cell_ids = self.cell_codes[alive], new[self.cell_ids[alive]]
        self.n, self.dead = m, 0
        for search in self.searches.values():
            search.renumber(new)

    def find(self, pose, slot: int = 0) -> int:
        """Row of a non-goal node of `slot` within the tolerance of pose (3,), or -1
        (lowest row wins)."""
        p = np.asarray(pose, np.float64)[None]
        s = np.array([slot], np.int64)
        fine, _, neigh = self.cells_of(p, s)
        return int(self.find_many(p, s, fine, neigh)[0])

    def add(self, qpos, qvel, pose, goal: bool, slot: int = 0) -> int:
        """Add one node (qpos (11,), qvel (10,), pose (3,)) to `slot` (made if new);
        returns its row."""
        while slot >= len(self.slot_count):
            self._more_slots()
        p = np.asarray(pose, np.float64)[None]
        s = np.array([slot], np.int64)
        fine, own, _ = self.cells_of(p, s)
        return self.add_many(np.asarray(qpos)[None], np.asarray(qvel)[None], p, np.array([bool(goal)]), s, fine, own)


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
class _SearchRequest(Request):
    """A search's `Request`, with the search that made it (so a `Multiplexer` can absorb
    the results of many searches together)."""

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
        self.graph = graph = _Graph(64, cfg.position_tolerance, cfg.heading_tolerance)
        self.slot = graph.new_slot(self, goal_x, cfg.heuristic_weight, cfg.best_progress)
        self.keys = np.zeros((0, N_ACTIONS, 2), np.uint32)
        most = max(cfg.batch_nodes, cfg.max_batch_nodes if cfg.batch_growth else 1)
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

    def move_to(self, graph: _Graph) -> bool:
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
            self.keys = np.concatenate([self.keys, _node_edge_keys(self.key, len(self.keys), hi)])
        nodes = b.repeat(N_ACTIONS)
        B = len(nodes)
        self.batch = batch
        self.pending = _SearchRequest("actions", np.full(B, int(terrain_index), np.int64), self.keys[ids].reshape(B, 2),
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


# a shared graph drops finished searches' rows once they outnumber the live ones and this
_COMPACT_ROWS = 1 << 14
# why a result was dropped: 0 kept, else an index into _PRUNED_NAMES (the counter)
_PRUNED_NAMES = ("", "pruned_flipped", "pruned_left_corridor", "pruned_no_motion", "pruned_off_terrain")
_PRUNE_REASON = np.zeros(256, np.int64)
_PRUNE_REASON[[int(Outcome.FLIPPED), int(Outcome.LEFT_CORRIDOR), int(Outcome.STUCK)]] = [1, 2, 3]


def _prune_reason(outcome: np.ndarray, x: np.ndarray, lo, hi) -> np.ndarray:
    """(B,) int64 why each result is dropped (0: kept; see `_PRUNED_NAMES`): flipped, left
    the corridor, did not move (by outcome, (B,) int8), else off the terrain (x (B,) m
    outside [lo, hi], scalars or (B,))."""
    why = _PRUNE_REASON[outcome]  # int8 codes: a negative one counts from the end, as its uint8 would
    off = ~((lo <= x) & (x <= hi))
    why[off & (why == 0)] = 4
    return why


def _first_match(pose: np.ndarray, slots: np.ndarray, fine: np.ndarray, own: np.ndarray, neigh: np.ndarray,
                 tol: float, htol: float) -> np.ndarray:
    """(U,) int64 for U results in order (pose (U, 3) of slots (U,), cells fine (U, 2), own
    (U,), neigh (U, 12) as `_Graph.cells_of` gives them), none near an existing node: the
    index of the earliest earlier result of its slot within the tolerance that made a
    node of its own (it merges into that node), or -1 (it makes one)."""
    into = np.full(len(pose), -1, np.int64)
    if len(pose) < 2:
        return into
    order = np.argsort(own, kind="stable")
    later, earlier = _cell_candidates(neigh, own[order], order)
    sel = earlier < later
    if not sel.any():
        return into
    later, earlier = later[sel], earlier[sel]
    ok = _within_tolerance(pose[earlier], pose[later], fine[earlier], fine[later], tol, htol) & \
        (slots[earlier] == slots[later])
    for q, c in sorted(zip(later[ok].tolist(), earlier[ok].tolist())):
        if into[q] < 0 and into[c] < 0:
            into[q] = c
    return into


def _children(graph: _Graph, slots: np.ndarray, goal: np.ndarray, pose: np.ndarray, state: RestState):
    """Rows (C,) int64 of C kept results in order (of slots (C,), goal (C,) bool, pose
    (C, 3), their rest states): an existing node of the slot within the tolerance (lowest
    row), else an earlier result of the same slot and batch within it (the node it
    made), else a new node. Also (C,) bool: the result was a revisit."""
    fine, own, neigh = graph.cells_of(pose, slots)
    m = np.full(len(goal), -1, np.int64)
    ng = (~goal).nonzero()[0]
    m[ng] = graph.find_many(pose[ng], slots[ng], fine[ng], neigh[ng])
    fresh = ng[m[ng] < 0]
    into = _first_match(pose[fresh], slots[fresh], fine[fresh], own[fresh], neigh[fresh], graph.tol, graph.htol)
    make = goal.copy()
    make[fresh[into < 0]] = True
    made = make.nonzero()[0]
    m[made] = graph.add_many(state.qpos[made], state.qvel[made], pose[made], goal[made], slots[made], fine[made],
                             own[made]) + np.arange(len(made))
    merged = into >= 0
    if merged.any():
        m[fresh[merged]] = m[fresh[into[merged]]]
    return m, ~make


def _relax(graph: _Graph, n: np.ndarray, a: np.ndarray, m: np.ndarray) -> None:
    """`_Search.relax(n[i], a[i], m[i])` for i = 0, 1, ... in order, (E,) int64 rows and
    actions, in numpy. A node's g becomes the least of g[n] + 1 over its edges (and its
    own), its parent the first edge that gives it; only that final entry is pushed (the
    earlier ones would be stale). When an edge would lower the g of an expanded node (a
    reopening, or a node of this batch whose own edges then relax from the new g), the
    edges are relaxed one by one instead."""
    gc = graph.g[n] + 1.0
    better = gc < graph.g[m]
    if not better.any():
        return
    if (better & graph.expanded[m]).any():
        searches = graph.searches
        for i, s in enumerate(graph.slot[n].tolist()):
            searches[s].relax(int(n[i]), int(a[i]), int(m[i]))
        return
    order = np.lexsort((gc, m))  # by node, then candidate g, then edge order (stable)
    ms = m[order]
    first = np.ones(len(ms), bool)
    first[1:] = ms[1:] != ms[:-1]
    e = order[first]
    e = e[better[e]]
    graph.g[m[e]], graph.parent[m[e]], graph.parent_action[m[e]] = gc[e], n[e], a[e]
    _push(graph, m[e])


def _push(graph: _Graph, rows: np.ndarray) -> None:
    """`_Search.push` of rows (P,) int64 into their searches' heaps: the same entries, f
    computed in numpy."""
    slot = graph.slot[rows]
    x = graph.pose[rows, 0]
    h = graph.slot_weight[slot] * (np.maximum(0.0, graph.slot_goal_x[slot] - x) / graph.slot_progress[slot])
    g = graph.g[rows]
    f = g + np.where(graph.goal[rows], 0.0, h)
    searches = graph.searches
    for s, e in zip(slot.tolist(), zip(f.tolist(), (-x).tolist(), rows.tolist(), g.tolist())):
        heapq.heappush(searches[s].heap, e)


def _absorb(searches: Sequence[_Search], results: Sequence[StepResult]) -> None:
    """Store the results of the searches' pending requests (all in one graph): prune,
    merge revisits, add and relax, in numpy over all of them at once; each search's
    results are taken in its own order, as it would take them alone."""
    graph = searches[0].graph
    sizes = np.array([len(s.batch) * N_ACTIONS for s in searches])
    seg = np.repeat(np.arange(len(searches)), sizes)
    b = np.array([m for s in searches for m in s.batch], np.int64)
    graph.expanded[b] = True
    nodes = b.repeat(N_ACTIONS)
    acts = np.concatenate([s.pending.actions for s in searches]).astype(np.int64)
    one = len(results) == 1
    out = results[0].outcome if one else np.concatenate([r.outcome for r in results])
    pose = np.asarray(results[0].pose if one else np.concatenate([r.pose for r in results]), np.float64)
    graph.edge_key[nodes, acts] = np.concatenate([s.pending.keys for s in searches])
    graph.edge_outcome[nodes, acts] = out
    prog = pose[:, 0] - graph.pose[nodes, 0]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    progress = np.fmax.reduceat(prog, starts).tolist()
    lims = np.array([s.x_limits for s in searches])
    why = _prune_reason(out, pose[:, 0], *(lims[seg].T if not one else lims[0]))
    pruned = np.bincount(seg * len(_PRUNED_NAMES) + why, minlength=len(searches) * len(_PRUNED_NAMES))
    kept = (why == 0).nonzero()[0]
    graph.edge_child[nodes[why > 0], acts[why > 0]] = -2
    at_rest = np.asarray(results[0].at_rest if one else np.concatenate([r.at_rest for r in results]), bool)[kept]
    revisits = np.zeros(len(searches), np.int64)
    if len(kept):
        qpos = results[0].state.qpos if one else np.concatenate([r.state.qpos for r in results])
        qvel = results[0].state.qvel if one else np.concatenate([r.state.qvel for r in results])
        slots = graph.slot[nodes[kept]]
        m, revisit = _children(graph, slots, out[kept] == Outcome.GOAL, pose[kept],
                               RestState(qpos[kept], qvel[kept]))
        graph.edge_child[nodes[kept], acts[kept]] = m
        revisits = np.bincount(seg[kept][revisit], minlength=len(searches))
        _relax(graph, nodes[kept], acts[kept], m)
    moving = np.bincount(seg[kept][~at_rest], minlength=len(searches)).tolist()
    pruned = pruned.reshape(len(searches), len(_PRUNED_NAMES)).tolist()
    for j, s in enumerate(searches):
        st = s.stats
        st["calls"] += 1
        st["expansions"] += len(s.batch)
        st["rollouts"] += int(sizes[j])
        st["max_progress"] = float(np.fmax(st["max_progress"], progress[j]))
        for i in range(1, len(_PRUNED_NAMES)):
            st[_PRUNED_NAMES[i]] += pruned[j][i]
        st["not_at_rest"] += moving[j]
        st["revisits"] += int(revisits[j])
        s.batch, s.pending = [], None
    if graph.dead > max(graph.n - graph.dead, _COMPACT_ROWS) and len(graph.searches) == len(searches):
        graph.compact()


# The value a `Multiplexer` sends a search whose results it has absorbed itself
_ABSORBED = object()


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
    ``yield from`` does: a `Multiplexer` may absorb them for the search.)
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
        if res is not _ABSORBED:
            _absorb([search], [res])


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

    The A* searches among them (`astar`) share one graph per tolerance: the results of
    all of them in a round are absorbed together (`_absorb`), each search as it would
    absorb its own.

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
        self.graphs: dict[tuple[float, float], _Graph] = {}  # the searches' shared graphs, by tolerances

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
        if isinstance(req, _SearchRequest):  # a new search: into the shared graph
            g = req.search.graph
            if (g.tol, g.htol) not in self.graphs:
                self.graphs[g.tol, g.htol] = _Graph(4096, g.tol, g.htol)
            req.search.move_to(self.graphs[g.tol, g.htol])
        self.pending[name] = (gen, req)

    def __len__(self) -> int:
        return len(self.pending)

    def _ours(self, req: Request) -> bool:
        """Whether req is a search's pending request in one of our graphs."""
        return isinstance(req, _SearchRequest) and req.search.pending is req and \
            self.graphs.get((req.search.graph.tol, req.search.graph.htol)) is req.search.graph

    def step(self) -> None:
        """One round: run every pending request, send each generator its results (the
        searches in our graphs: their results absorbed, all of a graph's at once)."""
        items = list(self.pending.items())
        self.pending = {}
        for kind in ("teleport", "actions"):
            group = [(n, g, r) for n, (g, r) in items if r.kind == kind]
            if not group:
                continue
            results = self._call(kind, [r for _, _, r in group])
            ours = [self._ours(r) for _, _, r in group]
            by_graph: dict[int, tuple[list, list]] = {}
            for (_, _, r), res, o in zip(group, results, ours):
                if o:
                    ss, rr = by_graph.setdefault(id(r.search.graph), ([], []))
                    ss.append(r.search)
                    rr.append(res)
            for ss, rr in by_graph.values():
                _absorb(ss, rr)
            for (name, gen, _), res, o in zip(group, results, ours):
                self._advance(name, gen, _ABSORBED if o else res)

    def _call(self, kind: str, reqs: Sequence[Request]) -> list[StepResult]:
        sizes = [len(r) for r in reqs]
        B = sum(sizes)
        P = _pad(B, self.pad, self.min_batch)
        idx = np.concatenate([np.arange(B), np.zeros(P - B, np.int64)])

        def cat(arrays):  # the runs of all requests, padded by repeating the first
            a = np.concatenate(arrays)
            return a if P == B else a[idx]

        t0 = time.perf_counter()
        k = cat([r.terrain_index for r in reqs])
        keys = cat([r.keys for r in reqs])
        if kind == "teleport":
            res = self.backend.teleport(k, cat([r.poses for r in reqs]), keys)
        else:
            states = RestState(cat([r.states.qpos for r in reqs]), cat([r.states.qvel for r in reqs]))
            res = self.backend.run_actions(k, states, cat([r.actions for r in reqs]), keys,
                                           cat([r.goal_x for r in reqs]))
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
