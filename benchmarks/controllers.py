"""Per-decision time of every controller `emu compare` runs, on ONE CPU core.

Builds the controllers of ``emu compare`` from a pipeline run folder (baselines, the run's
exported J48 packages, the other learners trained on its examples, the MLP, the A*
controller on its map and the A* oracle), pins the process to one core with
single-threaded BLAS before anything starts a thread, and times ``act`` for one robot on
the observations of an Always Forward drive over held-out terrain 0
(`cloning.app.compare.decision_times`; the planners on the first 3 of them).

    .venv/bin/python benchmarks/controllers.py --run out/cpu400_500 [--cycles 20] [--learners cart,svm,knn,adaboost,mlp]

Prints a table and one JSON line (``{"benchmark": "controllers", ...}``).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402
from _device import cpu_name  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv=None):
    from cloning.app import compare
    from emu_mjx import build_terrain, make_backend, random_sequence_specs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--learners", default="cart,svm,knn,adaboost,mlp")
    ap.add_argument("--extractors", default="planes_deviations")
    ap.add_argument("--no-planners", action="store_true", help="leave out the map A* and the oracle")
    args = ap.parse_args(argv)
    plan = 0 if args.no_planners else 1
    cfg = compare.CompareConfig(run_dir=os.path.abspath(args.run), out_dir="/tmp", episodes=1,
                                learners=tuple(args.learners.split(",")), extractors=tuple(args.extractors.split(",")),
                                map_astar_episodes=plan, oracle_episodes=plan, timing_cycles=args.cycles)
    pcfg, table = compare._read_run(cfg.run_dir)
    terrains = [build_terrain(s) for s in random_sequence_specs(1, pcfg.eval_seed)]
    entries = compare._controllers(cfg, pcfg, table, make_backend("native", terrains, nthread=1))
    timing = compare._timing(entries, terrains, pcfg, args.cycles)
    print(f"device: CPU {cpu_name()}, one core; numpy {np.__version__}; run {args.run}")
    print(f"{'controller':<62}{'p50 ms':>10}{'p90 ms':>10}{'n':>5}")
    for name, t in timing.items():
        print(f"{name:<62}{t['p50_ms']:>10.2f}{t['p90_ms']:>10.2f}{t['n']:>5}")
    print("JSON " + json.dumps({"benchmark": "controllers", "device": cpu_name(), "one_core": True, "run": args.run,
                                "results": timing}))


if __name__ == "__main__":
    main()
