"""Per-decision time of every controller `emu compare` runs, on ONE CPU core.

Builds the controllers of ``emu compare`` from a pipeline run folder (baselines, the run's
exported J48 packages, the other learners trained on its examples, the MLP, the A*
controller on its map and the A* oracle), pins the process to one core with
single-threaded BLAS before anything starts a thread, and times ``act`` for one robot on
the observations of an Always Forward drive over held-out terrain 0
(`cloning.app.compare.decision_times`; the planners on the first 3 of them).

    .venv/bin/python benchmarks/controllers.py --run out/cpu400_500 [--cycles 20] [--learners cart,svm,knn,adaboost,mlp]

Prints a table and one JSON line (``{"benchmark": "controllers", ...}``).

The map A* planning on MJX (a GPU's figure; `cloning.evaluate.MapAStar` with
``backend="mjx"``) is a section of its own, and the process is then NOT pinned (the
option is read from the command line before anything is imported):

    .venv/bin/python benchmarks/controllers.py --run out/cpu400_500 --map-astar-backend mjx [--map-astar-chunk 128]

times only that controller, on the same observations and decisions as the native row,
after one untimed first decision whose wall time (the compile) is printed apart; every
backend call is one chunk of ``--map-astar-chunk`` rollouts (default 128 = 16 nodes x 8
actions, one search batch), so one program is compiled. ``--map-astar-ladder 0.4:6``
shrinks the search (a quick check on a CPU; not the controller's figure).
"""

from __future__ import annotations

import argparse
import os
import sys


def _mjx_section(argv) -> bool:
    """Whether the command line asks for the map A* on MJX (then nothing is pinned)."""
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--map-astar-backend", default="native")
    return ap.parse_known_args(argv)[0].map_astar_backend == "mjx"


if not _mjx_section(sys.argv[1:]):
    for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_v, "1")
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _device import cpu_name, gpu_name  # noqa: E402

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
    ap.add_argument("--map-astar-backend", choices=("native", "mjx"), default="native",
                    help="mjx: time only the map A* planning on MJX, unpinned (module docstring)")
    ap.add_argument("--map-astar-chunk", type=int, default=128, help="mjx: rollouts per backend call")
    ap.add_argument("--map-astar-ladder", default=None,
                    help="mjx: the search ladder as DIST:BUDGET,... (default: the oracle's, 1.0:150,0.4:50)")
    args = ap.parse_args(argv)
    if args.map_astar_backend == "mjx":
        return _map_astar_mjx(args)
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


def _map_astar_mjx(args):
    """The map A*'s per-decision time planning on MJX (module docstring); prints a row and a JSON line."""
    import dataclasses

    import jax

    from cloning.app import compare
    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.harness import EpisodeConfig, run_episodes
    from cloning.evaluate.map_astar import MapAStar
    from emu_mjx import build_terrain, make_backend, random_sequence_specs
    from search.oracle import OracleConfig

    pcfg, _ = compare._read_run(os.path.abspath(args.run), examples=False)
    terrains = [build_terrain(s) for s in random_sequence_specs(1, pcfg.eval_seed)]
    oracle = OracleConfig(chunk=args.map_astar_chunk)
    if args.map_astar_ladder:
        oracle = dataclasses.replace(oracle, ladder=tuple((float(d), int(b)) for d, b in
                                                          (r.split(":") for r in args.map_astar_ladder.split(","))))
    ctl = MapAStar(oracle=oracle, backend="mjx", name="A* on its map (flat unknown), MJX")
    n = compare.PLANNER_TIMING_CYCLES
    rec = compare._Recorder()  # the native row's observations: an Always Forward drive over terrain 0
    run_episodes(rec, make_backend("native", terrains[:1]), [0], EpisodeConfig(step_budget=max(args.cycles, n),
                                                                               seed=pcfg.eval_seed),
                 sense=make_sensor(terrains[:1], cell=pcfg.sensor_cell, seed=pcfg.eval_seed))
    obs = rec.observations[:n]
    t0 = time.perf_counter()
    ctl.act(ctl.reset(1), obs[0])
    first_s = time.perf_counter() - t0
    t = compare.decision_times(ctl, obs)
    device = gpu_name() or f"CPU {cpu_name()}"
    cores = len(os.sched_getaffinity(0))
    print(f"device: {device} (JAX {jax.__version__}, {jax.devices()[0].platform}), {cores} CPU cores; run {args.run}")
    print(f"search: ladder {list(oracle.ladder)}, {oracle.chunk} rollouts per backend call; "
          f"first decision (compile) {first_s:.1f} s")
    print(f"{'controller':<62}{'p50 ms':>10}{'p90 ms':>10}{'n':>5}")
    print(f"{ctl.name:<62}{t['p50_ms']:>10.2f}{t['p90_ms']:>10.2f}{t['n']:>5}")
    print("JSON " + json.dumps({"benchmark": "controllers", "section": "map_astar_mjx", "device": device,
                                "cpu_cores": cores, "run": args.run, "search": oracle.to_dict(),
                                "first_decision_s": first_s, "results": {ctl.name: t}}))


if __name__ == "__main__":
    main()
