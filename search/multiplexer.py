"""Running request generators against a backend: many A* searches (`search.astar.astar`),
whole instructor sequences or oracle ladders advance together, one backend call per
round for all of them.

A generator yields `search.astar.Request` batches and receives the backend's
`StepResult` for each (`search.astar`, Protocol). `Multiplexer` makes, per `step`, at most
one teleport call and one actions call for every pending request; the A* searches among
them share one `search.graph.Graph` per tolerance, and their results are absorbed
together (`search.graph.absorb`). `drive` runs generators to completion; `search` is one
A* search on a backend.
"""

from __future__ import annotations

import time
from typing import Iterable, Sequence

import numpy as np

from emu_mjx.sim import RestState, StepResult, padded_batch
from search.astar import ABSORBED, Gen, Request, SearchConfig, SearchRequest, SearchResult, astar
from search.graph import Graph, absorb

__all__ = ["Multiplexer", "drive", "search"]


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
    all of them in a round are absorbed together (`absorb`), each search as it would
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
        self.graphs: dict[tuple[float, float], Graph] = {}  # the searches' shared graphs, by tolerances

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
        if isinstance(req, SearchRequest):  # a new search: into the shared graph
            g = req.search.graph
            if (g.tol, g.htol) not in self.graphs:
                self.graphs[g.tol, g.htol] = Graph(4096, g.tol, g.htol)
            req.search.move_to(self.graphs[g.tol, g.htol])
        self.pending[name] = (gen, req)

    def __len__(self) -> int:
        return len(self.pending)

    def _ours(self, req: Request) -> bool:
        """Whether req is a search's pending request in one of our graphs."""
        return isinstance(req, SearchRequest) and req.search.pending is req and \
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
                absorb(ss, rr)
            for (name, gen, _), res, o in zip(group, results, ours):
                self._advance(name, gen, ABSORBED if o else res)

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
