"""Per-step accuracy of J48 on each feature extractor, folds grouped by terrain (issue 38).

    .venv/bin/python benchmarks/feature_accuracy.py out/run24

SOURCE is a pipeline run folder (its demonstrations, ``instruct/shards/*.parquet``, replayed
with the run's own dataset settings and noise seed) or a folder of demonstration trace
files (``emu instruct --out``; replayed with the defaults, ``--seed`` the noise). The
traces are replayed once (`cloning.learn.dataset.build_dataset`) with every extractor of
``--extractors`` (`DatasetConfig.extractors`), the rows filtered to the sensing footprint
the pipeline trains on (0.5-1 m), and per extractor J48 (the pipeline's learner, the
same settings) is scored by k-fold cross-validation whose folds hold whole terrains
(``terrain_seed``; `benchmarks.dagger_limits.grouped_folds`), ``--repeats`` fold
assignments: held-out per-step accuracy, against the majority-class rate (the share of
the most common action; what "always forward" scores) and against the training folds'
majority class predicted on the held-out fold; and the share of the rows whose action is
not the majority one (the turns and reverses that decide a crossing) predicted right. The paper's columns of the replayed
dataset are those of the run's own dataset (the same replay).

With ``--dataset`` the run folder's own dataset.parquet is scored as it is (no replay: a GPU
run's dataset, carried back), if it holds the extractors' columns. ``--learners`` scores other
registered learners beside J48 (e.g. ``j48,mlp``; their registry defaults).

Prints a table and a line "JSON {...}". Results: docs/results.md, "Richer features
(issue 38), small CPU size".
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

EXTRACTORS = ("planes_deviations", "block_patterns", "paper_both", "height_patch")


def replayed_dataset(source: str, extractors: tuple[str, ...], seed: int):
    """(dataset table with every extractor's columns, its `DatasetConfig`, the trace files)."""
    from cloning.learn.dataset import DatasetConfig, build_dataset

    if os.path.exists(os.path.join(source, "config.json")):
        from cloning.app.config import load_run_config

        cfg = load_run_config(source).dataset_config()
        files = sorted(glob.glob(os.path.join(source, "instruct", "shards", "*.parquet")))
    else:
        cfg = DatasetConfig(seed=seed)
        files = sorted(glob.glob(os.path.join(source, "**", "*.parquet"), recursive=True))
    if not files:
        raise SystemExit(f"feature_accuracy: SOURCE: no demonstration traces (*.parquet) under {source!r}")
    cfg = dataclasses.replace(cfg, backend="numpy", extractors=extractors)
    return build_dataset(files, cfg, progress=True), cfg, files


def run_dataset(source: str, extractors: tuple[str, ...]):
    """(a run folder's own dataset table, its `DatasetConfig`, the one file): no replay; a
    dataset without an extractor's columns is refused naming the ones it holds."""
    from cloning.app.config import load_run_config
    from cloning.learn.dataset import dataset_specs, read_dataset

    path = os.path.join(source, "dataset.parquet")
    if not os.path.exists(path):
        raise SystemExit(f"feature_accuracy: --dataset: no dataset.parquet in {source!r}")
    table = read_dataset(path)
    missing = [n for n in extractors if n not in dataset_specs(table)]
    if missing:
        raise SystemExit(f"feature_accuracy: --dataset: {path} holds {', '.join(dataset_specs(table))}, not "
                         f"{', '.join(missing)} (replay instead: leave out --dataset)")
    return table, load_run_config(source).dataset_config(), [path]


def score(table, extractor: str, folds: int, repeats: int, learner: str = "j48", **options) -> dict:
    """A learner's (default J48, the pipeline's; `options` its `fit_learner` options)
    grouped-by-terrain cross-validated per-step accuracy on one extractor."""
    from benchmarks.dagger_limits import grouped_folds
    from cloning.learn.dataset import examples
    from cloning.learn.learners import fit_learner

    X, y, spec = examples(table, extractor)
    groups = table.column("terrain_seed").to_numpy()
    counts = np.bincount(y, minlength=8)
    majority, rare = float(counts.max() / len(y)), y != counts.argmax()
    accs, fold_major, recall, t0 = [], [], [], time.perf_counter()
    for r in range(repeats):
        fold = grouped_folds(groups, folds, seed=r)
        hits = major = rare_hits = 0
        for f in range(folds):
            tr, te = fold != f, fold == f
            if not te.any():
                continue
            m = fit_learner(learner, X[tr], y[tr], seed=0, **options)
            right = m.predict(X[te]) == y[te]
            hits += int(np.sum(right))
            rare_hits += int(np.sum(right & rare[te]))
            major += int(np.sum(y[te] == np.bincount(y[tr], minlength=8).argmax()))
        accs.append(hits / len(y))
        fold_major.append(major / len(y))
        recall.append(rare_hits / max(int(rare.sum()), 1))
    full = fit_learner(learner, X, y, seed=0, **options)
    leaves = int(np.sum(full.tree.is_leaf)) if getattr(full, "tree", None) is not None else None
    acc = float(np.mean(accs))
    return {"extractor": extractor, "learner": learner, "features": int(X.shape[1]), "version": spec["version"],
            "examples": int(len(y)), "terrains": int(len(np.unique(groups))),
            "majority_rate": round(majority, 3), "fold_majority_acc": round(float(np.mean(fold_major)), 3),
            "cv_acc": round(acc, 3), "cv_acc_min": round(float(np.min(accs)), 3),
            "cv_acc_max": round(float(np.max(accs)), 3), "above_majority": round(acc - majority, 3),
            "other_actions": int(rare.sum()), "other_recall": round(float(np.mean(recall)), 3),
            "train_acc": round(float(np.mean(full.predict(X) == y)), 3), "leaves": leaves,
            "seconds": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    from cloning.core.features import EXTRACTORS as REGISTERED
    from cloning.learn.dataset import filter_footprint

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("source", help="a pipeline run folder, or a folder of demonstration trace files")
    ap.add_argument("--extractors", default=",".join(EXTRACTORS), metavar="NAME,...",
                    help=f"registered extractors to score (default: {','.join(EXTRACTORS)})")
    ap.add_argument("--folds", type=int, default=5, help="folds, each of whole terrains (default: 5)")
    ap.add_argument("--repeats", type=int, default=3, help="fold assignments averaged (default: 3)")
    ap.add_argument("--footprint", default="0.5,1.0", metavar="NEAR,FAR",
                    help="rows whose sensing footprint lies in [NEAR, FAR] m ('none': every row; default: 0.5,1.0)")
    ap.add_argument("--seed", type=int, default=0, help="sensor noise of a trace folder's replay (default: 0)")
    ap.add_argument("--dataset", action="store_true",
                    help="score the run folder's own dataset.parquet as it is (no replay; it must hold the extractors)")
    ap.add_argument("--learners", default="j48", metavar="NAME,...",
                    help="registered learners to score on each extractor (default: j48, the pipeline's)")
    args = ap.parse_args(argv)
    names = tuple(n for n in args.extractors.split(",") if n)
    bad = [n for n in names if n not in REGISTERED]
    if not names or bad:
        ap.error(f"--extractors: expected names of {', '.join(REGISTERED)}, got {args.extractors!r}")
    if args.folds < 2 or args.repeats < 1:
        ap.error("--folds: expected >= 2, --repeats: expected >= 1")
    from cloning.learn.learners import LEARNERS

    learners = tuple(n for n in args.learners.split(",") if n)
    if not learners or any(n not in LEARNERS for n in learners):
        ap.error(f"--learners: expected names of {', '.join(LEARNERS)}, got {args.learners!r}")
    t0 = time.perf_counter()
    if args.dataset:
        table, cfg, files = run_dataset(args.source, names)
    else:
        table, cfg, files = replayed_dataset(args.source, names, args.seed)
    replay_s = time.perf_counter() - t0
    if args.footprint != "none":
        near, far = (float(v) for v in args.footprint.split(","))
        table = filter_footprint(table, near, far)
    rows = [score(table, n, args.folds, args.repeats, learner) for n in names for learner in learners]
    where = "all rows" if args.footprint == "none" else f"rows with footprint in [{args.footprint}] m"
    print(f"{len(files)} trace files, {table.num_rows:,} {where}, "
          f"{rows[0]['terrains']} terrains; replay {replay_s:.1f} s")
    print(f"| extractor | learner | features | accuracy, {args.folds} folds by terrain (range of {args.repeats}) | "
          "majority rate | above majority | training folds' majority | other actions recalled | leaves (all rows) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['extractor']} | {r['learner']} | {r['features']} | {r['cv_acc']:.3f} "
              f"({r['cv_acc_min']:.3f}-{r['cv_acc_max']:.3f}) | "
              f"{r['majority_rate']:.3f} | {r['above_majority']:+.3f} | {r['fold_majority_acc']:.3f} | "
              f"{r['other_recall']:.3f} of {r['other_actions']} | {r['leaves']} |")
    print("JSON " + json.dumps({"benchmark": "feature_accuracy", "source": args.source, "trace_files": len(files),
                                "rows": table.num_rows, "folds": args.folds, "repeats": args.repeats,
                                "footprint": args.footprint, "sensor_seed": cfg.seed, "extractors": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
