"""Where a cloned controller ends stuck, what would the instructor have done? (issue 21)

Drives an exported package of a pipeline run (default: its Planes and Deviations tree
with the Robot Stuck rule) over the run's first N held-out episodes (the pipeline's own
terrains, keys and sensor noise), keeps every cycle's rest state, and hands each stuck
episode's final state to the autonomous instructor (`search.labels.label_states`: the
demonstrations' 1 m weighted A*, as a DAgger label). It prints:

- how many of those searches find a way on ("found"), and how many do not
  ("budget": the node budget is spent; "exhausted": no action sequence gets on);
- the instructor's first action there, and the length of its path to the line 1 m ahead;
- whether that first action was among the actions the controller (with its rule) tried
  in the stuck window, i.e. whether a different single choice inside the window could
  have freed the robot where the rule did not.

    .venv/bin/python benchmarks/stuck_escapes.py --run out/cpu400_500 [--package models/planes_deviations-stuck] [--episodes 200]

Native backend, this machine's CPU. Prints a table and one JSON line (prefix "JSON "; with
no stuck episode, only the drive's fields).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

import numpy as np
from _device import cpu_name

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo's cloning/, not cloning.py here


def stuck_final_states(res, window: int):
    """(episode ids (S,), final cycle (S,), actions tried in the last `window` cycles (S sets))
    of the stuck episodes of `res` (`EpisodeResults` with states)."""
    ids = np.flatnonzero(res.outcome == "stuck")
    cycles = res.steps[ids]
    tried = [set(res.actions[i, max(0, c - window):c].tolist()) for i, c in zip(ids, cycles)]
    return ids, cycles, tried


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a pipeline run folder (config.json, models/)")
    ap.add_argument("--package", default="models/planes_deviations-stuck", help="package folder, relative to --run")
    ap.add_argument("--episodes", type=int, default=200, help="the run's first N held-out episodes")
    ap.add_argument("--pool", type=int, default=16, help="instructor searches in flight at once")
    ap.add_argument("--step-budget", type=int, default=None, help="cycles per episode (default: the run's)")
    args = ap.parse_args(argv)
    for flag, value in (("--episodes", args.episodes), ("--pool", args.pool), ("--step-budget", args.step_budget)):
        if value is not None and value < 1:
            ap.error(f"{flag}: expected >= 1, got {value}")
    from cloning.app import compare

    try:
        pcfg, _ = compare.read_run(args.run, examples=False)
    except ValueError as e:
        ap.error(str(e))
    if not os.path.isdir(os.path.join(args.run, args.package)):
        ap.error(f"--package {os.path.join(args.run, args.package)!r}: no such folder")
    return args, pcfg


def main(argv=None):
    from cloning.evaluate.cloned import ClonedController, make_sensor
    from cloning.evaluate.harness import EpisodeConfig, run_episodes
    from emu_mjx import build_terrain, make_backend, random_sequence_specs

    args, pcfg = _args(argv)
    pkg = os.path.join(args.run, args.package)
    terrains = [build_terrain(s) for s in random_sequence_specs(args.episodes, pcfg.eval_seed)]
    backend = make_backend("native", terrains)
    ec = EpisodeConfig(step_budget=args.step_budget or pcfg.step_budget, seed=pcfg.eval_seed)
    t0 = time.perf_counter()
    res = run_episodes(ClonedController(pkg, os.path.basename(pkg)), backend, np.arange(args.episodes), ec,
                       sense=make_sensor(terrains, cell=pcfg.dataset.sensor_cell, seed=pcfg.eval_seed), progress=True,
                       record_states=True)
    drive_s = time.perf_counter() - t0
    ids, cycles, tried = stuck_final_states(res, ec.stuck_window)
    print(f"{res.successes}/{res.n} reached the goal, {len(ids)} stuck ({drive_s:.0f} s)", flush=True)
    out = {"benchmark": "stuck_escapes", "device": cpu_name(), "run": args.run, "package": args.package,
           "episodes": res.n, "step_budget": ec.step_budget, "successes": res.successes, "stuck": len(ids),
           "drive_s": round(drive_s, 1)}
    if len(ids):
        out.update(_escapes(args, pcfg, backend, res, ids, cycles, tried))
    print("JSON " + json.dumps(out))
    return 0


def _escapes(args, pcfg, backend, res, ids, cycles, tried) -> dict:
    """The instructor from each stuck episode's final state: printed, and the JSON fields."""
    from emu_mjx import ACTION_NAMES
    from emu_mjx.sim import RestState
    from search.labels import label_keys, label_states

    states = RestState(res.qpos[ids, cycles], res.qvel[ids, cycles])
    poses = res.poses[ids, cycles]
    t0 = time.perf_counter()
    lab = label_states(backend, ids, states, poses, label_keys(pcfg.eval_seed, ids, cycles),
                       pcfg.search, pool=args.pool, progress=True)
    label_s = time.perf_counter() - t0
    status = collections.Counter(lab.status.tolist())
    found = lab.action >= 0
    first = collections.Counter(ACTION_NAMES[a] for a in lab.action[found])
    in_window = int(sum(a in t for a, t in zip(lab.action[found], np.array(tried, dtype=object)[found])))
    print(f"\ndevice: CPU {cpu_name()}; run {args.run}; package {args.package}; {len(ids)} stuck of {res.n} episodes")
    print(f"robot x where stuck (m): median {np.median(poses[:, 0]):.2f}, quartiles "
          f"{np.percentile(poses[:, 0], 25):.2f} - {np.percentile(poses[:, 0], 75):.2f}")
    print(f"instructor from the stuck state: {dict(status)}")
    print(f"{'first action of its path':<28}{'n':>5}")
    for name, n in first.most_common():
        print(f"{name:<28}{n:>5}")
    if found.any():
        print(f"path length to 1 m ahead (actions): median {np.median(lab.cost[found]):.0f}, "
              f"max {lab.cost[found].max()}")
        print(f"first action among those tried in the stuck window: {in_window} of {int(found.sum())}")
    return {"status": dict(status), "first_action": dict(first),
            "path_cost_median": float(np.median(lab.cost[found])) if found.any() else None,
            "first_action_tried_in_window": in_window, "label_s": round(label_s, 1)}


if __name__ == "__main__":
    raise SystemExit(main())
