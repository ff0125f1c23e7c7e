"""Pure leaves and the Robot Stuck rule's tries for J48 with and without Laplace (-A).

    .venv/bin/python benchmarks/j48_laplace_leaves.py DATASET.parquet [--no-footprint]

Trains J48 per extractor on a pipeline dataset as the pipeline does at training fraction
1 (sensing-footprint filter 0.5-1 m, rows of unknown footprint kept; -C 0.25 -M 2), once
without and once with ``laplace``. For every leaf it reports whether every other action
has P = 0, and how many cycles the Robot Stuck rule (:func:`cloning.core.stuck.stuck_act`,
pf of :class:`~cloning.core.stuck.StuckParams`, the robot not moving) repeats the leaf's
best action before another action wins (`cloning.core.stuck.tries_to_switch`, which is
tested against the rule itself). Also, independent of any dataset, the tries for a
pure leaf of n examples with Laplace. Prints one JSON line per tree, then that list.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cloning.core.stuck import StuckParams, tries_to_switch  # noqa: E402
from cloning.core.tree import num_leaves  # noqa: E402
from cloning.learn.dataset import examples, filter_footprint, read_dataset  # noqa: E402
from cloning.learn.learners import N_CLASSES, fit_learner, with_laplace  # noqa: E402

HARNESS_STUCK_WINDOW = 8  # cloning.evaluate.harness.EpisodeConfig.stuck_window (cycles)


def leaf_table(tree, pf: float) -> dict:
    """Leaves, share where every other action has P = 0, median tries (leaves where some
    other action has P > 0) and the share of leaves whose switch comes inside the harness's
    stuck window."""
    v = np.asarray(tree.value)[tree.is_leaf]
    P = v / v.sum(axis=1, keepdims=True)
    pure = np.sort(P, axis=1)[:, -2] == 0
    n = tries_to_switch(P, pf)
    other = n[np.isfinite(n)]
    return {"leaves": num_leaves(tree), "pure_share": float(pure.mean()),
            "median_tries": float(np.median(other)) if len(other) else None,
            "switch_in_window_share": float(np.mean(n < HARNESS_STUCK_WINDOW))}


def pure_leaf_tries(pf: float, weights=(2, 4, 5, 10, 20, 50, 100), K: int = N_CLASSES) -> dict:
    """Tries for a pure leaf of weight n with Laplace: P = (n + 1, 1, ..., 1) / (n + K)."""
    out = {}
    for n in weights:
        p = np.ones(K) / (n + K)
        p[0] = (n + 1) / (n + K)
        out[n] = int(tries_to_switch(p, pf))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="a pipeline dataset.parquet")
    ap.add_argument("--no-footprint", action="store_true", help="train on all rows (no 0.5-1 m filter)")
    ap.add_argument("--pf", type=float, default=StuckParams().pf, help="the rule's penalty factor (default: %(default)s)")
    args = ap.parse_args(argv)
    table = read_dataset(args.dataset)
    if not args.no_footprint:
        table = filter_footprint(table, 0.5, 1.0, keep_unknown=True)
    rows = []
    for ex in ("planes_deviations", "block_patterns"):
        X, y, spec = examples(table, ex)
        names = [f["name"] for f in spec["features"]]
        plain = fit_learner("j48", X, y, feature_names=names)
        for laplace, m in ((False, plain), (True, with_laplace(plain))):  # -A: same tree, other leaves
            rows.append({"extractor": ex, "examples": int(len(y)), "laplace": laplace, "pf": args.pf,
                         **leaf_table(m.tree, args.pf)})
            print(json.dumps(rows[-1]))
    summary = {"benchmark": "j48_laplace_leaves", "dataset": args.dataset, "pf": args.pf,
               "trees": rows, "pure_leaf_tries_laplace": pure_leaf_tries(args.pf)}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
