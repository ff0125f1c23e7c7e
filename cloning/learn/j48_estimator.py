"""`J48Classifier`: Weka's J48 (:func:`cloning.learn.j48.fit_j48`) as a scikit-learn estimator.

It goes wherever a scikit-learn classifier goes (``GridSearchCV``, ``cross_val_score``,
``Pipeline``, ``clone``), and it is what ``fit_learner("j48", ...)`` fits with (the
pipeline's trees). Its parameters are :class:`cloning.learn.j48.J48Config`'s fields, with
that class's defaults (Weka's ``-C 0.25 -M 2``), plus ``classes``:

- ``classes=None``: the classes are those of ``y`` (scikit-learn's convention), K = their
  number. Given (e.g. ``range(8)``, the pipeline's 8 actions): the class set is fixed, a
  class absent from ``y`` gets probability 0, and K = ``len(classes)`` enters Weka's
  minSplit rule as the number of values of the class attribute does.

The fitted tree is ``tree_`` (a :class:`cloning.core.tree.Tree`, evaluated with fractional
unknown values as Weka does); ``predict_proba`` is :func:`cloning.core.tree.predict_proba`
of it, the evaluator the exported runtime runs. NaN is an unknown value (Weka's ``?``).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_is_fitted, validate_data

from cloning.core.tree import Tree
from cloning.core.tree import predict_proba as tree_predict_proba
from cloning.learn.j48 import J48Config, fit_j48

__all__ = ["J48Classifier", "J48_PARAMS"]

J48_PARAMS = tuple(f.name for f in dataclasses.fields(J48Config))  # the estimator's J48 settings


class J48Classifier(ClassifierMixin, BaseEstimator):
    """Weka J48 (C4.5 release 8) on numeric features, as a scikit-learn classifier.

    Parameters (Weka's option in brackets; defaults those of :class:`J48Config`):
      confidence: pruning confidence factor CF, 0 < CF < 1 (<= 0.5 when pruning) [-C].
      min_num_obj: fewest instances (weight) per leaf, >= 1 [-M].
      prune: error-based pruning [not -U]. subtree_raising: [not -S]. collapse: [not -O].
      use_mdl_correction: MDL correction of numeric splits' info gain [not -J].
      split_point_actual_value: thresholds are training values [not -doNotMakeSplitPointActualValue].
      laplace: leaf P(a|s) = (n_a + 1) / (n + K) [-A]; the tree is the same.
      classes: the fixed class labels (k,), or None: those of ``y``.

    Attributes after ``fit``: ``classes_`` (k,) the class labels, ``n_features_in_``,
    ``feature_names_in_`` (when X has column names), ``tree_`` the fitted
    :class:`Tree` (its class ids index ``classes_``).
    """

    def __init__(self, confidence: float = J48Config.confidence, min_num_obj: int = J48Config.min_num_obj,
                 prune: bool = J48Config.prune, subtree_raising: bool = J48Config.subtree_raising,
                 collapse: bool = J48Config.collapse, use_mdl_correction: bool = J48Config.use_mdl_correction,
                 split_point_actual_value: bool = J48Config.split_point_actual_value,
                 laplace: bool = J48Config.laplace, classes: Sequence | None = None):
        self.confidence = confidence
        self.min_num_obj = min_num_obj
        self.prune = prune
        self.subtree_raising = subtree_raising
        self.collapse = collapse
        self.use_mdl_correction = use_mdl_correction
        self.split_point_actual_value = split_point_actual_value
        self.laplace = laplace
        self.classes = classes

    def config(self) -> J48Config:
        """The parameters as a (validated) :class:`J48Config`; ValueError names a bad one."""
        return J48Config(**{k: getattr(self, k) for k in J48_PARAMS})

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = True  # NaN = unknown value, as Weka's "?"
        return tags

    def fit(self, X, y, sample_weight=None, *, feature_names: Sequence[str] | None = None,
            units: Sequence[str] | None = None, class_names: Sequence[str] | None = None) -> "J48Classifier":
        """Grow and prune the tree on X (n, d) float (NaN = unknown), y (n,) class labels,
        sample_weight (n,) >= 0 (None: 1 each).

        feature_names (d,), units (d,), class_names (k,) only name the tree's parts
        (``to_text``, the exported package); feature_names default to X's column names.
        """
        cfg = self.config()
        X, y = validate_data(self, X, y, dtype=np.float64, ensure_all_finite="allow-nan")
        check_classification_targets(y)
        if self.classes is None:
            self.classes_, codes = np.unique(y, return_inverse=True)
        else:
            self.classes_ = np.asarray(self.classes)
            if self.classes_.ndim != 1 or len(np.unique(self.classes_)) != len(self.classes_) or not len(self.classes_):
                raise ValueError(f"classes: expected distinct class labels, got {self.classes!r}")
            codes = _class_codes(self.classes_, y)
        if sample_weight is not None:  # fit_j48 checks its shape and values
            sample_weight = np.asarray(sample_weight, dtype=np.float64)
            if sample_weight.size and not np.any(sample_weight):
                raise ValueError("sample_weight: every weight is zero; at least one must be positive")
        if feature_names is None and hasattr(self, "feature_names_in_"):
            feature_names = [str(c) for c in self.feature_names_in_]
        self.tree_: Tree = fit_j48(X, codes, len(self.classes_), sample_weight=sample_weight, config=cfg,
                                   feature_names=feature_names, units=units, class_names=class_names)
        return self

    def predict_proba(self, X) -> np.ndarray:
        """P(class | row): X (n, d) float, NaN = unknown -> (n, k) float64, rows sum to 1,
        columns in ``classes_`` order. A row that reaches only empty leaves is uniform."""
        check_is_fitted(self, "tree_")
        X = validate_data(self, X, reset=False, dtype=np.float64, ensure_all_finite="allow-nan")
        p = np.asarray(tree_predict_proba(self.tree_, X, np, "fractional"), np.float64)
        s = p.sum(axis=1, keepdims=True)
        return np.where(s > 0, p / np.where(s > 0, s, 1.0), 1.0 / p.shape[1])

    def predict(self, X) -> np.ndarray:
        """The first most probable class of each row: (n,) labels of ``classes_``."""
        check_is_fitted(self, "tree_")
        return self.classes_[np.argmax(self.predict_proba(X), axis=1)]


def _class_codes(classes: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(n,) int64 index of each label of y in `classes`; ValueError naming labels not in it."""
    order = np.argsort(classes, kind="stable")
    pos = np.clip(np.searchsorted(classes[order], y), 0, len(classes) - 1)
    codes = order[pos]
    bad = classes[codes] != y
    if np.any(bad):
        raise ValueError(f"y: labels {np.unique(y[bad])[:5].tolist()} are not in classes {classes.tolist()}")
    return codes.astype(np.int64)
