"""Fitted decision tree as flat arrays, and an evaluator written once for numpy and jax.numpy.

The format holds binary trees over numeric features (what J48 produces on numeric
attributes). Nodes are stored so that a parent always has a smaller index than its
children (node 0 is the root). Per node:

- ``feature``: split feature index, ``-1`` for a leaf;
- ``threshold``: go left when ``x[feature] <= threshold`` (Weka's convention);
- ``left`` / ``right``: child indices, ``-1`` for a leaf;
- ``parent``: parent index (the root is its own parent);
- ``missing_left``: fraction of the node's training weight that went left; J48 sends an
  instance with an unknown value down both branches with these weights;
- ``value``: class weights (training weight per class) that reached the node; for a leaf
  this is the leaf class distribution, so ``P(a|s)`` = ``value[leaf] / value[leaf].sum()``.

The evaluator (:func:`predict_proba`) has no recursion and no data-dependent control flow:
it gathers, per node, the factor by which the weight of the parent is passed on to the
node and multiplies the factors down the tree for ``max_depth`` fixed iterations. The
same code runs with ``xp=numpy`` and ``xp=jax.numpy`` (so it can be jitted / vmapped).
"""

from __future__ import annotations

import dataclasses
import json
import math
from functools import cached_property
from typing import Any, NamedTuple, Sequence

import numpy as np

__all__ = [
    "Tree",
    "predict_proba",
    "predict",
    "to_text",
    "decision_path_rules",
    "tree_to_dict",
    "tree_from_dict",
    "num_leaves",
    "num_nodes",
    "node_weights",
    "tree_to_json",
    "tree_from_json",
    "TreeArrays",
    "tree_arrays",
    "weights_from_arrays",
    "proba_from_arrays",
]

_MISSING_MODES = ("fractional", "one_side")


@dataclasses.dataclass(frozen=True, eq=False)
class Tree:
    """A fitted binary decision tree as flat arrays (see module docstring)."""

    feature: np.ndarray  # (n_nodes,) int32, -1 = leaf
    threshold: np.ndarray  # (n_nodes,) float64 (NaN at leaves)
    left: np.ndarray  # (n_nodes,) int32, -1 = leaf
    right: np.ndarray  # (n_nodes,) int32, -1 = leaf
    parent: np.ndarray  # (n_nodes,) int32, parent[0] == 0
    missing_left: np.ndarray  # (n_nodes,) float64 in [0, 1] (0.5 at leaves)
    value: np.ndarray  # (n_nodes, n_classes) float64 class weights
    n_features: int
    feature_names: tuple[str, ...] | None = None
    units: tuple[str, ...] | None = None
    class_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        n = int(np.asarray(self.feature).shape[0])
        for name in ("threshold", "left", "right", "parent", "missing_left"):
            a = np.asarray(getattr(self, name))
            if a.shape != (n,):
                raise ValueError(f"Tree.{name}: expected shape ({n},), got {a.shape}")
        v = np.asarray(self.value)
        if v.ndim != 2 or v.shape[0] != n:
            raise ValueError(f"Tree.value: expected shape ({n}, n_classes), got {v.shape}")
        if n == 0:
            raise ValueError("Tree: needs at least one node")
        par = np.asarray(self.parent)
        if par[0] != 0 or np.any(par[1:] >= np.arange(1, n)):
            raise ValueError("Tree.parent: nodes must be stored parents-first (parent[i] < i, parent[0] == 0)")
        for name, seq in (("feature_names", self.feature_names), ("units", self.units)):
            if seq is not None and len(seq) != self.n_features:
                raise ValueError(f"Tree.{name}: expected {self.n_features} entries, got {len(seq)}")
        if self.class_names is not None and len(self.class_names) != v.shape[1]:
            raise ValueError(f"Tree.class_names: expected {v.shape[1]} entries, got {len(self.class_names)}")

    @property
    def n_nodes(self) -> int:
        return int(self.feature.shape[0])

    @property
    def n_classes(self) -> int:
        return int(self.value.shape[1])

    # Derived once per tree and kept on it (a Tree is immutable): the evaluator reads them
    # every call, and the onboard runtime evaluates its tree every control cycle.
    @cached_property
    def is_leaf(self) -> np.ndarray:
        out = np.asarray(self.feature) < 0
        out.setflags(write=False)
        return out

    @cached_property
    def depth(self) -> np.ndarray:
        """Depth of every node (root = 0)."""
        d = np.zeros(self.n_nodes, dtype=np.int64)
        for i in range(1, self.n_nodes):
            d[i] = d[self.parent[i]] + 1
        d.setflags(write=False)
        return d

    @cached_property
    def max_depth(self) -> int:
        return int(self.depth.max())

    @cached_property
    def _evaluator_arrays(self) -> dict:
        """missing mode -> the evaluator's `TreeArrays` of this tree (filled by `_static_arrays`)."""
        return {}


def num_leaves(tree: Tree) -> int:
    return int(np.sum(tree.is_leaf))


def num_nodes(tree: Tree) -> int:
    """Weka's "Size of the tree": all nodes, leaves included."""
    return tree.n_nodes


# --------------------------------------------------------------------------- evaluator


class TreeArrays(NamedTuple):
    """The evaluator's per-node constants of a tree with P >= n_nodes nodes: numpy arrays
    (read-only; converted by the caller's xp), or the same as traced arrays in a JAX
    program. A node's weight is its parent's weight times the share of it the parent's
    split passes on to the node.

    parent: (P,) int32 parent index (the root is its own parent).
    split_feature: (P,) int32 the parent's split feature (0 below a leaf).
    split_threshold: (P,) float64 the parent's threshold (0 below a leaf; NaN at padding).
    is_left: (P,) bool the node is its parent's left child.
    is_root: (P,) bool the root, whose weight is 1.
    missing_left: (P,) float64 the parent's share sent left when its feature is unknown.
    leaf_proba: (P, n_classes) float64 class distribution of each leaf, 0 elsewhere.
    """

    parent: Any
    split_feature: Any
    split_threshold: Any
    is_left: Any
    is_root: Any
    missing_left: Any
    leaf_proba: Any


def _static_arrays(tree: Tree, missing: str) -> TreeArrays:
    """Per-node constants for the evaluator, P = n_nodes (numpy, read-only), computed once
    per missing mode and kept on the tree itself (docs/decisions.md, "No hidden process state")."""
    if missing not in _MISSING_MODES:
        raise ValueError(f"missing: expected one of {_MISSING_MODES}, got {missing!r}")
    held = tree._evaluator_arrays
    if missing not in held:
        held[missing] = _compute_static_arrays(tree, missing)
    return held[missing]


def _compute_static_arrays(tree: Tree, missing: str) -> TreeArrays:
    par = np.asarray(tree.parent, dtype=np.int32)
    pfeat = np.maximum(np.asarray(tree.feature)[par], 0).astype(np.int32)
    pthr = np.asarray(tree.threshold, dtype=np.float64)[par]
    pthr = np.where(np.isnan(pthr), 0.0, pthr)
    is_left = np.zeros(tree.n_nodes, dtype=bool)
    left = np.asarray(tree.left)
    is_left[left[left >= 0]] = True
    is_root = np.zeros(tree.n_nodes, dtype=bool)
    is_root[0] = True
    mleft = np.asarray(tree.missing_left, dtype=np.float64)[par]
    if missing == "one_side":
        mleft = (mleft >= 0.5).astype(np.float64)
    val = np.asarray(tree.value, dtype=np.float64)
    tot = val.sum(axis=1, keepdims=True)
    leafp = np.where(tree.is_leaf[:, None] & (tot > 1e-6), val / np.where(tot > 0, tot, 1.0), 0.0)
    out = TreeArrays(par, pfeat, pthr, is_left, is_root, mleft, leafp)
    for a in out:
        a.setflags(write=False)
    return out


def tree_arrays(tree: Tree, missing: str = "fractional", n_nodes: int | None = None) -> TreeArrays:
    """The evaluator's constants of ``tree`` padded to ``n_nodes`` (default: none).

    A padded node hangs below the root as a left child whose split nothing passes
    (threshold NaN, no share for an unknown value), so its weight is exactly 0, and it
    has no class distribution: every evaluation gives the unpadded tree's numbers. Trees
    padded to one P are arrays of one shape, so a JAX program taking them as arguments
    compiles once for all of them.
    """
    a = _static_arrays(tree, missing)
    P = tree.n_nodes if n_nodes is None else int(n_nodes)
    if P < tree.n_nodes:
        raise ValueError(f"n_nodes: expected at least the tree's {tree.n_nodes} nodes, got {P}")
    if P == tree.n_nodes:
        return a
    pad = P - tree.n_nodes
    fill = TreeArrays(np.zeros(pad, np.int32), np.zeros(pad, np.int32), np.full(pad, np.nan), np.ones(pad, bool),
                      np.zeros(pad, bool), np.zeros(pad), np.zeros((pad, tree.n_classes)))
    out = TreeArrays(*(np.concatenate([x, y]) for x, y in zip(a, fill)))
    for x in out:
        x.setflags(write=False)
    return out


def _namespace(xp):
    """``xp`` may be the module itself or a name understood by cloning.core.array_api.get_xp."""
    if isinstance(xp, str):
        from .array_api import get_xp

        return get_xp(xp)
    return xp


def _rows(tree: Tree, X, xp):
    X = xp.asarray(X)
    if X.ndim != 2 or X.shape[1] != tree.n_features:
        raise ValueError(f"X: expected shape (n, {tree.n_features}), got {tuple(X.shape)}")
    return X


def node_weights(tree: Tree, X, xp=np, missing: str = "fractional"):
    """Weight of every node for every row of ``X``: (n, n_nodes).

    ``xp`` is ``numpy`` or ``jax.numpy`` (or their names, e.g. ``"jax"``).

    With ``missing="fractional"`` (J48), an unknown value at a split sends the weight
    down both children in the training proportions; with ``"one_side"`` it goes to the
    child that received the larger training weight.
    """
    xp = _namespace(xp)
    arrays = _static_arrays(tree, missing)
    return weights_from_arrays(arrays, _rows(tree, X, xp), tree.max_depth, xp)


def weights_from_arrays(arrays: TreeArrays, X, depth: int, xp=np):
    """:func:`node_weights` from a tree's :class:`TreeArrays` (P nodes): (n, P).

    ``depth``: static number of propagation steps, at least the tree's ``max_depth``
    (more change nothing: the root's weight is 1, so every weight stays as it is).
    """
    x = X[:, xp.asarray(arrays.split_feature)]  # (n, P): the parent's split feature
    thr = xp.asarray(arrays.split_threshold, dtype=X.dtype)
    go_left = xp.where(x <= thr, 1.0, 0.0).astype(X.dtype)
    f_left = xp.where(xp.isnan(x), xp.asarray(arrays.missing_left, dtype=X.dtype), go_left)
    f = xp.where(xp.asarray(arrays.is_left), f_left, 1.0 - f_left)
    f = xp.where(xp.asarray(arrays.is_root), xp.ones_like(f), f)
    parent = xp.asarray(arrays.parent)
    w = f
    for _ in range(int(depth)):  # static: fixed number of iterations
        w = w[:, parent] * f
    return w


def predict_proba(tree: Tree, X, xp=np, missing: str = "fractional"):
    """Class probabilities (n, n_classes), as Weka's ``distributionForInstance`` (Laplace off)."""
    xp = _namespace(xp)
    arrays = _static_arrays(tree, missing)
    return proba_from_arrays(arrays, _rows(tree, X, xp), tree.max_depth, xp)


def proba_from_arrays(arrays: TreeArrays, X, depth: int, xp=np):
    """:func:`predict_proba` from a tree's :class:`TreeArrays` (see :func:`weights_from_arrays`)."""
    w = weights_from_arrays(arrays, X, depth, xp)
    return w @ xp.asarray(arrays.leaf_proba, dtype=w.dtype)


def predict(tree: Tree, X, xp=np, missing: str = "fractional"):
    """Class index (first maximum of :func:`predict_proba`, as Weka's prediction output)."""
    xp = _namespace(xp)
    return xp.argmax(predict_proba(tree, X, xp=xp, missing=missing), axis=1)


# --------------------------------------------------------------------------- text


def _fmt(v: float) -> str:
    """Weka's Utils.doubleToString(v, 6)-like formatting (up to 6 decimals, no trailing 0s)."""
    s = f"{v:.6f}".rstrip("0").rstrip(".")
    return s if s else "0"  # like java.text.DecimalFormat, a negative value that rounds to 0 is "-0"


def _round2(v: float) -> str:
    r = math.floor(float(v) * 100 + 0.5) / 100  # Utils.roundDouble (Math.round)
    return repr(float(r))


def _names(tree: Tree, feature_names, units, class_names):
    fn = list(feature_names) if feature_names is not None else (
        list(tree.feature_names) if tree.feature_names is not None else [f"x{i}" for i in range(tree.n_features)])
    un = list(units) if units is not None else (list(tree.units) if tree.units is not None else [""] * tree.n_features)
    cn = list(class_names) if class_names is not None else (
        list(tree.class_names) if tree.class_names is not None else [str(k) for k in range(tree.n_classes)])
    return fn, un, cn


def _leaf_label(tree: Tree, i: int, cn: Sequence[str]) -> str:
    v = np.asarray(tree.value[i], dtype=np.float64)
    tot = float(v.sum())
    k = _max_class(v)
    err = tot - float(v[k])
    s = f"{cn[k]} ({_round2(tot)}"
    if err > 1e-6:
        s += f"/{_round2(err)}"
    return s + ")"


def _max_class(v: np.ndarray) -> int:
    best, idx = 0.0, 0
    for k, c in enumerate(v.tolist()):
        if c - best > 1e-6:
            best, idx = c, k
    return idx


def _cond(fn, un, f: int, op: str, thr: float) -> str:
    unit = f" ({un[f]})" if un[f] else ""
    return f"{fn[f]}{unit} {op} {_fmt(thr)}"


def to_text(tree: Tree, feature_names=None, units=None, class_names=None) -> str:
    """Weka-like readable tree: ``name (unit) <= thr: class (n/errors)`` indented with ``|   ``."""
    fn, un, cn = _names(tree, feature_names, units, class_names)
    lines: list[str] = []

    def rec(i: int, depth: int) -> None:  # trees are shallow; recursion is fine for printing
        f = int(tree.feature[i])
        thr = float(tree.threshold[i])
        for child, op in ((int(tree.left[i]), "<="), (int(tree.right[i]), ">")):
            head = "|   " * depth + _cond(fn, un, f, op, thr)
            if tree.feature[child] < 0:
                lines.append(head + ": " + _leaf_label(tree, child, cn))
            else:
                lines.append(head)
                rec(child, depth + 1)

    if tree.feature[0] < 0:
        lines.append(": " + _leaf_label(tree, 0, cn))
    else:
        rec(0, 0)
    lines.append("")
    lines.append(f"Number of Leaves  : \t{num_leaves(tree)}")
    lines.append("")
    lines.append(f"Size of the tree : \t{num_nodes(tree)}")
    return "\n".join(lines) + "\n"


def decision_path_rules(tree: Tree, x, feature_names=None, units=None, class_names=None,
                        missing: str = "fractional") -> list[dict[str, Any]]:
    """The rules that fired for one decision ``x`` (shape (n_features,)).

    Returns one entry per reached leaf (more than one only when an unknown value sent
    the instance down several branches), heaviest first:
    ``{"leaf": int, "weight": float, "conditions": [str, ...], "class": str,
    "class_weights": [float, ...]}``. An unknown value is shown as ``name (unit) = ?``
    followed by the branch taken.
    """
    fn, un, cn = _names(tree, feature_names, units, class_names)
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (tree.n_features,):
        raise ValueError(f"x: expected shape ({tree.n_features},), got {x.shape}")
    w = node_weights(tree, x[None, :], xp=np, missing=missing)[0]
    out = []
    for leaf in np.flatnonzero(tree.is_leaf & (w > 0)):
        conds = []
        node = int(leaf)
        while node != 0:
            p = int(tree.parent[node])
            f = int(tree.feature[p])
            op = "<=" if int(tree.left[p]) == node else ">"
            c = _cond(fn, un, f, op, float(tree.threshold[p]))
            if np.isnan(x[f]):
                c = f"{fn[f]}{' (' + un[f] + ')' if un[f] else ''} = ? -> {c}"
            conds.append(c)
            node = p
        conds.reverse()
        v = np.asarray(tree.value[leaf], dtype=np.float64)
        out.append({"leaf": int(leaf), "weight": float(w[leaf]), "conditions": conds,
                    "class": cn[_max_class(v)], "class_weights": v.tolist()})
    out.sort(key=lambda r: -r["weight"])
    return out


# --------------------------------------------------------------------------- export


def tree_to_dict(tree: Tree) -> dict[str, Any]:
    """JSON-able dict of lists (NaN thresholds at leaves are written as None)."""
    thr = [None if np.isnan(t) else float(t) for t in np.asarray(tree.threshold, dtype=np.float64)]
    return {
        "format": "emu.cloning.tree/1",
        "feature": [int(v) for v in tree.feature],
        "threshold": thr,
        "left": [int(v) for v in tree.left],
        "right": [int(v) for v in tree.right],
        "parent": [int(v) for v in tree.parent],
        "missing_left": [float(v) for v in tree.missing_left],
        "value": np.asarray(tree.value, dtype=np.float64).tolist(),
        "n_features": int(tree.n_features),
        "feature_names": None if tree.feature_names is None else list(tree.feature_names),
        "units": None if tree.units is None else list(tree.units),
        "class_names": None if tree.class_names is None else list(tree.class_names),
    }


def tree_from_dict(d: dict[str, Any]) -> Tree:
    if d.get("format") != "emu.cloning.tree/1":
        raise ValueError(f"tree dict: expected format 'emu.cloning.tree/1', got {d.get('format')!r}")
    thr = np.array([np.nan if t is None else t for t in d["threshold"]], dtype=np.float64)

    def tup(k):
        return None if d.get(k) is None else tuple(d[k])

    return Tree(
        feature=np.asarray(d["feature"], dtype=np.int32),
        threshold=thr,
        left=np.asarray(d["left"], dtype=np.int32),
        right=np.asarray(d["right"], dtype=np.int32),
        parent=np.asarray(d["parent"], dtype=np.int32),
        missing_left=np.asarray(d["missing_left"], dtype=np.float64),
        value=np.asarray(d["value"], dtype=np.float64).reshape(len(d["feature"]), -1),
        n_features=int(d["n_features"]),
        feature_names=tup("feature_names"),
        units=tup("units"),
        class_names=tup("class_names"),
    )


def tree_to_json(tree: Tree) -> str:
    return json.dumps(tree_to_dict(tree))


def tree_from_json(s: str) -> Tree:
    return tree_from_dict(json.loads(s))
