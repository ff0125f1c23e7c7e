"""DAgger labelling speed: instructor labels per second, and the wall time of one iteration.

One DAgger iteration (`cloning.app.dagger.collect_iteration`, beta = 0): an exported
controller drives one episode on each of --terrains fresh training-family sequences,
every visited rest state is labelled by the instructor (one 1 m weighted A* search per
state, all through one multiplexer pool) and the rows are replayed. Timed: the whole
iteration, then the labelling alone again on the same states (labels per second,
rollouts per second, the share of states without a path). MJX runs after a warm-up
iteration that compiles it, on as many terrains as the timed one by default
(--warmup-terrains): MJX compiles per number of terrains, so a warm-up on fewer terrains
leaves the timed iteration to compile its own programs.

    python benchmarks/dagger.py --package out/cpu400_500/models/planes_deviations-stuck
    python benchmarks/dagger.py --package PKG --backend mjx --terrains 100 --pool 1024

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np
from _device import cpu_name, gpu_name  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _iteration(args, out: str, terrains: int):
    from cloning.app.config import PipelineConfig
    from cloning.app.dagger import DaggerConfig, collect_iteration, dagger_specs, label_search_config
    from cloning.app.run import prepare_run
    from cloning.learn.dataset import DatasetConfig
    from search import SearchConfig

    cfg = PipelineConfig(train_terrains=args.train_terrains, eval_episodes=1, select_episodes=0, backend=args.backend,
                         step_budget=args.step_budget,
                         search=SearchConfig(max_expansions=args.max_expansions,
                                             heuristic_weight=args.heuristic_weight, batch_nodes=args.batch_nodes),
                         dataset=DatasetConfig(sensor_cell=args.sensor_cell))
    run = prepare_run(cfg, out, progress=False)
    dc = DaggerConfig(iterations=1, terrains=terrains, beta=(0.0,), pool=args.pool)
    specs = dagger_specs(cfg.train_terrains, cfg.train_seed, dc)
    ids = np.arange(cfg.train_terrains, cfg.train_terrains + len(specs))
    t0 = time.perf_counter()
    it = collect_iteration(run, args.package, specs, ids, 1, dc, label_search_config(run))
    return run, specs, it, time.perf_counter() - t0


def _relabel(args, run, specs, it):
    """Labelling alone on the iteration's states: (seconds, labels, backend rollouts)."""
    from cloning.app.dagger import label_search_config
    from emu_mjx import build_terrain, make_backend
    from emu_mjx.sim import RestState
    from search.labels import label_keys, label_states

    be = make_backend(args.backend, [build_terrain(s) for s in specs])
    ep = it.terrain_id - it.terrain_id.min()
    keys = label_keys(0, it.terrain_id, it.cycle)
    t0 = time.perf_counter()
    lab = label_states(be, ep, RestState(it.qpos, it.qvel), it.pose, keys, label_search_config(run),
                       args.pool or (1024 if args.backend == "mjx" else 16))
    return time.perf_counter() - t0, lab


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--package", required=True, help="an exported controller package (the clone that drives)")
    ap.add_argument("--backend", choices=("native", "mjx"), default="native")
    ap.add_argument("--terrains", type=int, default=8, help="terrains the clone drives in the timed iteration")
    ap.add_argument("--train-terrains", type=int, default=400, help="ids of the fresh terrains start here")
    ap.add_argument("--step-budget", type=int, default=40)
    ap.add_argument("--max-expansions", type=int, default=1500)
    ap.add_argument("--heuristic-weight", type=float, default=2.0)
    ap.add_argument("--batch-nodes", type=int, default=16)
    ap.add_argument("--sensor-cell", type=float, default=0.01)
    ap.add_argument("--pool", type=int, default=None, help="label searches in flight (default: 16 native, 1024 mjx)")
    ap.add_argument("--warmup-terrains", type=int, default=None,
                    help="terrains of the MJX warm-up iteration (default: --terrains, the timed iteration's shapes)")
    args = ap.parse_args(argv)
    device = (gpu_name() or cpu_name()) if args.backend == "mjx" else cpu_name()
    with tempfile.TemporaryDirectory() as tmp:
        if args.backend == "mjx":
            t0 = time.perf_counter()
            warm = args.warmup_terrains or args.terrains
            _iteration(args, os.path.join(tmp, "warm"), warm)
            print(f"warm-up iteration ({warm} terrains, compiles MJX): {time.perf_counter() - t0:.1f} s", flush=True)
        run, specs, it, wall = _iteration(args, os.path.join(tmp, "timed"), args.terrains)
        print(f"iteration: {len(specs)} terrains, {len(it.cycle)} states, {wall:.1f} s", flush=True)
        lab_s, lab = _relabel(args, run, specs, it)
    c = lab.counts()
    row = {"backend": args.backend, "device": device, "terrains": len(specs), "states": c["states"],
           "labelled": c["labelled"], "no_path": c["budget"] + c["exhausted"], "expansions": c["expansions"],
           "iteration_s": round(wall, 1), "labelling_s": round(lab_s, 1),
           "labels_per_s": round(c["states"] / lab_s, 2), "rollouts_per_s": round(8 * c["expansions"] / lab_s, 1),
           "K": args.batch_nodes, "w": args.heuristic_weight, "max_expansions": args.max_expansions,
           "pool": args.pool or (1024 if args.backend == "mjx" else 16)}
    print("| backend | device | terrains | states | labelled | no path | iteration s | labelling s | labels/s | "
          "rollouts/s |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {row['backend']} | {device} | {row['terrains']} | {row['states']} | {row['labelled']} | {row['no_path']} | "
          f"{row['iteration_s']} | {row['labelling_s']} | {row['labels_per_s']} | {row['rollouts_per_s']} |")
    print("JSON " + json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
