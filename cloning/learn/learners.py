"""Learners behind one interface that yields P(a|s): (n, 8) class probabilities, and the
registry they are found in.

The paper (section II-D) uses Weka's J48 and compares it with Support Vector Machines,
Locally Weighted Regression and AdaBoost. Here:

========  ===========================================================================
kind      model
========  ===========================================================================
j48       :class:`cloning.learn.j48_estimator.J48Classifier` (the scikit-learn estimator of
          :func:`cloning.learn.j48.fit_j48`, Weka J48 -C 0.25 -M 2 port) -> :class:`Tree`;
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
mlp       :func:`cloning.learn.neural.fit_mlp` -> :class:`cloning.learn.neural.MLPPolicy`
          (registered by `cloning.learn.neural`)
========  ===========================================================================

The class set is fixed to ``n_classes`` (8 actions) even when some are absent from the
training data: absent classes get probability 0 (the MLP: a small one). The learners
registered ``LearnerSpec.exportable`` (j48, cart, mlp) can be exported to the onboard runtime
(:mod:`cloning.deploy.export`): the trees with the evaluator :func:`cloning.core.tree.predict_proba`,
the MLP with :func:`cloning.core.policy_net.net_proba`; their ``predict_proba`` uses that same
function, so the learner and the runtime agree by construction.

Registry. :data:`LEARNERS` maps each learner's name to its :class:`LearnerSpec` (label,
default hyper-parameters, fit function, exportable, ...); :func:`fit_learner` looks the
name up there, validates the examples and the options once for every learner, and hands
the fit function a :class:`FitRequest`. A new learner is one module that defines its fit
function and calls :func:`register_learner` at import, imported by
``cloning/learn/__init__.py`` (docs/extending.md, "A new learner"). Every registered
learner must pass tests/cloning/learn/test_learner_checks.py.
"""

from __future__ import annotations

import copy
import dataclasses
import types
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from cloning.core.tree import Tree, num_leaves
from cloning.core.tree import predict_proba as tree_predict_proba
from cloning.learn.j48 import J48Config, laplace_leaves

__all__ = ["LEARNERS", "TREE_LEARNERS", "N_CLASSES", "FitRequest", "LearnerSpec", "Model", "check_features",
           "exportable_learners", "fit_learner", "J48_OPTIONS", "learner_spec", "register_learner", "unregister_learner",
           "sklearn_tree_to_tree", "with_laplace"]

N_CLASSES = 8
J48_OPTIONS = tuple(f.name for f in dataclasses.fields(J48Config))  # j48's options: J48Config's fields


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A fitted learner.

    kind: a name of :data:`LEARNERS`. n_classes: fixed class count. options: the settings
    it was fitted with (JSON-able). tree: the :class:`Tree` (j48, cart) or None.
    missing: the tree's missing-value mode ("fractional" | "one_side") or None.
    estimator: the fitted sklearn object (svm, knn, adaboost; j48 keeps its
    `J48Classifier` and cart its original, whose trees ``tree`` is) or None. classes: (k,) int the classes seen in training.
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
        X = check_features(X, self.n_features)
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


def check_features(X, d: int | None = None) -> np.ndarray:
    """X as an (n, d) float64 array of feature rows (NaN = unknown), or ValueError naming
    what is wrong: not two-dimensional, not ``d`` columns (when ``d`` is given and not 0),
    or an infinite value. Every learner's fit and predict check their rows with it."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X: expected shape (n, d), got {X.shape}")
    if d and X.shape[1] != d:
        raise ValueError(f"X: expected {d} features, got {X.shape[1]}")
    if np.isinf(X).any():
        raise ValueError("X: infinite values are not allowed (use NaN for unknown)")
    return X


# ------------------------------------------------------------------------------ registry


@dataclasses.dataclass(frozen=True)
class FitRequest:
    """What :func:`fit_learner` hands a learner's fit function, checked.

    kind: the learner's name. X: (n, d) float64 (NaN = unknown, no inf). y: (n,) int64 in
    [0, n_classes), n >= 1. options: the learner's defaults updated by the caller's
    options (only names the learner accepts). n_classes: fixed class count (8 actions).
    seed: of any randomness. sample_weight: (n,) or None, as the caller gave it.
    feature_names, units, class_names: for the model's tree, or None.
    """

    kind: str
    X: np.ndarray
    y: np.ndarray
    options: dict
    n_classes: int = N_CLASSES
    seed: int = 0
    sample_weight: Any = None
    feature_names: Sequence[str] | None = None
    units: Sequence[str] | None = None
    class_names: Sequence[str] | None = None

    @property
    def classes(self) -> tuple[int, ...]:
        """The classes present in y, ascending."""
        return tuple(int(c) for c in np.unique(self.y))

    def model(self, **parts) -> Model:
        """A :class:`Model` of this request (kind, n_classes, options with the seed, classes,
        n_features) with ``parts`` (tree, missing, estimator)."""
        return Model(kind=self.kind, n_classes=self.n_classes, options={**self.options, "seed": self.seed},
                     classes=self.classes, n_features=self.X.shape[1], **parts)


@dataclasses.dataclass(frozen=True)
class LearnerSpec:
    """One learner of the registry :data:`LEARNERS`.

    name: its key (``fit_learner(name, ...)``, ``emu compare --learners``, a model's
    ``kind``). label: its name in reports ("CART"). defaults: its hyper-parameters and
    their default values (read-only mapping). fit: ``fit(FitRequest) -> model``, a model
    with ``predict_proba(X (n, d)) -> (n, n_classes)`` rows summing to 1 (refusing rows of
    another width with ValueError), ``predict(X) -> (n,)`` int, ``n_features``, ``kind``,
    ``options`` and ``exportable``; equal requests must give equal models.
    extra_options: options accepted beyond the defaults, recorded in the model's options
    only when given (j48: ``laplace`` and J48Config's other fields). exportable: `cloning.deploy.export` ships
    its models to the numpy-only runtime (a :class:`Tree`: j48, cart; a `cloning.core.policy_net.PolicyNet`: mlp). min_class_examples: the fewest
    examples of each present class it can fit (svm: 2, Platt scaling's cross-validation);
    `emu compare` leaves rarer classes out for it. describe_size: ``(model, n_examples) ->
    str``, the fitted model's size for reports ("57 leaves"); None: "-".
    """

    name: str
    label: str
    defaults: Mapping[str, Any]
    fit: Callable[[FitRequest], Any]
    extra_options: tuple[str, ...] = ()
    exportable: bool = False
    min_class_examples: int = 1
    describe_size: Callable[[Any, int], str] | None = None

    def __post_init__(self):
        for field in ("name", "label"):
            v = getattr(self, field)
            if not isinstance(v, str) or not v.strip():
                raise ValueError(f"LearnerSpec.{field}: expected a non-empty string, got {v!r}")
        if not callable(self.fit):
            raise ValueError(f"LearnerSpec.fit: expected a function of a FitRequest, got {self.fit!r}")
        if not isinstance(self.min_class_examples, int) or self.min_class_examples < 1:
            raise ValueError(f"LearnerSpec.min_class_examples: expected an integer >= 1, got {self.min_class_examples!r}")
        object.__setattr__(self, "defaults", types.MappingProxyType(dict(self.defaults)))
        object.__setattr__(self, "extra_options", tuple(self.extra_options))

    @property
    def options(self) -> tuple[str, ...]:
        """Every option name it accepts: its defaults' names, then ``extra_options``."""
        return (*self.defaults, *self.extra_options)

    def size_of(self, model, n_examples: int) -> str:
        """``describe_size(model, n_examples)``, or "-" without one."""
        return "-" if self.describe_size is None else self.describe_size(model, n_examples)


LEARNERS: dict[str, LearnerSpec] = {}


def register_learner(spec: LearnerSpec, *, replace: bool = False) -> LearnerSpec:
    """Add ``spec`` to :data:`LEARNERS` under ``spec.name`` (ValueError if that name is taken,
    unless ``replace``); returns it."""
    if not isinstance(spec, LearnerSpec):
        raise ValueError(f"register_learner: expected a LearnerSpec, got {type(spec).__name__}")
    if spec.name in LEARNERS and not replace:
        raise ValueError(f"register_learner: a learner {spec.name!r} is registered already (replace=True to replace it)")
    LEARNERS[spec.name] = spec
    return spec


def unregister_learner(name: str) -> LearnerSpec:
    """Remove the learner ``name`` from :data:`LEARNERS` and return its spec."""
    learner_spec(name)
    return LEARNERS.pop(name)


def learner_spec(name: str) -> LearnerSpec:
    """The registered learner ``name``; ValueError naming the registered ones otherwise."""
    if name not in LEARNERS:
        raise ValueError(f"kind: unknown learner {name!r}; expected one of {tuple(LEARNERS)}")
    return LEARNERS[name]


def exportable_learners() -> tuple[str, ...]:
    """The names of the registered learners whose models export to the onboard runtime."""
    return tuple(k for k, s in LEARNERS.items() if s.exportable)


def fit_learner(kind: str, X, y, *, n_classes: int = N_CLASSES, seed: int = 0, sample_weight=None,
                feature_names: Sequence[str] | None = None, units: Sequence[str] | None = None,
                class_names: Sequence[str] | None = None, **options):
    """Fit learner ``kind`` on X (n, d) float (NaN = unknown), y (n,) int in [0, n_classes).

    ``options`` override the kind's defaults (``LEARNERS[kind].defaults``; j48 also takes
    the other fields of `J48Config`: ``laplace``, Weka's -A, default off, ``prune``, ...); ``seed`` fixes any randomness (CART
    tie-breaking, SVC's Platt CV, AdaBoost, the MLP). Returns the learner's model: a
    :class:`Model` (j48, cart, svm, knn, adaboost) or a `cloning.learn.neural.MLPPolicy`.
    """
    spec = learner_spec(kind)
    X = check_features(X)
    y = np.asarray(y)
    if y.shape != (X.shape[0],):
        raise ValueError(f"y: expected shape ({X.shape[0]},), got {y.shape}")
    y = y.astype(np.int64)
    if X.shape[0] == 0 or y.min() < 0 or y.max() >= n_classes:
        raise ValueError(f"y: expected class ids in [0, {n_classes}) and at least one row")
    unknown = set(options) - set(spec.options)
    if unknown:
        raise ValueError(f"{kind}: unknown options {sorted(unknown)}; expected some of {sorted(spec.options)}")
    if class_names is None:
        try:
            from emu_mjx.robot import ACTION_NAMES

            class_names = ACTION_NAMES if n_classes == len(ACTION_NAMES) else None
        except ImportError:  # pragma: no cover
            class_names = None
    return spec.fit(FitRequest(kind, X, y, {**spec.defaults, **options}, n_classes, seed, sample_weight,
                               feature_names, units, class_names))


def with_laplace(model: Model) -> Model:
    """The same J48 fit with Weka's Laplace leaves (``-A``), as ``fit_learner("j48", ...,
    laplace=True)`` gives it: ``-A`` changes the leaves' estimates only, not the tree, so
    no second fit is needed."""
    if model.kind != "j48":
        raise ValueError(f"model: Laplace leaves are J48's option (-A), not {model.kind!r}'s")
    if model.options.get("laplace"):
        return model
    tree, est = laplace_leaves(model.tree), model.estimator
    if est is not None:  # the J48Classifier as a laplace=True fit leaves it
        est = copy.copy(est).set_params(laplace=True)
        est.tree_ = tree
    return dataclasses.replace(model, tree=tree, estimator=est, options={**model.options, "laplace": True})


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


# ------------------------------------------------------------------------------ the built-in learners


def _fit_j48(req: FitRequest) -> Model:
    """Through :class:`J48Classifier` with the fixed class set 0..n_classes-1 (so K = n_classes
    enters Weka's minSplit rule, and class id = column of P(a|s))."""
    from cloning.learn.j48_estimator import J48Classifier

    est = J48Classifier(classes=np.arange(req.n_classes), **{k: req.options[k] for k in J48_OPTIONS if k in req.options})
    est.fit(req.X, req.y, req.sample_weight, feature_names=req.feature_names, units=req.units,
            class_names=req.class_names)
    return req.model(tree=est.tree_, missing="fractional", estimator=est)


def _fit_cart(req: FitRequest) -> Model:
    from sklearn.tree import DecisionTreeClassifier

    o = req.options
    est = DecisionTreeClassifier(min_samples_leaf=o["min_samples_leaf"], criterion=o["criterion"],
                                 max_depth=o["max_depth"], random_state=req.seed)
    est.fit(req.X, req.y, sample_weight=req.sample_weight)
    tree = sklearn_tree_to_tree(est, req.n_classes, feature_names=req.feature_names, units=req.units,
                                class_names=req.class_names)
    return req.model(tree=tree, missing="one_side", estimator=est)


def _median_imputer(**kw):
    from sklearn.impute import SimpleImputer

    return SimpleImputer(strategy="median", keep_empty_features=True, **kw)


def _fit_svm(req: FitRequest) -> Model:
    if len(req.classes) == 1:  # sklearn's SVC cannot fit one class; the answer is constant anyway
        return req.model()
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    X, y, o = req.X, req.y, req.options
    n_min = int(np.bincount(y).astype(float)[list(req.classes)].min())
    if n_min < 2:
        raise ValueError("svm: Platt scaling needs at least 2 examples of every class present; "
                         f"class counts {np.bincount(y, minlength=req.n_classes).tolist()}")
    # = SVC(probability=True), deprecated in sklearn 1.9: Platt scaling by internal CV
    svc = CalibratedClassifierCV(SVC(C=o["C"], gamma=o["gamma"], random_state=req.seed),
                                 method="sigmoid", cv=min(5, n_min), ensemble=False)
    est = make_pipeline(_median_imputer(), StandardScaler(), svc)
    est.fit(X, y, calibratedclassifiercv__sample_weight=req.sample_weight)
    return req.model(estimator=est)


def _fit_knn(req: FitRequest) -> Model:
    if len(req.classes) == 1:  # the answer is constant
        return req.model()
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    k = int(min(req.options["n_neighbors"], req.X.shape[0]))
    est = make_pipeline(_median_imputer(), StandardScaler(), KNeighborsClassifier(n_neighbors=k, weights="distance"))
    if req.sample_weight is not None:
        raise ValueError("knn: sample_weight is not supported")
    est.fit(req.X, req.y)
    return req.model(estimator=est)


def _fit_adaboost(req: FitRequest) -> Model:
    if len(req.classes) == 1:  # the answer is constant
        return req.model()
    from sklearn.ensemble import AdaBoostClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.tree import DecisionTreeClassifier

    o = req.options
    est = make_pipeline(_median_imputer(add_indicator=True), AdaBoostClassifier(
        estimator=DecisionTreeClassifier(max_depth=o["max_depth"], random_state=req.seed),
        n_estimators=o["n_estimators"], learning_rate=o["learning_rate"], random_state=req.seed))
    est.fit(req.X, req.y, adaboostclassifier__sample_weight=req.sample_weight)
    return req.model(estimator=est)


def _leaves(model: Model, n_examples: int) -> str:
    return f"{int(num_leaves(model.tree))} leaves"


def _support_vectors(model: Model, n_examples: int) -> str:
    if model.estimator is None:
        return "constant (one class)"
    svc = model.estimator[-1].calibrated_classifiers_[0].estimator
    return f"{int(svc.n_support_.sum()):,} support vectors"


def _stored_examples(model: Model, n_examples: int) -> str:
    return f"{n_examples:,} stored examples"


def _boosted_trees(model: Model, n_examples: int) -> str:
    if model.estimator is None:
        return "constant (one class)"
    return f"{len(model.estimator[-1].estimators_)} trees of depth <= {model.options['max_depth']}"


for _spec in (
    # J48Config's defaults; its other fields (laplace: Weka's -A, prune, ...) only when given
    LearnerSpec("j48", "J48", {"confidence": J48Config.confidence, "min_num_obj": J48Config.min_num_obj}, _fit_j48,
                extra_options=tuple(k for k in J48_OPTIONS if k not in ("confidence", "min_num_obj")),
                exportable=True, describe_size=_leaves),
    LearnerSpec("cart", "CART", {"min_samples_leaf": 2, "criterion": "gini", "max_depth": None}, _fit_cart,
                exportable=True, describe_size=_leaves),
    LearnerSpec("svm", "SVM", {"C": 1.0, "gamma": "scale"}, _fit_svm, min_class_examples=2,
                describe_size=_support_vectors),
    LearnerSpec("knn", "kNN (LWR)", {"n_neighbors": 10}, _fit_knn, describe_size=_stored_examples),
    LearnerSpec("adaboost", "AdaBoost", {"n_estimators": 50, "max_depth": 3, "learning_rate": 1.0}, _fit_adaboost,
                describe_size=_boosted_trees),
):
    register_learner(_spec)
del _spec

TREE_LEARNERS = exportable_learners()  # the built-in tree learners (j48, cart); the MLP registers after them
