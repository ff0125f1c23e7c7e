"""The A* searches' graph: nodes, their cached edge results, the revisit index, and the
absorption of a round's results (`search.astar`'s bookkeeping, in numpy).

A `Graph` holds the nodes of one search, or of every search a `search.multiplexer.Multiplexer`
drives (one slot per search), in rows of shared arrays. `absorb` stores a round's
results of many searches at once (K nodes x 8 actions of each), each search's results
taken in its own order (node-major) as one-at-a-time processing would take them:
pruning; revisits, looked up for all results at once in a sorted array of the nodes'
int64 cell codes (see `_CELL_OFFSET`), then among the batch's own earlier results; new
nodes; and relaxation (a node's g the least over its new edges, its parent the first
edge that gives it; edges that would lower an expanded node's g are relaxed one by one).
The frontier is still a heap per search (its pops and pushes were about a tenth of the
remaining overhead in a profile; an array frontier was not tried).
tests/search/test_astar_reference.py checks paths and counters against a plain A* that
takes one edge at a time.

The searches a graph serves are `search.astar`'s (private to their generators); what this
module uses of one: ``graph``, ``slot``, ``batch`` (rows in flight), ``pending`` (its
`search.astar.Request`: ``actions``, ``keys``), ``x_limits``, ``stats`` (a dict of
`search.astar.SearchStats` fields), ``heap``, ``relax(n, a, m)`` and ``renumber(new)``.
"""

from __future__ import annotations

import heapq
import math
from typing import Sequence

import numpy as np

from emu_mjx.sim import Outcome, RestState, StepResult
from search.keys import N_ACTIONS

__all__ = ["COMPACT_ROWS", "Graph", "absorb"]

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


class Graph:
    """Nodes of one or more searches (rest states, poses, costs, search-tree parents) and
    their cached edge results, in rows of shared arrays.

    A search owns a slot: slot[r] is row r's slot, local[r] its node id in that search (0
    the start; a slot's rows increase with its ids, so "lowest id" and "lowest row" agree
    within a search). edge_child[r, a]: -1 not simulated yet, -2 pruned, else the child's
    row; cell[r]: the fine cell (x, y steps). Revisit index (see `_CELL_OFFSET`):
    cell_codes (M,) int64, sorted, the coarse cell codes (slot included) of the M non-goal
    rows, cell_ids (M,) their rows. One search's graph is private to it; a `search.multiplexer.Multiplexer`
    moves the searches it drives into one graph (per tolerance), so that a round's results
    of all of them are absorbed together (`absorb`), and drops the rows of finished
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
        self.searches: dict[int, object] = {}  # the live slots' searches (`search.astar`)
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


# a shared graph drops finished searches' rows once they outnumber the live ones and this
COMPACT_ROWS = 1 << 14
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
    (U,), neigh (U, 12) as `Graph.cells_of` gives them), none near an existing node: the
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


def _children(graph: Graph, slots: np.ndarray, goal: np.ndarray, pose: np.ndarray, state: RestState):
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


def _relax(graph: Graph, n: np.ndarray, a: np.ndarray, m: np.ndarray) -> None:
    """A search's ``relax(n[i], a[i], m[i])`` for i = 0, 1, ... in order, (E,) int64 rows and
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


def _push(graph: Graph, rows: np.ndarray) -> None:
    """A search's ``push`` of rows (P,) int64 into their searches' heaps: the same entries, f
    computed in numpy."""
    slot = graph.slot[rows]
    x = graph.pose[rows, 0]
    h = graph.slot_weight[slot] * (np.maximum(0.0, graph.slot_goal_x[slot] - x) / graph.slot_progress[slot])
    g = graph.g[rows]
    f = g + np.where(graph.goal[rows], 0.0, h)
    searches = graph.searches
    for s, e in zip(slot.tolist(), zip(f.tolist(), (-x).tolist(), rows.tolist(), g.tolist())):
        heapq.heappush(searches[s].heap, e)


def absorb(searches: Sequence, results: Sequence[StepResult]) -> None:
    """Store the results of the searches' pending requests (all in one graph): prune,
    merge revisits, add and relax, in numpy over all of them at once; each search's
    results are taken in its own order, as it would take them alone.

    searches: S `search.astar` searches with a request in flight (module docstring);
    results: S `StepResult`s, search j's of len(batch_j) x 8 rollouts (node-major), or
    one `StepResult` of all of them in order. Updates the graph, the heaps and the
    searches' counters; clears their batch and pending request."""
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
    if graph.dead > max(graph.n - graph.dead, COMPACT_ROWS) and len(graph.searches) == len(searches):
        graph.compact()

