"""Learners: each learns a simple synthetic problem; P(a|s) is (n, 8) and sums to 1;
the CART -> Tree conversion reproduces sklearn exactly (NaN included)."""

import numpy as np
import pytest

from cloning.core.tree import predict_proba
from cloning.learn.learners import LEARNERS, Model, fit_learner, sklearn_tree_to_tree

# the learners of one `Model` (the paper's): absent classes get exactly 0, one class is
# certain (the MLP gives them a small probability: tests/cloning/learn/test_neural.py);
# what every registered learner must do: test_learner_checks.py
MODEL_LEARNERS = ("j48", "cart", "svm", "knn", "adaboost")


def problem(n, seed, nan_frac=0.05):
    """3 of 8 classes (quadrant rule on two informative features, 3 noise features)."""
    g = np.random.default_rng(seed)
    X = g.normal(size=(n, 5)).astype(np.float32)
    y = np.where(X[:, 0] > 0.3, 5, np.where(X[:, 1] > 0, 1, 6))
    Xm = X.copy()
    Xm[g.random(X.shape) < nan_frac] = np.nan
    return Xm, y


@pytest.fixture(scope="module")
def data():
    return problem(600, 0), problem(300, 1, nan_frac=0.0)


@pytest.mark.parametrize("kind", MODEL_LEARNERS)
def test_learner_learns_and_yields_eight_class_probabilities(kind, data):
    (X, y), (Xt, yt) = data
    m = fit_learner(kind, X, y, seed=0)
    assert isinstance(m, Model) and kind in LEARNERS
    p = m.predict_proba(Xt)
    assert p.shape == (len(Xt), 8)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(p >= 0)
    absent = [c for c in range(8) if c not in (1, 5, 6)]
    assert np.all(p[:, absent] == 0)
    acc = np.mean(m.predict(Xt) == yt)
    assert acc > 0.85, (kind, acc)
    # NaN rows are answered too
    pn = m.predict_proba(np.full((3, 5), np.nan))
    assert pn.shape == (3, 8) and np.allclose(pn.sum(axis=1), 1)


def test_cart_tree_arrays_reproduce_sklearn_with_missing_values():
    X, y = problem(800, 2, nan_frac=0.15)
    X[:, 4] = np.nan_to_num(X[:, 4])  # a feature never missing in training ...
    m = fit_learner("cart", X, y, seed=3, min_samples_leaf=1)
    Xt, _ = problem(500, 4, nan_frac=0.3)  # ... but missing at test time
    want = m.estimator.predict_proba(Xt)
    got = predict_proba(m.tree, Xt, np, "one_side")
    np.testing.assert_allclose(got[:, m.estimator.classes_], want, atol=1e-12)
    # float32 evaluation (the runtime's dtype) and thresholds hit exactly at training values
    got32 = np.asarray(predict_proba(m.tree, X.astype(np.float32), np, "one_side"))
    np.testing.assert_allclose(got32[:, m.estimator.classes_], m.estimator.predict_proba(X), atol=1e-6)


def test_j48_model_is_its_tree(data):
    (X, y), (Xt, _) = data
    m = fit_learner("j48", X, y)
    assert m.exportable and m.missing == "fractional" and m.tree.class_names[1] == "forward"
    np.testing.assert_allclose(m.predict_proba(Xt), predict_proba(m.tree, Xt, np, "fractional"))


def test_one_class_and_bad_input():
    X, _ = problem(50, 5)
    y = np.full(50, 2)
    for kind in MODEL_LEARNERS:
        p = fit_learner(kind, X, y).predict_proba(X[:4])
        assert np.all(p[:, 2] == 1)
    with pytest.raises(ValueError, match="unknown learner"):
        fit_learner("c5", X, y)
    with pytest.raises(ValueError, match="class ids"):
        fit_learner("j48", X, np.full(50, 8))
    with pytest.raises(ValueError, match="unknown options"):
        fit_learner("svm", X, y, kernel="poly")
    with pytest.raises(ValueError, match="features"):
        fit_learner("j48", X, y).predict_proba(X[:, :3])


def test_sklearn_tree_to_tree_direct():
    from sklearn.tree import DecisionTreeClassifier

    X, y = problem(200, 6, nan_frac=0.0)
    est = DecisionTreeClassifier(max_depth=3, random_state=0).fit(X, y)
    t = sklearn_tree_to_tree(est, 8)
    assert t.n_classes == 8 and t.n_nodes == est.tree_.node_count
    np.testing.assert_allclose(t.value.sum(axis=1), est.tree_.weighted_n_node_samples)
