"""One decision of the exported runtime at the tree bounds (`cloning.core.tree.MAX_NODES`,
`MAX_DEPTH`): the largest tree a model file may hold must still decide within a control
cycle's budget (issue 40: < 5 ms), the smallest refused one is refused at load.

    .venv/bin/python benchmarks/tree_bounds.py [--repeats 200]

Exports a J48 tree on synthetic Planes-and-Deviations examples, then swaps in trees of
the bound's shapes and re-signs them: a chain of MAX_DEPTH splits (the deepest), and a
tree of MAX_NODES nodes and depth MAX_DEPTH (a chain whose last split carries a complete
subtree: nodes x depth, what a decision's fractional walk costs, at its largest). Each
decides on a feature vector whose values are all unknown (NaN: every node's weight is
propagated), with the Robot Stuck rule (pose given) and the rule text (explain), p50 and
p99 over the repeats on one CPU core. Prints a table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _device import cpu_name  # noqa: E402

from cloning.core import features as F  # noqa: E402
from cloning.core.tree import MAX_DEPTH, MAX_NODES  # noqa: E402
from cloning.deploy.export import export_controller, forget_package, import_package  # noqa: E402
from cloning.learn.learners import fit_learner  # noqa: E402


def bounded_tree(template: dict, depth: int, n_nodes: int) -> dict:
    """A tree dict (the model file's fields of ``template``) of depth ``depth`` and
    ``n_nodes`` nodes (or one fewer: a binary tree's count is odd): a chain of splits whose
    last node carries a complete subtree reaching ``depth``, the chain's side leaves then
    grown breadth first (never past ``depth``) until the nodes are used up."""
    k = max(j for j in range(depth + 1) if 2 * (depth - j) + 2 ** (j + 1) - 1 <= n_nodes)  # the complete part
    feature, left, right, parent, level = [], [], [], [], []

    def node(p: int, d: int) -> int:
        feature.append(-1), left.append(-1), right.append(-1), parent.append(p), level.append(d)
        return len(feature) - 1

    def split(i: int) -> tuple[int, int]:
        feature[i], (a, b) = i % template["n_features"], (node(i, level[i] + 1), node(i, level[i] + 1))
        left[i], right[i] = a, b
        return a, b

    cur, side = node(0, 0), []
    for _ in range(depth - k):
        a, cur = split(cur)
        side.append(a)
    part = [cur]
    for _ in range(k):
        part = [c for i in part for c in split(i)]
    while side and len(feature) + 2 <= n_nodes:
        i = side.pop(0)
        if level[i] < depth:
            side += split(i)
    n = len(feature)
    leaf = np.asarray(feature) < 0
    return {**template, "feature": feature, "left": left, "right": right, "parent": parent,
            "threshold": [None if lf else 0.0 for lf in leaf], "missing_left": [0.5] * n, "value": [[1.0] * 8] * n}


def decision_ms(controller, x: np.ndarray, repeats: int) -> tuple[float, float]:
    """(p50, p99) ms of ``controller.decide(x, pose, explain=True)``."""
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        controller.decide(x, pose=(0.01 * k, 0.0, 0.0), explain=True)
        times.append(time.perf_counter() - t0)
    return float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 99) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    spec = F.planes_deviations_spec(F.FeatureParams())
    g = np.random.default_rng(0)
    X = g.normal(0, 0.05, size=(400, len(spec))).astype(np.float32)
    y = np.where(X[:, 0] > 0.02, 1, np.where(X[:, 6] > 0, 0, 4))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = export_controller(fit_learner("j48", X, y), os.path.join(tmp, "pkg"))
        ec = import_package(os.path.join(out, "emu_controller"), "emu_controller_tree_bounds")
        with open(ec.model_path()) as f:
            good = json.load(f)
        x = np.full(len(spec), np.nan, np.float32)
        cases = (("exported J48", None), ("deepest chain", (MAX_DEPTH, 2 * MAX_DEPTH + 1)),
                 ("largest: MAX_NODES x MAX_DEPTH", (MAX_DEPTH, MAX_NODES)))
        for name, shape in cases:
            payload = dict(good["payload"])
            if shape is not None:
                payload["tree"] = bounded_tree(payload["tree"], *shape)
            ctrl = ec.Controller(payload)
            p50, p99 = decision_ms(ctrl, x, args.repeats)
            rows.append({"tree": name, "nodes": ctrl.tree.n_nodes, "depth": ctrl.tree.max_depth,
                         "decide_p50_ms": round(p50, 3), "decide_p99_ms": round(p99, 3)})
        forget_package("emu_controller_tree_bounds")
    print(f"{'tree':34s} {'nodes':>6s} {'depth':>6s} {'p50 ms':>8s} {'p99 ms':>8s}")
    for r in rows:
        print(f"{r['tree']:34s} {r['nodes']:6d} {r['depth']:6d} {r['decide_p50_ms']:8.3f} {r['decide_p99_ms']:8.3f}")
    print("JSON " + json.dumps({"device": {"cpu": cpu_name(), "cores": 1}, "max_nodes": MAX_NODES,
                                "max_depth": MAX_DEPTH, "repeats": args.repeats, "results": rows}))


if __name__ == "__main__":
    main()
