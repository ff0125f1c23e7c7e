"""Learners behind one interface that yields P(a|s): (n, 8) class probabilities.

The paper (section II-D) uses Weka's J48 and compares it with Support Vector Machines,
Locally Weighted Regression and AdaBoost. Here:

========  ===========================================================================
kind      model
========  ===========================================================================
j48       :func:`cloning.learn.j48.fit_j48` (Weka J48 -C 0.25 -M 2 port) -> :class:`Tree`;
          unknown values by fractional instances (``missing="fractional"``)
cart      scikit-learn ``DecisionTreeClassifier`` with its native missing-value
          support, converted to the same :class:`Tree` arrays; an unknown value goes to
          the child sklearn's ``missing_go_to_left`` names (``missing="one_side"``)
svm       ``SimpleImputer(median) -> StandardScaler -> SVC(rbf)`` with Platt scaling
          by 5-fold CV (``CalibratedClassifierCV(method="sigmoid", ensemble=False)``,
          what ``SVC(probability=True)`` did before its deprecation in sklearn 1.9)
knn       ``SimpleImputer(median) -> StandardScaler -> KNeighborsClassifier(k=10,
          weights="distance")``: the stand-in for the paper's locally weighted
          regression (a distance-weighted vote of the nearest training examples; LWR
          is a regressor, and for 8 classes its kernel-weighted local estimate of the
          class indicator is this vote with an inverse-distance kernel)
adaboost  ``SimpleImputer(median, add_indicator) -> AdaBoostClassifier`` over depth-3
          ``DecisionTreeClassifier`` (sklearn's AdaBoost does not accept NaN)
========  ===========================================================================

The class set is fixed to ``n_classes`` (8 actions) even when some are absent from the
training data: absent classes get probability 0. Only the tree learners (j48, cart)
can be exported to the onboard runtime (:mod:`cloning.deploy.export`), whose evaluator is
:func:`cloning.core.tree.predict_proba`; their :meth:`Model.predict_proba` uses that same
evaluator, so the learner and the runtime agree by construction.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from cloning.core.tree import Tree
from cloning.core.tree import predict_proba as tree_predict_proba
from cloning.learn.j48 import J48Config, fit_j48, laplace_leaves

__all__ = ["LEARNERS", "Model", "fit_learner", "with_laplace", "sklearn_tree_to_tree", "N_CLASSES"]

N_CLASSES = 8
LEARNERS = ("j48", "cart", "svm", "knn", "adaboost")
TREE_LEARNERS = ("j48", "cart")


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A fitted learner.

    kind: one of :data:`LEARNERS`. n_classes: fixed class count. options: the settings
    it was fitted with (JSON-able). tree: the :class:`Tree` (j48, cart) or None.
    missing: the tree's missing-value mode ("fractional" | "one_side") or None.
    estimator: the fitted sklearn object (svm, knn, adaboost; cart keeps its original
    for reference) or None. classes: (k,) int the classes seen in training.
    """

    kind: str
    n_classes: int
    options: dict
    tree: Tree | None = None
    missing: str | None = None
    estimator: Any = None
    classes: tuple[int, ...] = ()
    n_features: int = 0

    @property
    def exportable(self) -> bool:
        return self.tree is not None

    def predict_proba(self, X) -> np.ndarray:
        """P(a|s): X (n, d) float, NaN = unknown -> (n, n_classes) float64, rows sum to 1."""
        X = _check_X(X, self.n_features)
        if self.tree is not None:
            p = np.asarray(tree_predict_proba(self.tree, X, np, self.missing), np.float64)
        elif len(self.classes) == 1:
            p = np.zeros((X.shape[0], self.n_classes))
            p[:, self.classes[0]] = 1.0
        else:
            p = np.zeros((X.shape[0], self.n_classes))
            p[:, list(self.classes)] = self.estimator.predict_proba(X)
        s = p.sum(axis=1, keepdims=True)
        # a zero row (an empty J48 leaf) stays uniform rather than undefined
        return np.where(s > 0, p / np.where(s > 0, s, 1.0), 1.0 / self.n_classes)

    def predict(self, X) -> np.ndarray:
        """First most probable class: (n,) int."""
        return np.argmax(self.predict_proba(X), axis=1)


def _check_X(X, d: int | None = None) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X: expected shape (n, d), got {X.shape}")
    if d and X.shape[1] != d:
        raise ValueError(f"X: expected {d} features, got {X.shape[1]}")
    if np.isinf(X).any():
        raise ValueError("X: infinite values are not allowed (use NaN for unknown)")
    return X


def _defaults(kind: str) -> dict:
    return {
        "j48": {"confidence": 0.25, "min_num_obj": 2},
        "cart": {"min_samples_leaf": 2, "criterion": "gini", "max_depth": None},
        "svm": {"C": 1.0, "gamma": "scale"},
        "knn": {"n_neighbors": 10},
        "adaboost": {"n_estimators": 50, "max_depth": 3, "learning_rate": 1.0},
    }[kind]


# options a kind also accepts beyond its defaults; recorded in Model.options only when
# given, so the model files of fits without them are unchanged
_EXTRA_OPTIONS = {"j48": ("laplace",)}  # laplace: Weka J48 -A (J48Config.laplace)


def with_laplace(model: Model) -> Model:
    """The same J48 fit with Weka's Laplace leaves (``-A``), as ``fit_learner("j48", ...,
    laplace=True)`` gives it: ``-A`` changes the leaves' estimates only, not the tree, so
    no second fit is needed."""
    if model.kind != "j48":
        raise ValueError(f"model: Laplace leaves are J48's option (-A), not {model.kind!r}'s")
    if model.options.get("laplace"):
        return model
    return dataclasses.replace(model, tree=laplace_leaves(model.tree), options={**model.options, "laplace": True})


def fit_learner(kind: str, X, y, *, n_classes: int = N_CLASSES, seed: int = 0, sample_weight=None,
                feature_names: Sequence[str] | None = None, units: Sequence[str] | None = None,
                class_names: Sequence[str] | None = None, **options) -> Model:
    """Fit learner ``kind`` on X (n, d) float (NaN = unknown), y (n,) int in [0, n_classes).

    ``options`` override the kind's defaults (see :func:`_defaults`; j48 also takes
    ``laplace``, Weka's -A, default off); ``seed`` fixes any randomness (CART
    tie-breaking, SVC's Platt CV, AdaBoost). Returns a :class:`Model`.
    """
    if kind not in LEARNERS:
        raise ValueError(f"kind: unknown learner {kind!r}; expected one of {LEARNERS}")
    X = _check_X(X)
    y = np.asarray(y)
    if y.shape != (X.shape[0],):
        raise ValueError(f"y: expected shape ({X.shape[0]},), got {y.shape}")
    y = y.astype(np.int64)
    if X.shape[0] == 0 or y.min() < 0 or y.max() >= n_classes:
        raise ValueError(f"y: expected class ids in [0, {n_classes}) and at least one row")
    accepted = {*_defaults(kind), *_EXTRA_OPTIONS.get(kind, ())}
    unknown = set(options) - accepted
    if unknown:
        raise ValueError(f"{kind}: unknown options {sorted(unknown)}; expected some of {sorted(accepted)}")
    opts = {**_defaults(kind), **options}
    classes = tuple(int(c) for c in np.unique(y))
    if class_names is None:
        try:
            from emu_mjx.robot import ACTION_NAMES

            class_names = ACTION_NAMES if n_classes == len(ACTION_NAMES) else None
        except ImportError:  # pragma: no cover
            class_names = None
    common = dict(kind=kind, n_classes=n_classes, options={**opts, "seed": seed}, classes=classes,
                  n_features=X.shape[1])

    if kind == "j48":
        cfg = J48Config(confidence=opts["confidence"], min_num_obj=opts["min_num_obj"],
                        laplace=bool(opts.get("laplace", False)))
        tree = fit_j48(X, y, n_classes, sample_weight=sample_weight, config=cfg, feature_names=feature_names,
                       units=units, class_names=class_names)
        return Model(tree=tree, missing="fractional", **common)

    from sklearn.tree import DecisionTreeClassifier

    if kind == "cart":
        est = DecisionTreeClassifier(min_samples_leaf=opts["min_samples_leaf"], criterion=opts["criterion"],
                                     max_depth=opts["max_depth"], random_state=seed)
        est.fit(X, y, sample_weight=sample_weight)
        tree = sklearn_tree_to_tree(est, n_classes, feature_names=feature_names, units=units,
                                    class_names=class_names)
        return Model(tree=tree, missing="one_side", estimator=est, **common)

    if len(classes) == 1:  # sklearn's SVC cannot fit one class; the answer is constant anyway
        return Model(**common)

    from sklearn.impute import SimpleImputer
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    imp = SimpleImputer(strategy="median", keep_empty_features=True)
    if kind == "svm":
        from sklearn.calibration import CalibratedClassifierCV
        from sklearn.svm import SVC

        n_min = int(np.bincount(y).astype(float)[list(classes)].min())
        if n_min < 2:
            raise ValueError("svm: Platt scaling needs at least 2 examples of every class present; "
                             f"class counts {np.bincount(y, minlength=n_classes).tolist()}")
        # = SVC(probability=True), deprecated in sklearn 1.9: Platt scaling by internal CV
        svc = CalibratedClassifierCV(SVC(C=opts["C"], gamma=opts["gamma"], random_state=seed),
                                     method="sigmoid", cv=min(5, n_min), ensemble=False)
        est = make_pipeline(imp, StandardScaler(), svc)
        est.fit(X, y, calibratedclassifiercv__sample_weight=sample_weight)
    elif kind == "knn":
        from sklearn.neighbors import KNeighborsClassifier

        k = int(min(opts["n_neighbors"], X.shape[0]))
        est = make_pipeline(imp, StandardScaler(), KNeighborsClassifier(n_neighbors=k, weights="distance"))
        if sample_weight is not None:
            raise ValueError("knn: sample_weight is not supported")
        est.fit(X, y)
    else:  # adaboost
        from sklearn.ensemble import AdaBoostClassifier

        imp = SimpleImputer(strategy="median", add_indicator=True, keep_empty_features=True)
        est = make_pipeline(imp, AdaBoostClassifier(
            estimator=DecisionTreeClassifier(max_depth=opts["max_depth"], random_state=seed),
            n_estimators=opts["n_estimators"], learning_rate=opts["learning_rate"], random_state=seed))
        est.fit(X, y, adaboostclassifier__sample_weight=sample_weight)
    return Model(estimator=est, **common)


def sklearn_tree_to_tree(est, n_classes: int = N_CLASSES, feature_names=None, units=None,
                         class_names=None) -> Tree:
    """A fitted ``DecisionTreeClassifier`` as :class:`Tree` arrays (evaluate with
    ``missing="one_side"``).

    - sklearn stores nodes in depth-first pre-order, so parents come first as Tree needs.
    - sklearn goes left when ``float32(x) <= threshold`` (it casts X to float32; thresholds
      are float64 midpoints). The threshold is stored as the largest float32 value
      <= sklearn's, so ``x <= t`` decides identically for every float32 x, in float32 or
      float64 arithmetic (the runtime's features are float32).
    - an unknown value goes to the side ``tree_.missing_go_to_left`` names; Tree's
      ``missing_left`` is 1.0 or 0.0 (``one_side`` sends it to the side with >= 0.5).
      sklearn's "known values left, unknown right" splits (threshold +inf) get the
      largest float32 as threshold.
    - ``value`` = class weights: sklearn's per-node class fractions times the node's
      weighted sample count, spread onto all ``n_classes`` columns via ``classes_``.
    """
    t = est.tree_
    n = t.node_count
    left = t.children_left.astype(np.int32)
    right = t.children_right.astype(np.int32)
    leaf = left < 0
    parent = np.zeros(n, np.int32)
    parent[left[~leaf]] = np.flatnonzero(~leaf)
    parent[right[~leaf]] = np.flatnonzero(~leaf)
    # a "missing vs known" split has threshold +inf (every known value goes left); the
    # largest float32 decides the same for every finite input and is valid JSON
    thr = np.where(np.isposinf(t.threshold), float(np.finfo(np.float32).max), t.threshold)
    thr32 = thr.astype(np.float32)
    over = thr32.astype(np.float64) > thr
    thr32[over] = np.nextafter(thr32[over], np.float32(-np.inf))
    threshold = np.where(leaf, np.nan, thr32.astype(np.float64))
    mgl = getattr(t, "missing_go_to_left", None)
    if mgl is None:  # pragma: no cover - sklearn < 1.3 has no missing-value support
        mgl = np.ones(n, np.uint8)
    missing_left = np.where(leaf, 0.5, np.asarray(mgl, np.float64))
    v = np.asarray(t.value[:, 0, :], np.float64)
    v = v / np.maximum(v.sum(axis=1, keepdims=True), 1e-300) * t.weighted_n_node_samples[:, None]
    value = np.zeros((n, n_classes))
    value[:, np.asarray(est.classes_, dtype=np.int64)] = v
    return Tree(
        feature=np.where(leaf, -1, t.feature).astype(np.int32),
        threshold=threshold,
        left=np.where(leaf, -1, left).astype(np.int32),
        right=np.where(leaf, -1, right).astype(np.int32),
        parent=parent,
        missing_left=missing_left,
        value=value,
        n_features=int(est.n_features_in_),
        feature_names=None if feature_names is None else tuple(feature_names),
        units=None if units is None else tuple(units),
        class_names=None if class_names is None else tuple(class_names),
    )
