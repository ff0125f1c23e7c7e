"""Cross-check cloning.learn.j48 (numpy) against the real Weka 3.8.7 J48 on the same ARFF files.

    .venv/bin/python benchmarks/j48_vs_weka.py [--repeats 5] [--datasets iris,wine,...] [--laplace]

Datasets: scikit-learn's bundled iris, wine, breast_cancer, digits (no download) and
synthetic 8-class data (2000 train rows x 50 features), all with unknown values
injected with a fixed seed. Train on 2/3, predict the other 1/3 (synthetic: 2000/1000).
``--laplace`` compares with Weka's J48 ``-A`` (and the option sweep with ``-A`` added):
Weka prints the same tree with and without it, so the tree text is compared with the
fit without Laplace, and the Laplace fit must have that fit's structure.
Prints a table and, last, one JSON line with all numbers.

Needs java and mvn (Weka is fetched from Maven Central by tools/weka/weka_j48.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools" / "weka"))

import weka_j48  # noqa: E402

from cloning.core.tree import num_leaves, num_nodes, predict, predict_proba  # noqa: E402
from cloning.learn.arff import write_arff  # noqa: E402
from cloning.learn.j48 import J48Config, fit_j48  # noqa: E402

SEED = 20240607
TIE_TOL = 1e-9
STRUCTURE = ("feature", "threshold", "left", "right", "parent", "missing_left")


def _mcar(X, rate, rng):
    X = X.astype(np.float64).copy()
    X[rng.random(X.shape) < rate] = np.nan
    return X


def _synthetic(rng, n, d=50, K=8, missing="mcar"):
    """8 classes defined by thresholds on a few of 50 features, with label noise."""
    X = rng.normal(size=(n, d))
    X[:, 10:20] = np.round(X[:, 10:20] * 4) / 4  # coarse, tie-heavy features
    score = np.stack([
        X[:, 0] + 0.5 * X[:, 1], X[:, 2] - X[:, 3], X[:, 4] * X[:, 5], X[:, 10] + X[:, 11],
        X[:, 6] - 0.3 * X[:, 12], X[:, 7], np.abs(X[:, 8]), X[:, 9] + X[:, 13],
    ], axis=1)
    y = np.argmax(score + 0.5 * rng.normal(size=score.shape), axis=1)
    if missing == "mcar":
        X = _mcar(X, 0.10, rng)
    else:  # blocks: regions of 10 features unknown together (like unsensed terrain)
        for g in range(5):
            rows = rng.random(n) < 0.15
            X[np.ix_(rows, np.arange(10 * g, 10 * g + 10))] = np.nan
    return X, y.astype(np.int64), K


def datasets(names=None, large=False):
    from sklearn import datasets as skd

    rng = np.random.default_rng(SEED)
    out = {}
    loaders = {"iris": skd.load_iris, "wine": skd.load_wine, "breast_cancer": skd.load_breast_cancer,
               "digits": skd.load_digits}
    for name, load in loaders.items():
        if names and name not in names:
            continue
        b = load()
        X = _mcar(b.data, 0.10, rng)
        y = b.target.astype(np.int64)
        K = int(y.max()) + 1
        perm = rng.permutation(len(y))
        ntr = (2 * len(y)) // 3
        out[name] = (X[perm[:ntr]], y[perm[:ntr]], X[perm[ntr:]], y[perm[ntr:]], K, None)
    for name, miss in (("synthetic8_mcar", "mcar"), ("synthetic8_blocks", "blocks")):
        if names and name not in names:
            continue
        X, y, K = _synthetic(rng, 3000, missing=miss)
        out[name] = (X[:2000], y[:2000], X[2000:], y[2000:], K, None)
    name = "synthetic8_weighted"  # 30 % unknown, classes 6 and 7 absent, instance weights
    if not names or name in names:
        X, y, K = _synthetic(rng, 3000, missing="mcar")
        X[rng.random(X.shape) < 0.2] = np.nan
        y = np.where(y >= 6, y - 6, y)
        w = rng.choice([0.5, 1.0, 1.0, 2.0], size=2000)
        out[name] = (X[:2000], y[:2000], X[2000:], y[2000:], K, w)
    if large:
        X, y, K = _synthetic(rng, 15000, missing="mcar")
        out["synthetic8_large"] = (X[:10000], y[:10000], X[10000:], y[10000:], K, None)
    return out


def _weka_options(opts, laplace):
    return (*opts, "-A") if laplace else tuple(opts)


def _fit(Xtr, ytr, K, w, cn, cfg):
    """(fit with ``cfg``, the tree whose text Weka prints, same structure?, fit seconds).

    Weka's text does not show -A; with ``cfg.laplace`` the text tree is the fit without it."""
    t0 = time.perf_counter()
    tree = fit_j48(Xtr, ytr, K, sample_weight=w, class_names=cn, config=cfg)
    py_s = time.perf_counter() - t0
    if not cfg.laplace:
        return tree, tree, True, py_s
    plain = fit_j48(Xtr, ytr, K, sample_weight=w, class_names=cn, config=dataclasses.replace(cfg, laplace=False))
    same = all(np.array_equal(getattr(tree, f), getattr(plain, f), equal_nan=True) for f in STRUCTURE)
    return tree, plain, same, py_s


def compare(name, Xtr, ytr, Xte, yte, K, w, workdir, repeats=1, laplace=False):
    cn = [f"c{k}" for k in range(K)]
    tr, te = Path(workdir) / f"{name}_train.arff", Path(workdir) / f"{name}_test.arff"
    write_arff(tr, Xtr, ytr, cn, relation=name, sample_weight=w)
    write_arff(te, Xte, yte, cn, relation=name)
    tree, text_tree, same_structure, py_s = _fit(Xtr, ytr, K, w, cn, J48Config(laplace=laplace))
    wk = weka_j48.run_j48(tr, te, options=_weka_options(("-C", "0.25", "-M", "2"), laplace), repeats=repeats)
    p_py = np.asarray(predict(tree, Xte))
    d_py = np.asarray(predict_proba(tree, Xte))
    d_wk = np.asarray(wk["dist"])
    p_wk = np.asarray(wk["pred"])
    agree = p_py == p_wk
    # a disagreement is a floating-point tie when Weka itself scores both classes equally
    rows = np.arange(len(p_py))
    tie = np.abs(d_wk[rows, p_py] - d_wk[rows, p_wk]) <= TIE_TOL
    return {
        "dataset": name, "laplace": laplace, "n_train": int(len(ytr)), "n_test": int(len(yte)),
        "d": int(Xtr.shape[1]), "K": K, "unknown_frac_train": float(np.isnan(Xtr).mean()), "weighted": w is not None,
        "agreement": float(agree.mean()), "agreement_ties_ok": float((agree | tie).mean()),
        "max_abs_dist_diff": float(np.abs(d_py - d_wk).max()),
        "leaves_py": num_leaves(tree), "leaves_weka": wk["n_leaves"],
        "size_py": num_nodes(tree), "size_weka": wk["size"],
        "same_tree_text": same_structure and _strip_header(wk["tree_text"]) == _tree_body(text_tree, cn),
        "train_s_py": py_s, "train_s_weka_first": wk["build_s_first"], "train_s_weka_best": wk["build_s_best"],
        "acc_py": float((p_py == yte).mean()), "acc_weka": float((p_wk == yte).mean()),
    }


def _strip_header(text):
    lines = text.splitlines()
    body = [ln for ln in lines[3:] if ln.strip()]  # drop "J48 pruned tree", dashes, blank
    return "\n".join(body)


def _tree_body(tree, cn):
    from cloning.core.tree import to_text

    return "\n".join(ln for ln in to_text(tree, class_names=cn).splitlines() if ln.strip())


OPTION_SWEEP = [
    (("-U", "-M", "2"), dict(prune=False)),
    (("-C", "0.25", "-M", "2", "-S"), dict(subtree_raising=False)),
    (("-C", "0.25", "-M", "2", "-O"), dict(collapse=False)),
    (("-C", "0.25", "-M", "2", "-J"), dict(use_mdl_correction=False)),
    (("-C", "0.1", "-M", "5"), dict(confidence=0.1, min_num_obj=5)),
    (("-C", "0.5", "-M", "1"), dict(confidence=0.5, min_num_obj=1)),
    (("-C", "0.25", "-M", "2", "-doNotMakeSplitPointActualValue"), dict(split_point_actual_value=False)),
]


def option_sweep(data, workdir, laplace=False):
    """Non-default J48 options (each with -A when ``laplace``): same tree text and predictions as Weka?"""
    rows = []
    for name, (Xtr, ytr, Xte, yte, K, w) in data.items():
        cn = [f"c{k}" for k in range(K)]
        tr, te = Path(workdir) / f"{name}_train.arff", Path(workdir) / f"{name}_test.arff"
        write_arff(tr, Xtr, ytr, cn, relation=name, sample_weight=w)
        write_arff(te, Xte, yte, cn, relation=name)
        for opts, cfg in OPTION_SWEEP:
            opts = _weka_options(opts, laplace)
            r = weka_j48.run_j48(tr, te, options=opts)
            t, text_tree, same_structure, _ = _fit(Xtr, ytr, K, w, cn, J48Config(**cfg, laplace=laplace))
            rows.append({"dataset": name, "options": " ".join(opts), "size_py": num_nodes(t), "size_weka": r["size"],
                         "agreement": float(np.mean(np.asarray(predict(t, Xte)) == np.asarray(r["pred"]))),
                         "max_abs_dist_diff": float(np.abs(np.asarray(predict_proba(t, Xte)) - np.asarray(r["dist"])).max()),
                         "same_tree_text": same_structure and _strip_header(r["tree_text"]) == _tree_body(text_tree, cn)})
    return rows


def _cpu():
    try:
        with open("/proc/cpuinfo") as fh:
            model = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or platform.machine()
    import os

    return f"{model} ({os.cpu_count()} logical CPUs)"


def _java():
    import subprocess

    try:
        r = subprocess.run(["java", "-version"], capture_output=True, text=True)
        return r.stderr.splitlines()[0]
    except (OSError, IndexError):
        return "?"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="Weka builds per dataset (first and best reported)")
    ap.add_argument("--datasets", default="", help="comma-separated subset")
    ap.add_argument("--large", action="store_true", help="add a 10000-row synthetic set")
    ap.add_argument("--option-sweep", action="store_true", help="also check non-default J48 options")
    ap.add_argument("--laplace", action="store_true", help="J48 -A (J48Config.laplace) everywhere")
    args = ap.parse_args(argv)
    names = [s for s in args.datasets.split(",") if s] or None
    results = []
    with tempfile.TemporaryDirectory() as wd:
        data = datasets(names, args.large)
        for name, (Xtr, ytr, Xte, yte, K, w) in data.items():
            results.append(compare(name, Xtr, ytr, Xte, yte, K, w, wd, repeats=args.repeats, laplace=args.laplace))
        sweep = []
        if args.option_sweep:
            small = {k: v for k, v in data.items() if k in ("breast_cancer", "digits", "synthetic8_weighted")}
            sweep = option_sweep(small, wd, laplace=args.laplace)
    hdr = (f"{'dataset':18s} {'n_tr':>5s} {'d':>3s} {'K':>2s} {'agree':>7s} {'agr+tie':>7s} {'leaves py/weka':>14s} "
           f"{'size py/weka':>13s} {'text':>5s} {'max|dP|':>8s} {'py s':>7s} {'weka s 1st/best':>16s}")
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        print(f"{r['dataset']:18s} {r['n_train']:5d} {r['d']:3d} {r['K']:2d} {r['agreement']:7.2%} "
              f"{r['agreement_ties_ok']:7.2%} {r['leaves_py']:6d}/{r['leaves_weka']:<7d} "
              f"{r['size_py']:6d}/{r['size_weka']:<6d} {'same' if r['same_tree_text'] else 'diff':>5s} {r['max_abs_dist_diff']:8.1e} "
              f"{r['train_s_py']:7.3f} {r['train_s_weka_first']:7.3f}/{r['train_s_weka_best']:<7.3f}")
    for r in sweep:
        print(f"options {r['options']:48s} {r['dataset']:20s} size {r['size_py']:4d}/{r['size_weka']:<4d} "
              f"agree {r['agreement']:7.2%} text {'same' if r['same_tree_text'] else 'diff'} "
              f"max|dP| {r['max_abs_dist_diff']:.1e}")
    summary = {
        "benchmark": "j48_vs_weka", "weka": "3.8.7", "laplace": args.laplace, "machine": _cpu(), "java": _java(),
        "python": platform.python_version(), "results": results, "option_sweep": sweep,
        "min_agreement": min(r["agreement"] for r in results),
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
