"""DAgger labels from the map A* against the ground-truth instructor's (issue 38, item 1).

    .venv/bin/python benchmarks/dagger_map_labels.py --instructor out/dl-instructor --map out/dl-map

Two finished DAgger runs of the same settings and seeds, one with ``--dagger-labeller
instructor`` (the default) and one with ``--dagger-labeller map_astar``. For iteration 1 of
each extractor (the same plain clone drove both; with the beta mixture the episodes part
where the executed labels differ) the states of each run are labelled the other way:

* the instructor run's states by the map A* fed the frames the clone saw there
  (`cloning.app.map_labels.label_episodes`, the labeller of the map run);
* the map run's states by the instructor (`search.labels.label_states`, the same keys as
  DAgger's: `label_keys(seed, terrain id, cycle)`).

Agreement: of the states both labellers labelled, the share with the same action. Also each
iteration's states and labelled states as stored. Prints a table and a line "JSON {...}".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import types

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _iteration(run_dir: str, extractor: str, i: int):
    from cloning.app.dagger import load_iteration

    return load_iteration(os.path.join(run_dir, "dagger", extractor, f"iter-{i:02d}.parquet"))


def _terrains(cfg, i: int):
    """(terrains, ids (M,)) of DAgger iteration i."""
    from cloning.app.dagger import dagger_specs
    from emu_mjx import build_terrain

    dc = cfg.dagger
    lo = (i - 1) * dc.terrains
    specs = dagger_specs(cfg.train_terrains, cfg.train_seed, dc)[lo:lo + dc.terrains]
    return [build_terrain(s) for s in specs], np.arange(cfg.train_terrains + lo, cfg.train_terrains + lo + len(specs))


def map_labels_of(cfg, it, i: int):
    """The map A*'s labels of iteration i's stored states (`it`), as the map labeller makes them."""
    from cloning.app.map_labels import label_episodes, map_planner
    from cloning.evaluate.cloned import make_sensor
    from cloning.learn.dataset import frame_rng

    terrains, ids = _terrains(cfg, i)
    seed = cfg.dagger.seed * 1000 + i
    dcfg = cfg.dataset_config()
    ep = (it.terrain_id - ids[0]).astype(np.int64)
    steps = np.bincount(ep, minlength=len(ids))
    qpos, poses = np.full((len(ids), steps.max(), 11), np.nan), np.full((len(ids), steps.max(), 3), np.nan)
    qpos[ep, it.cycle], poses[ep, it.cycle] = it.qpos, it.pose
    res = types.SimpleNamespace(steps=steps, qpos=qpos, poses=poses)
    sense = make_sensor(terrains, cell=cfg.dataset.sensor_cell, rng=lambda b, t: frame_rng(dcfg.seed, ids[b], seed, t))
    corridors = np.array([[t.corridor.y_min, t.corridor.y_max] for t in terrains])
    return label_episodes(map_planner(dcfg, seed), sense, res, ep, it.cycle, corridors, progress=True)


def instructor_labels_of(cfg, it, i: int):
    """The instructor's labels of iteration i's stored states, with DAgger's keys and search."""
    from emu_mjx import make_backend
    from emu_mjx.sim import RestState
    from search.labels import label_keys, label_states

    terrains, ids = _terrains(cfg, i)
    ep = (it.terrain_id - ids[0]).astype(np.int64)
    keys = label_keys(cfg.dagger.seed * 1000 + i, it.terrain_id, it.cycle)
    return label_states(make_backend("native", terrains), ep, RestState(it.qpos, it.qvel), it.pose, keys,
                        cfg.instructor_config().search, pool=16, progress=True)


def agreement(a, b) -> dict:
    """Of the states both `Labels` labelled: how many, and the share with the same action."""
    both = (a.action >= 0) & (b.action >= 0)
    same = both & (a.action == b.action)
    return {"states": int(len(a.action)), "both_labelled": int(both.sum()), "agree": int(same.sum()),
            "agreement": round(float(same.sum() / max(both.sum(), 1)), 3),
            "forward_share_a": round(float(np.mean(a.action[both] == 1)), 3) if both.any() else None,
            "forward_share_b": round(float(np.mean(b.action[both] == 1)), 3) if both.any() else None}


def main(argv=None) -> int:
    from cloning.app.config import load_run_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instructor", required=True, metavar="DIR", help="the run with --dagger-labeller instructor")
    ap.add_argument("--map", metavar="DIR", help="the run with --dagger-labeller map_astar (default: none, "
                    "only the instructor run's states are labelled the other way)")
    ap.add_argument("--extractors", default="planes_deviations,block_patterns")
    args = ap.parse_args(argv)
    cfg_i = load_run_config(args.instructor)
    cfg_m = load_run_config(args.map) if args.map else dataclasses.replace(
        cfg_i, dagger=dataclasses.replace(cfg_i.dagger, labeller="map_astar"))
    if (cfg_i.dagger.labeller, cfg_m.dagger.labeller) != ("instructor", "map_astar"):
        raise SystemExit("--instructor / --map: expected runs with the labellers instructor and map_astar")
    runs = (("instructor", args.instructor, cfg_i),) + ((("map_astar", args.map, cfg_m),) if args.map else ())
    out = {}
    for ex in args.extractors.split(","):
        row = {"iterations": {}}
        for name, run_dir, cfg in runs:
            row["iterations"][name] = [{k: v for k, v in _iteration(run_dir, ex, i).summary().items()
                                        if k in ("states", "labelled", "budget", "exhausted", "rows")}
                                       for i in range(1, cfg.dagger.iterations + 1)
                                       if os.path.exists(os.path.join(run_dir, "dagger", ex, f"iter-{i:02d}.parquet.npz"))]
        it_i = _iteration(args.instructor, ex, 1)
        t0 = time.perf_counter()
        row["instructor_states"] = {**agreement(it_i.labels, map_labels_of(cfg_m, it_i, 1)),
                                    "seconds_map_labels": round(time.perf_counter() - t0, 1)}
        print(f"{ex}: iteration 1, instructor run's states: {row['instructor_states']}")
        if args.map:
            it_m = _iteration(args.map, ex, 1)
            t0 = time.perf_counter()
            row["map_states"] = {**agreement(it_m.labels, instructor_labels_of(cfg_i, it_m, 1)),
                                 "seconds_instructor_labels": round(time.perf_counter() - t0, 1)}
            print(f"{ex}: iteration 1, map run's states:        {row['map_states']}")
        out[ex] = row
        for name, its in row["iterations"].items():
            print(f"{ex}: {name}: " + "; ".join(f"iter {i + 1}: {r}" for i, r in enumerate(its)))
    print("JSON " + json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
