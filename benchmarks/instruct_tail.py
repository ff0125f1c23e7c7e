"""The instructor's tail (issue 36, part 4): a batch run with the search's batch growth off and on.

Each row runs the autonomous instructor over the same N random 3.3 m sequences (seed S)
as `emu instruct` schedules them: one `Multiplexer`, P sequences at a time, the next one
started as one finishes, MJX calls padded to at least 1,024 rollouts. Rows differ only in
`SearchConfig.batch_growth`: 0 (every search pops K nodes per backend call) or the default
(a long search pops more, `search.astar.round_nodes`). Per row: backend calls, rollouts
(padding included), wall time, and the same for the tail (from the moment all but the last
--tail share of the sequences had finished to the end); the traces' quality: sequences
solved, demonstration steps, node expansions, rounds per sequence (its 1 m searches'
backend calls; the least a sequence can take is about its steps). The paired columns
compare each sequence's trace with the first row's: how many are identical (same actions
and states), and the mean difference in steps per sequence with its 95 % interval.

    python benchmarks/instruct_tail.py                              # native, 32 sequences, pool 8, K 2, w 2
    python benchmarks/instruct_tail.py --terrains 64 --pool 64      # all in flight (as --full runs them)
    python benchmarks/instruct_tail.py --backend mjx --terrains 1024 --pool 1024   # on a GPU

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _device import cpu_name, gpu_name  # noqa: E402


def run_pool(backend, terrains, seed: int, pool: int, config) -> tuple[list, list]:
    """Drive the instructor over every terrain, `pool` at a time (`search.batch`'s order).

    Returns the Episodes (terrain order) and the log of rounds: (t_s since the start,
    backend calls so far, rollouts so far, sequences finished so far) after each round.
    """
    from search.instructor import instruct, instructor_key
    from search.multiplexer import Multiplexer

    mux = Multiplexer(backend, min_batch=1024)
    queue, log, done = list(range(len(terrains))), [], 0
    t0 = time.perf_counter()
    while queue or len(mux):
        while queue and len(mux) < pool:
            i = queue.pop(0)
            mux.add(i, instruct(i, terrains[i], instructor_key(seed, i), config))
        mux.step()
        done = len(mux.finished)
        log.append((time.perf_counter() - t0, mux.backend_calls, mux.rollouts, done))
    return [mux.finished[i] for i in range(len(terrains))], log


def tail_of(log: list, n: int, share: float) -> dict:
    """Calls, rollouts and wall s after all but ceil(share x n) sequences had finished."""
    left = max(1, math.ceil(share * n))
    i = next(k for k, r in enumerate(log) if r[3] >= n - left)
    t, c, r, _ = log[i]
    T, C, R, _ = log[-1]
    return {"sequences": left, "calls": C - c, "rollouts": R - r, "wall_s": round(T - t, 2)}


def _same(a, b) -> bool:
    return a.status == b.status and np.array_equal(a.action, b.action) and np.array_equal(a.qpos, b.qpos)


def row(name: str, demos: list, log: list, share: float, ref: list | None) -> dict:
    """One row of the table from a run's Episodes and round log (ref: the first row's)."""
    st = [d.stats for d in demos]
    rounds = np.array([s["calls"] for s in st])
    steps = np.array([d.steps for d in demos])
    runs = [len(r.actions) for d in demos for r in d.runs if r.found]
    T, C, R, _ = log[-1]
    out = {"row": name, "sequences": len(demos), "solved": sum(d.solved for d in demos),
           "steps": int(steps.sum()), "path_actions_per_1m_mean": round(float(np.mean(runs)), 3),
           "expansions": sum(s["expansions"] for s in st), "calls": C, "rollouts": R, "wall_s": round(T, 2),
           "rounds_per_sequence": {q: float(np.percentile(rounds, q)) for q in (50, 90, 100)},
           "tail": tail_of(log, len(demos), share)}
    if ref is not None:
        d = steps - np.array([r.steps for r in ref])
        half = 1.96 * float(d.std(ddof=1)) / math.sqrt(len(d)) if len(d) > 1 else float("nan")
        out.update(identical_traces=sum(_same(a, b) for a, b in zip(demos, ref)),
                   steps_diff_mean=round(float(d.mean()), 3), steps_diff_ci95=round(half, 3),
                   expansions_diff_mean=round(float(np.mean([s["expansions"] for s in st])
                                                    - np.mean([r.stats["expansions"] for r in ref])), 2))
    return out


def print_table(rows: list) -> None:
    print(f"{'row':14} {'solved':>7} {'steps':>6} {'path/1m':>7} {'exp':>6} {'calls':>6} {'rollouts':>9} {'wall s':>7} "
          f"{'rounds p50/p90/max':>19} {'tail calls':>10} {'tail s':>7} {'same':>5} {'d steps':>13}")
    for r in rows:
        q, t = r["rounds_per_sequence"], r["tail"]
        diff = f"{r['steps_diff_mean']:+.2f}+-{r['steps_diff_ci95']:.2f}" if "steps_diff_mean" in r else ""
        same = str(r.get("identical_traces", ""))
        print(f"{r['row']:14} {r['solved']:>3}/{r['sequences']:<3} {r['steps']:6d} {r['path_actions_per_1m_mean']:7.2f} "
              f"{r['expansions']:6d} {r['calls']:6d} {r['rollouts']:9d} {r['wall_s']:7.1f} "
              f"{q[50]:6.0f}/{q[90]:4.0f}/{q[100]:<6.0f} {t['calls']:10d} {t['wall_s']:7.1f} {same:>5} {diff:>13}")


def main(argv=None) -> int:
    from search.astar import SearchConfig

    default = SearchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--backend", choices=("native", "mjx"), default="native")
    p.add_argument("--terrains", type=int, default=32)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--pool", type=int, default=8)
    p.add_argument("--batch-nodes", type=int, default=2)
    p.add_argument("--heuristic-weight", type=float, default=2.0)
    p.add_argument("--growth", default=f"0,{default.batch_growth}",
                   help="comma list of batch_growth values, one row each (0: off); the first row is the reference")
    p.add_argument("--max-batch-nodes", type=int, default=default.max_batch_nodes)
    p.add_argument("--tail", type=float, default=0.1, help="the tail: the last this share of the sequences")
    a = p.parse_args(argv)

    import emu_mjx
    from emu_mjx import build_terrain, random_sequence_specs
    from search.instructor import InstructorConfig

    terrains = [build_terrain(s) for s in random_sequence_specs(a.terrains, a.seed)]
    backend = emu_mjx.make_backend(a.backend, terrains)
    base = SearchConfig(batch_nodes=a.batch_nodes, heuristic_weight=a.heuristic_weight,
                        max_batch_nodes=a.max_batch_nodes)
    run_pool(backend, terrains[:1], a.seed, 1, InstructorConfig(search=base))  # warm-up: imports, JIT, compiles
    rows, ref = [], None
    for g in [float(x) for x in a.growth.split(",") if x]:
        cfg = InstructorConfig(search=dataclasses.replace(base, batch_growth=g))
        demos, log = run_pool(backend, terrains, a.seed, a.pool, cfg)
        rows.append(row(f"growth {g:g}", demos, log, a.tail, ref))
        print("row " + json.dumps(rows[-1]), flush=True)
        ref = ref or demos
    device = {"cpu": cpu_name(), "cores": os.cpu_count(), "gpu": gpu_name() if a.backend == "mjx" else None}
    print(f"device: {device}; {a.backend}, {a.terrains} sequences of seed {a.seed}, pool {a.pool}, "
          f"K {a.batch_nodes}, w {a.heuristic_weight:g}, cap {a.max_batch_nodes}; tail = last {rows[0]['tail']['sequences']}")
    print_table(rows)
    print("JSON " + json.dumps({"device": device, "args": vars(a), "results": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
