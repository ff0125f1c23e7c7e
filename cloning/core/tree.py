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
    "check_tree",
]

_MISSING_MODES = ("fractional", "one_side")
# A leaf with less training weight than this has no class distribution (the evaluator
# gives it probabilities 0); :func:`check_tree` refuses such leaves in a model file.
MIN_LEAF_WEIGHT = 1e-6
# Bounds of a tree read from a file (`check_tree`): a decision costs about n_nodes x
# log2(max_depth) operations (`weights_from_arrays`), so a valid but huge tree (a 50,000-
# split chain once took 26 s per decision) is refused at load. J48 trees here have up to
# ~700 nodes (the paper-size DAgger tree: 345 leaves), well inside; the largest accepted
# tree decides in about a millisecond on one CPU core (benchmarks/tree_bounds.py).
MAX_NODES = 16383
MAX_DEPTH = 128
_INT32 = (-(2**31), 2**31 - 1)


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
    leafp = np.where(tree.is_leaf[:, None] & (tot > MIN_LEAF_WEIGHT), val / np.where(tot > 0, tot, 1.0), 0.0)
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

    ``depth``: static, at least the tree's ``max_depth`` (more change nothing: the root's
    weight is 1 and it is its own parent, so every weight stays as it is).

    A node's weight is the product of the shares along its path from the root, found by
    pointer jumping: after step k each node holds the product over its 2^k nearest
    ancestors' shares and points at its 2^k-th ancestor, so ceil(log2(depth + 1)) steps
    of P gathers do what ``depth`` steps of walking one level up would (a 128-deep tree:
    8 steps, not 128). How a node's product is grouped depends only on its own depth, so
    padding a tree (`tree_arrays`) or passing a larger ``depth`` changes no bit.
    """
    x = X[:, xp.asarray(arrays.split_feature)]  # (n, P): the parent's split feature
    thr = xp.asarray(arrays.split_threshold, dtype=X.dtype)
    go_left = xp.where(x <= thr, 1.0, 0.0).astype(X.dtype)
    f_left = xp.where(xp.isnan(x), xp.asarray(arrays.missing_left, dtype=X.dtype), go_left)
    f = xp.where(xp.asarray(arrays.is_left), f_left, 1.0 - f_left)
    f = xp.where(xp.asarray(arrays.is_root), xp.ones_like(f), f)
    ancestor = xp.asarray(arrays.parent)
    w = f
    for _ in range(max(int(depth), 1).bit_length()):  # static: ceil(log2(depth + 1)) steps
        w = w * w[:, ancestor]
        ancestor = ancestor[ancestor]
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
                        missing: str = "fractional", max_paths: int | None = None) -> list[dict[str, Any]]:
    """The rules that fired for one decision ``x`` (shape (n_features,)).

    Returns one entry per reached leaf (more than one only when an unknown value sent
    the instance down several branches), heaviest first, at most ``max_paths`` of them
    (None: all; an unknown value early in a big tree reaches thousands of leaves, whose
    text would cost a control cycle many times over):
    ``{"leaf": int, "weight": float, "conditions": [str, ...], "class": str,
    "class_weights": [float, ...]}``. An unknown value is shown as ``name (unit) = ?``
    followed by the branch taken.
    """
    fn, un, cn = _names(tree, feature_names, units, class_names)
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (tree.n_features,):
        raise ValueError(f"x: expected shape ({tree.n_features},), got {x.shape}")
    w = node_weights(tree, x[None, :], xp=np, missing=missing)[0]
    reached = np.flatnonzero(tree.is_leaf & (w > 0))
    if max_paths is not None and len(reached) > max_paths:  # the heaviest, ties by leaf index
        reached = np.sort(reached[np.argsort(-w[reached], kind="stable")[:max_paths]])
    out = []
    for leaf in reached:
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


_TREE_KEYS = ("feature", "threshold", "left", "right", "parent", "missing_left", "value", "n_features")


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _is_number(x) -> bool:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        return False
    try:
        float(x)
    except OverflowError:  # an integer too large for a double
        return False
    return True


def _column(v, name: str, kind: str) -> np.ndarray:
    """A per-node list as a 1-D array: kind "int" (int32, integers only) or "float"
    (float64, numbers; None -> NaN). Raises ValueError naming the first bad entry."""
    if not isinstance(v, (list, tuple, np.ndarray)) or (isinstance(v, np.ndarray) and v.ndim != 1):
        raise ValueError(f"{name}: expected a list, got {type(v).__name__}")
    for i, x in enumerate(v):
        ok = _is_int(x) and _INT32[0] <= x <= _INT32[1] if kind == "int" else (x is None or _is_number(x))
        if not ok:
            want = "an int32 integer" if kind == "int" else "a number (or null)"
            raise ValueError(f"{name}[{i}]: expected {want}, got {x!r}")
    if kind == "int":
        return np.asarray(v, dtype=np.int32).reshape(len(v))
    return np.array([np.nan if x is None else x for x in v], dtype=np.float64).reshape(len(v))


def _value_rows(v, n: int) -> np.ndarray:
    """``value``: n rows of class weights of one length -> (n, n_classes) float64."""
    if not isinstance(v, (list, tuple, np.ndarray)) or len(v) != n:
        got = f"{len(v)} rows" if isinstance(v, (list, tuple, np.ndarray)) else type(v).__name__
        raise ValueError(f"Tree.value: expected {n} rows of class weights (one per node), got {got}")
    rows = [_column(r, f"Tree.value[{i}]", "float") for i, r in enumerate(v)]
    widths = {len(r) for r in rows}
    if len(widths) > 1:
        raise ValueError(f"Tree.value: expected rows of one length (n_classes), got lengths {sorted(widths)}")
    return np.array(rows, dtype=np.float64).reshape(n, -1)


def _names_field(d: dict[str, Any], k: str):
    v = d.get(k)
    if v is None:
        return None
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
        raise ValueError(f"Tree.{k}: expected a list of strings or null, got {v!r:.80}")
    return tuple(v)


def tree_from_dict(d: dict[str, Any]) -> Tree:
    """The :class:`Tree` of a :func:`tree_to_dict` dict. A malformed dict (missing field,
    wrong types, inconsistent lengths) raises ValueError naming the field; the structure
    (index ranges, children, probabilities) is checked by :func:`check_tree`."""
    if not isinstance(d, dict):
        raise ValueError(f"tree dict: expected a JSON object, got {type(d).__name__}")
    if d.get("format") != "emu.cloning.tree/1":
        raise ValueError(f"tree dict: expected format 'emu.cloning.tree/1', got {d.get('format')!r:.80}")
    missing = [k for k in _TREE_KEYS if k not in d]
    if missing:
        raise ValueError(f"tree dict: missing field(s) {missing}")
    if not _is_int(d["n_features"]) or not 0 <= d["n_features"] <= _INT32[1]:
        raise ValueError(f"Tree.n_features: expected an integer >= 0, got {d['n_features']!r:.80}")
    feature = _column(d["feature"], "Tree.feature", "int")
    return Tree(
        feature=feature,
        threshold=_column(d["threshold"], "Tree.threshold", "float"),
        left=_column(d["left"], "Tree.left", "int"),
        right=_column(d["right"], "Tree.right", "int"),
        parent=_column(d["parent"], "Tree.parent", "int"),
        missing_left=_column(d["missing_left"], "Tree.missing_left", "float"),
        value=_value_rows(d["value"], len(feature)),
        n_features=int(d["n_features"]),
        feature_names=_names_field(d, "feature_names"),
        units=_names_field(d, "units"),
        class_names=_names_field(d, "class_names"),
    )


def _refuse_first(bad: np.ndarray, message) -> None:
    """Raise ValueError(message(i)) for the first node i where ``bad`` is True."""
    if bad.any():
        raise ValueError(message(int(np.argmax(bad))))


def check_tree(tree: Tree, n_features: int | None = None, n_classes: int | None = None) -> Tree:
    """Structural checks of a tree read from a file; returns ``tree``, else ValueError
    naming the field and node.

    - ``n_features`` / ``n_classes``, when given, are the tree's;
    - ``feature``: -1 (a leaf) or an index in [0, n_features);
    - a leaf has children -1; a split node two different children in [1, n_nodes) whose
      ``parent`` is the node, and every node but the root is a child of its ``parent``.
      With the parents-first order (parent[i] < i, checked by :class:`Tree`) this makes
      the nodes one tree: no cycles, no self loops, every node reached exactly once;
    - split nodes have finite thresholds; ``missing_left`` is in [0, 1];
    - class weights are finite and >= 0, and every leaf holds more than
      ``MIN_LEAF_WEIGHT``, so its P(a|s) = value / value.sum() is a distribution (sums to 1).
    """
    n, nf = tree.n_nodes, tree.n_features
    if n > MAX_NODES:
        raise ValueError(f"Tree: {n} nodes, more than the {MAX_NODES} a controller's tree may have (MAX_NODES: a "
                         "decision's cost grows with nodes x depth)")
    if n_features is not None and nf != n_features:
        raise ValueError(f"Tree.n_features: expected {n_features}, got {nf}")
    if n_classes is not None and tree.n_classes != n_classes:
        raise ValueError(f"Tree.value: expected {n_classes} classes (columns), got {tree.n_classes}")
    if tree.n_classes < 1:
        raise ValueError("Tree.value: expected at least one class (column), got none")
    feat, left, right, par = (np.asarray(getattr(tree, k)) for k in ("feature", "left", "right", "parent"))
    idx = np.arange(n)
    leaf = feat < 0
    _refuse_first((feat < -1) | (feat >= nf), lambda i: f"Tree.feature[{i}]: expected -1 (a leaf) or a feature "
                  f"index in [0, {nf}), got {int(feat[i])}")
    _refuse_first(par < 0, lambda i: f"Tree.parent[{i}]: expected a node index >= 0, got {int(par[i])}")
    _refuse_first(leaf & ((left != -1) | (right != -1)), lambda i: f"Tree.left/right[{i}]: a leaf has children "
                  f"-1, got {int(left[i])}, {int(right[i])}")
    inside = (left >= 1) & (left < n) & (right >= 1) & (right < n)
    _refuse_first(~leaf & ~inside, lambda i: f"Tree.left/right[{i}]: expected child indices in [1, {n}), "
                  f"got {int(left[i])}, {int(right[i])}")
    _refuse_first(~leaf & ((left == idx) | (right == idx) | (left == right)), lambda i: f"Tree.left/right[{i}]: "
                  f"expected two children other than the node itself, got {int(left[i])}, {int(right[i])}")
    lc, rc = np.where(leaf, 0, left), np.where(leaf, 0, right)
    _refuse_first(~leaf & ((par[lc] != idx) | (par[rc] != idx)), lambda i: f"Tree.parent: node {i}'s children "
                  f"{int(left[i])}, {int(right[i])} have parents {int(par[lc[i]])}, {int(par[rc[i]])}, expected {i}")
    p = par[1:]
    _refuse_first(np.concatenate([[False], (left[p] != idx[1:]) & (right[p] != idx[1:])]),
                  lambda i: f"Tree.parent[{i}]: node {int(par[i])} does not have node {i} as a child")
    thr, ml = np.asarray(tree.threshold, np.float64), np.asarray(tree.missing_left, np.float64)
    _refuse_first(~leaf & ~np.isfinite(thr), lambda i: f"Tree.threshold[{i}]: expected a finite threshold at a "
                  f"split, got {thr[i]}")
    _refuse_first(~((ml >= 0) & (ml <= 1)), lambda i: f"Tree.missing_left[{i}]: expected a share in [0, 1], "
                  f"got {ml[i]}")
    val = np.asarray(tree.value, np.float64)
    _refuse_first(~np.all(np.isfinite(val) & (val >= 0), axis=1), lambda i: f"Tree.value[{i}]: expected finite "
                  f"class weights >= 0, got {val[i].tolist()}")
    with np.errstate(over="ignore"):
        tot = val.sum(axis=1)
    _refuse_first(leaf & ~(np.isfinite(tot) & (tot > MIN_LEAF_WEIGHT)), lambda i: f"Tree.value[{i}]: a leaf needs "
                  f"a finite total class weight > {MIN_LEAF_WEIGHT} (its P(a|s)), got {tot[i]}")
    if tree.max_depth > MAX_DEPTH:  # after the structure checks: depth is defined on a valid tree
        raise ValueError(f"Tree: depth {tree.max_depth}, more than the {MAX_DEPTH} a controller's tree may have "
                         "(MAX_DEPTH)")
    return tree


def tree_to_json(tree: Tree) -> str:
    return json.dumps(tree_to_dict(tree))


def tree_from_json(s: str) -> Tree:
    return tree_from_dict(json.loads(s))
