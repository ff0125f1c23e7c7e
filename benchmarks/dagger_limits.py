"""What limits the DAgger tree: the learner, the features or the labels (issue 13).

    .venv/bin/python benchmarks/dagger_limits.py out/dagger400 --iterations 2 --relabel 200

On a finished DAgger run (``emu pipeline --dagger N``), for one extractor:

* **Learner.** Every learner of `cloning.learn.learners` fitted to the plain demonstrations
  and to the aggregated set the shipped iteration was trained on (the demonstrations'
  footprint rows plus the iterations' labelled rows, as `cloning.app.dagger` aggregates
  them): training accuracy and 5-fold accuracy, folds grouped by terrain (consecutive
  states of one episode never straddle a fold). If every learner tops out at the same
  held-out accuracy, a better learner is not what is missing.
* **Labels.** A random sample of the DAgger states is labelled again by the same
  instructor with other search keys (other frozen stochasticity inside the search, the
  same budget and goal line): how often its first action agrees with the stored label
  is a ceiling on how well any controller can imitate it state by state. Also the share
  of states without a label (no path within the budget) and the labels' VIPER weights
  where they disagree (how much the choice mattered there).

Prints one table per part and a line "JSON {...}". Native backend for the relabelling.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

LEARNERS = ("j48", "cart", "knn", "adaboost")  # svm: Platt scaling refuses folds with a one-example class


def _tables(run_dir: str, extractor: str, iterations: int):
    """(demonstration rows in the footprint, aggregated rows, the iterations) as the run trained."""
    from cloning.app.config import PipelineConfig
    from cloning.app.dagger import aggregate_iterations, load_iteration
    from cloning.learn.dataset import filter_footprint, read_dataset

    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = PipelineConfig.from_dict(json.load(f)["pipeline"])
    base = read_dataset(os.path.join(run_dir, "dataset.parquet"))
    if cfg.footprint is not None:
        base = filter_footprint(base, *cfg.footprint)
    its = [load_iteration(os.path.join(run_dir, "dagger", extractor, f"iter-{i:02d}.parquet"))
           for i in range(1, iterations + 1)]
    table, _ = aggregate_iterations(base, its, dataclasses.replace(cfg.dagger, weighting="none"))
    return cfg, base, table, its


def grouped_folds(groups: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """(n,) fold of each row: whole groups (terrains) assigned to k folds at random."""
    uniq = np.unique(groups)
    fold_of = dict(zip(uniq, np.random.default_rng(seed).permutation(len(uniq)) % k))
    return np.array([fold_of[g] for g in groups])


def learner_rows(table, extractor: str, name: str, folds: int) -> list[dict]:
    from cloning.learn.dataset import examples
    from cloning.learn.learners import fit_learner

    X, y, _ = examples(table, extractor)
    fold = grouped_folds(table.column("terrain_seed").to_numpy(), folds)
    counts = np.bincount(y, minlength=8)
    rows = [{"data": name, "learner": "majority class", "examples": int(len(y)),
             "train_acc": round(float(counts.max() / len(y)), 3), "cv_acc": round(float(counts.max() / len(y)), 3),
             "leaves": 1, "seconds": 0.0}]
    for kind in LEARNERS:
        t0 = time.perf_counter()
        full = fit_learner(kind, X, y, seed=0)
        train = float(np.mean(full.predict(X) == y))
        hits = 0
        for f in range(folds):
            m = fit_learner(kind, X[fold != f], y[fold != f], seed=0)
            hits += int(np.sum(m.predict(X[fold == f]) == y[fold == f]))
        leaves = int(np.sum(full.tree.is_leaf)) if getattr(full, "tree", None) is not None else None
        rows.append({"data": name, "learner": kind, "examples": int(len(y)), "train_acc": round(train, 3),
                     "cv_acc": round(hits / len(y), 3), "leaves": leaves,
                     "seconds": round(time.perf_counter() - t0, 1)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def relabel(cfg, its, n: int, seed: int) -> dict:
    """Label agreement of ``n`` random labelled DAgger states with fresh search keys."""
    from cloning.app.dagger import DaggerConfig, dagger_specs
    from emu_mjx import build_terrain, make_backend
    from emu_mjx.sim import RestState
    from search.labels import label_keys, label_states

    tid = np.concatenate([it.terrain_id for it in its])
    cyc = np.concatenate([it.cycle for it in its])
    qpos, qvel = np.concatenate([it.qpos for it in its]), np.concatenate([it.qvel for it in its])
    pose = np.concatenate([it.pose for it in its])
    action = np.concatenate([it.labels.action for it in its])
    weight = np.concatenate([it.labels.weight for it in its])
    ok = np.flatnonzero(action >= 0)
    pick = np.sort(np.random.default_rng(seed).choice(ok, size=min(n, len(ok)), replace=False))
    dc = cfg.dagger
    specs = dagger_specs(cfg.train_terrains, cfg.train_seed, DaggerConfig(iterations=dc.iterations,
                                                                           terrains=dc.terrains))
    used = np.unique(tid[pick])
    terrains = [build_terrain(specs[int(t) - cfg.train_terrains]) for t in used]
    backend = make_backend("native", terrains)
    index = np.searchsorted(used, tid[pick])
    search = cfg.search  # the demonstrations' search, as DAgger labels with
    t0 = time.perf_counter()
    lab = label_states(backend, index, RestState(qpos[pick], qvel[pick]), pose[pick],
                       label_keys(seed, tid[pick], cyc[pick]), search, pool=16, progress=True)
    secs = time.perf_counter() - t0
    both = lab.action >= 0
    agree = both & (lab.action == action[pick])
    return {"states": int(len(pick)), "relabelled": int(both.sum()), "agree": int(agree.sum()),
            "agreement": round(float(agree.sum() / max(both.sum(), 1)), 3),
            "no_path_share_all": round(float(np.mean(action < 0)), 3),
            "weight_median_agree": float(np.median(weight[pick][agree])) if agree.any() else None,
            "weight_median_disagree": float(np.median(weight[pick][both & ~agree])) if (both & ~agree).any() else None,
            "seconds": round(secs, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", help="a finished pipeline run with DAgger iterations")
    ap.add_argument("--extractor", default="planes_deviations")
    ap.add_argument("--iterations", type=int, default=2, help="the shipped iteration (its rows: iterations 1..N)")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--relabel", type=int, default=200, help="DAgger states labelled again (0: skip)")
    ap.add_argument("--seed", type=int, default=4242, help="seed of the sample and of the new search keys")
    args = ap.parse_args(argv)
    for need in ("config.json", "dataset.parquet", os.path.join("dagger", args.extractor)):
        if not os.path.exists(os.path.join(args.run_dir, need)):
            ap.error(f"run_dir: {args.run_dir!r} has no {need}: expected a finished run with DAgger iterations")
    cfg, base, table, its = _tables(args.run_dir, args.extractor, args.iterations)
    rows = learner_rows(base, args.extractor, "demonstrations", args.folds)
    rows += learner_rows(table, args.extractor, f"aggregated (DAgger {args.iterations})", args.folds)
    print("| data | learner | examples | training accuracy | 5-fold accuracy (by terrain) | leaves |")
    print("|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['data']} | {r['learner']} | {r['examples']:,} | {r['train_acc']:.3f} | {r['cv_acc']:.3f} | "
              f"{r['leaves'] if r['leaves'] is not None else '-'} |")
    lab = relabel(cfg, its, args.relabel, args.seed) if args.relabel else None
    if lab:
        print(f"labels again with other keys: {lab['agree']}/{lab['relabelled']} agree ({lab['agreement']:.1%}); "
              f"{lab['no_path_share_all']:.1%} of all DAgger states have no label; {lab['seconds']} s")
    print("JSON " + json.dumps({"benchmark": "dagger_limits", "run_dir": args.run_dir, "extractor": args.extractor,
                                "learners": rows, "labels": lab}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
