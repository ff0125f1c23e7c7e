"""Node expansions per second and wall time per 1 m A* search, vs the paper's ~1 node/s.

Each measured search is the first 1 m run of the autonomous instructor on a random
3.3 m stepfield sequence (start pose, goal line 1 m ahead). Several terrains' searches
run together through one `Multiplexer` (one backend call per round); the rate is node
expansions (8 rollouts each) over wall time; "s per 1 m" is wall time over searches (a
throughput), "latency" the time from one search's start to its end (several run at
once when the pool is > 1; --mjx-latency-terrains adds a row of searches run one at a
time). MJX runs only when JAX sees a GPU (or with --mjx-cpu), after a warm-up that
compiles it. "own ms/exp" is the search's own overhead per node expansion: the loop's
wall time minus the wall time inside the backend's calls, over expansions ("cpu ms/exp":
the same in the main thread's CPU time, less disturbed by other jobs on the machine).

    python benchmarks/search.py                       # native on this CPU (+ MJX on a GPU)
    python benchmarks/search.py --terrains 64 --mjx-pool 64 --mjx-batch-nodes 64

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
from _device import cpu_name, gpu_name  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

PAPER_NODES_PER_S = 1.0  # paper II-C: "each node expansion requiring around a second"


class _TimedBackend:
    """A backend proxy that adds up the wall time (s) and the calling thread's CPU time
    (s) spent inside `teleport` and `run_actions`; everything else is the backend's own.
    The search's own overhead is the loop's time minus these (benchmark only: the
    library's hot path carries no timers)."""

    def __init__(self, backend):
        self._backend = backend
        self.wall_s = 0.0
        self.thread_s = 0.0

    def __getattr__(self, name):
        return getattr(self._backend, name)

    def _timed(self, fn, *args):
        w, c = time.perf_counter(), time.thread_time()
        try:
            return fn(*args)
        finally:
            self.wall_s += time.perf_counter() - w
            self.thread_s += time.thread_time() - c

    def teleport(self, *args):
        return self._timed(self._backend.teleport, *args)

    def run_actions(self, *args):
        return self._timed(self._backend.run_actions, *args)


def bench(backend_name: str, n_terrains: int, seed: int, pool: int, batch_nodes: int, warmup: bool,
          weight: float = 1.0, max_expansions: int | None = None) -> dict:
    import emu_mjx
    from emu_mjx import build_terrain, random_sequence_specs
    from search.astar import SearchConfig, astar
    from search.instructor import fold_key, instructor_key
    from search.multiplexer import Multiplexer

    terrains = [build_terrain(s) for s in random_sequence_specs(n_terrains, seed)]
    be = emu_mjx.make_backend(backend_name, terrains)
    cfg = SearchConfig(batch_nodes=batch_nodes, heuristic_weight=weight,
                       **({} if max_expansions is None else {"max_expansions": max_expansions}))
    keys = np.stack([fold_key(instructor_key(seed, k), 0) for k in range(n_terrains)])
    t0 = time.perf_counter()
    start = be.teleport(np.arange(n_terrains), np.array([t.start for t in terrains]), keys)
    compile_s = time.perf_counter() - t0

    timed = _TimedBackend(be)

    def one_round(n):
        mux = Multiplexer(timed, pad=backend_name == "mjx")
        ks = list(range(n))
        queue = list(ks)
        timed.wall_s = timed.thread_s = 0.0
        t, c = time.perf_counter(), time.thread_time()
        began, took = {}, {}
        while queue or len(mux):
            while queue and len(mux) < pool:
                k = queue.pop(0)
                x0, x1, _, _ = terrains[k].extent
                began[k] = time.perf_counter()
                mux.add(k, astar(k, start.state[[k]], start.pose[k, 0] + 1.0, fold_key(keys[k], 1), cfg, (x0, x1)))
            mux.step()
            now = time.perf_counter()
            for k in mux.finished:
                took.setdefault(k, now - began[k])
        wall, cpu = time.perf_counter() - t, time.thread_time() - c
        own = {"wall_s": wall - timed.wall_s, "thread_cpu_s": cpu - timed.thread_s}
        return wall, [mux.finished[k] for k in ks], mux.backend_calls, [took[k] for k in ks], own

    if warmup:
        one_round(min(2, n_terrains))
    wall, res, calls, took, own = one_round(n_terrains)
    exp = sum(r.stats.expansions for r in res)
    rollouts = sum(r.stats.rollouts for r in res)
    per = [r.stats.expansions for r in res]
    costs = [r.cost for r in res if r.found]
    return {"backend": backend_name, "terrains": n_terrains, "pool": pool, "batch_nodes": batch_nodes,
            "heuristic_weight": weight, "path_actions_mean": round(float(np.mean(costs)), 2) if costs else None,
            "found": sum(r.found for r in res), "expansions": exp, "rollouts": rollouts, "calls": calls,
            "wall_s": round(wall, 3), "expansions_per_s": round(exp / wall, 1),
            "rollouts_per_s": round(rollouts / wall, 1), "s_per_1m_search": round(wall / n_terrains, 3),
            "expansions_per_search_median": float(np.median(per)), "first_call_s": round(compile_s, 2),
            "search_latency_s": {q: round(float(np.percentile(took, q)), 3) for q in (50, 90, 100)},
            "speedup_vs_paper": round(exp / wall / PAPER_NODES_PER_S, 1),
            "backend_wall_s": round(wall - own["wall_s"], 3), "search_own_s": round(own["wall_s"], 3),
            "search_ms_per_expansion": round(1e3 * own["wall_s"] / max(exp, 1), 4),
            "search_cpu_ms_per_expansion": round(1e3 * own["thread_cpu_s"] / max(exp, 1), 4)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--terrains", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pool", type=int, default=4)
    p.add_argument("--batch-nodes", type=int, default=16)
    p.add_argument("--mjx-terrains", type=int, default=64)
    p.add_argument("--mjx-pool", type=int, default=64)
    p.add_argument("--mjx-batch-nodes", type=int, default=32)
    p.add_argument("--no-native", action="store_true")
    p.add_argument("--weights", default="1", help="comma list of heuristic weights w (1 = optimal A*)")
    p.add_argument("--max-expansions", type=int, default=None,
                   help="node budget of each search (default: SearchConfig's)")
    p.add_argument("--mjx-latency-batch-nodes", type=int, default=64, help="K of the one-at-a-time searches")
    p.add_argument("--mjx-latency-terrains", type=int, default=0,
                   help="also run this many MJX searches one at a time (pool 1): the latency of one 1 m search")
    p.add_argument("--mjx-cpu", action="store_true",
                   help="run the MJX rows on the CPU too when JAX sees no GPU (slow: a check, not a figure)")
    a = p.parse_args(argv)
    rows = []

    def add(row):  # printed at once, so a run cut short still reports its finished rows
        rows.append(row)
        print("row " + json.dumps(row), flush=True)

    weights = [float(w) for w in a.weights.split(",") if w]
    gpu = gpu_name()
    for w in weights:
        if not a.no_native:
            add(bench("native", a.terrains, a.seed, a.pool, a.batch_nodes, warmup=True, weight=w,
                      max_expansions=a.max_expansions))
        if gpu or a.mjx_cpu:
            add(bench("mjx", a.mjx_terrains, a.seed, a.mjx_pool, a.mjx_batch_nodes, warmup=True, weight=w,
                      max_expansions=a.max_expansions))
            if a.mjx_latency_terrains:
                add(bench("mjx", a.mjx_latency_terrains, a.seed, 1, a.mjx_latency_batch_nodes, warmup=True,
                          weight=w, max_expansions=a.max_expansions))
    device = {"cpu": cpu_name(), "cores": os.cpu_count(), "gpu": gpu}
    print(f"device: {device}")
    hdr = f"{'backend':8} {'w':>4} {'searches':>8} {'K':>4} {'pool':>5} {'expansions/s':>13} {'rollouts/s':>11} " \
          f"{'s per 1 m':>10} {'latency p50/p90':>16} {'median exp':>10} {'x paper':>8} {'own ms/exp':>10} {'cpu ms/exp':>10}"
    print(hdr)
    print(f"{'paper':8} {'':>4} {'':>8} {'':>4} {'':>5} {PAPER_NODES_PER_S:13.1f} {8 * PAPER_NODES_PER_S:11.1f} {'':>10} "
          f"{'':>16} {'':>10} {1.0:8.1f} {'':>10} {'':>10}")
    for r in rows:
        print(f"{r['backend']:8} {r['heuristic_weight']:4.2g} {r['terrains']:8d} {r['batch_nodes']:4d} {r['pool']:5d} {r['expansions_per_s']:13.1f} "
              f"{r['rollouts_per_s']:11.1f} {r['s_per_1m_search']:10.2f} "
              f"{r['search_latency_s'][50]:7.2f}/{r['search_latency_s'][90]:<8.2f} {r['expansions_per_search_median']:10.0f} "
              f"{r['speedup_vs_paper']:8.1f} {r['search_ms_per_expansion']:10.3f} {r['search_cpu_ms_per_expansion']:10.3f}"
              f"  path {r['path_actions_mean']} actions")
    print("JSON " + json.dumps({"device": device, "paper_nodes_per_s": PAPER_NODES_PER_S, "results": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
