"""J48Classifier (cloning.learn.j48_estimator): scikit-learn's estimator checks, the tree of
Weka's J48 on the weather data, and the same trees as `fit_j48` through `fit_learner`.

References: `sklearn.utils.estimator_checks` (the API), Weka 3.8.7's text of the weather
tree (tests/cloning/learn/test_j48.py), and `fit_j48` itself, the port tested identical
to Weka there (what the pipeline fitted before it went through the estimator)."""

import pickle

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.model_selection import GridSearchCV, cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.estimator_checks import check_estimator, parametrize_with_checks
from test_j48 import WEATHER_NAMES, WEKA_WEATHER_PRUNED, WEKA_WEATHER_UNPRUNED_M1, weather

from cloning.core.tree import decision_path_rules, predict_proba, to_text, tree_to_dict
from cloning.learn import J48Classifier
from cloning.learn.j48 import J48Config, fit_j48
from cloning.learn.learners import J48_OPTIONS, fit_learner, with_laplace

# A fixed class set (the pipeline's 8 actions) gives probabilities for every class, present
# in y or not: by design, so the checks that want one column per class of y cannot pass.
FIXED_CLASSES_FAIL = {
    "check_classifiers_train": "predict_proba has a column for every fixed class, not one per class of y",
    "check_classifiers_classes": "labels outside the fixed classes (the checks' strings) are refused",
}


@parametrize_with_checks([J48Classifier(), J48Classifier(laplace=True, prune=False, min_num_obj=1)])
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


def test_check_estimator_with_the_pipelines_fixed_classes():
    """``check_estimator`` as the pipeline fits (8 fixed classes): every check passes but
    the listed ones, which fail for the reason given (array-API input is sklearn's skip)."""
    res = check_estimator(J48Classifier(classes=np.arange(8)), expected_failed_checks=FIXED_CLASSES_FAIL,
                          on_skip=None)
    status = {}
    for r in res:
        status.setdefault(r["check_name"], set()).add(r["status"])
    assert {k for k, v in status.items() if v != {"passed"}} == {*FIXED_CLASSES_FAIL, "check_array_api_input"}
    assert all(status[k] == {"xfail"} for k in FIXED_CLASSES_FAIL) and len(status) > 40


def _data(n=400, seed=0, K=8, nan=0.1):
    """Tie-heavy rows (n, 9) with NaNs, labels in 0..4 of K classes (some absent), weights."""
    rng = np.random.default_rng(seed)
    X = np.round(rng.normal(size=(n, 9)) * 3) / 3
    y = np.clip(np.floor(X[:, 0] + X[:, 1] * X[:, 2] + rng.normal(size=n) * 0.7) + 2, 0, K - 1).astype(int)
    X[rng.random(X.shape) < nan] = np.nan
    return X, y, rng.choice([0.5, 1.0, 2.0], size=n)


def test_weather_tree_is_wekas():
    X, y = weather()
    labels = np.array(["yes", "no"])[y]
    for est, want in ((J48Classifier(classes=["yes", "no"]), WEKA_WEATHER_PRUNED),
                      (J48Classifier(classes=["yes", "no"], prune=False, min_num_obj=1), WEKA_WEATHER_UNPRUNED_M1)):
        # string labels in Weka's order of the class values (ties go to the first class)
        est.fit(X, labels, feature_names=WEATHER_NAMES, class_names=["yes", "no"])
        assert to_text(est.tree_) == want
        # each row's prediction is the class its leaf prints
        assert list(est.predict(X)) == [decision_path_rules(est.tree_, x)[0]["class"] for x in X]


@pytest.mark.parametrize("options", [{}, {"laplace": True}, {"confidence": 0.1, "min_num_obj": 5},
                                     {"prune": False, "collapse": False, "use_mdl_correction": False}])
def test_fit_learner_j48_fits_through_the_estimator_the_tree_of_fit_j48(options):
    X, y, w = _data()
    names, units = [f"f{i}" for i in range(9)], ["m"] * 9
    m = fit_learner("j48", X.astype(np.float32), y, sample_weight=w, feature_names=names, units=units, **options)
    assert isinstance(m.estimator, J48Classifier) and m.estimator.tree_ is m.tree
    assert list(m.estimator.classes_) == list(range(8)) and m.options == {"confidence": 0.25, "min_num_obj": 2,
                                                                          **options, "seed": 0}
    want = fit_j48(X.astype(np.float32), y, 8, sample_weight=w, config=J48Config(**options), feature_names=names,
                   units=units, class_names=m.tree.class_names)
    assert tree_to_dict(m.tree) == tree_to_dict(want)
    Xt, _, _ = _data(150, seed=1, nan=0.2)
    ref = np.asarray(predict_proba(want, Xt, np, "fractional"))
    s = ref.sum(axis=1, keepdims=True)
    np.testing.assert_array_equal(m.predict_proba(Xt), np.where(s > 0, ref / np.where(s > 0, s, 1), 1 / 8))
    np.testing.assert_array_equal(m.estimator.predict_proba(Xt), m.predict_proba(Xt))
    np.testing.assert_array_equal(m.predict(Xt), m.estimator.predict(Xt))


def test_laplace_of_a_fit_keeps_its_estimator_in_step():
    X, y, _ = _data()
    m = with_laplace(fit_learner("j48", X, y))
    direct = fit_learner("j48", X, y, laplace=True)
    assert m.estimator.laplace and m.estimator.tree_ is m.tree
    np.testing.assert_array_equal(m.estimator.predict_proba(X), direct.estimator.predict_proba(X))
    assert not fit_learner("j48", X, y).estimator.laplace  # the plain fit's estimator is not changed


def test_params_are_j48configs_fields_with_its_defaults():
    est = J48Classifier()
    params = est.get_params()
    assert set(params) == {*J48_OPTIONS, "classes"} and params["classes"] is None
    assert est.config() == J48Config()
    assert est.set_params(confidence=0.1, min_num_obj=4).config() == J48Config(confidence=0.1, min_num_obj=4)
    with pytest.raises(ValueError, match="J48Config.confidence"):
        J48Classifier(confidence=0.9).fit([[0.0], [1.0]], [0, 1])
    with pytest.raises(ValueError, match="not in classes"):
        J48Classifier(classes=[0, 1]).fit([[0.0], [1.0], [2.0]], [0, 1, 2])


def test_in_grid_search_cross_validation_and_a_pipeline():
    from sklearn.datasets import load_iris

    X, y = load_iris(return_X_y=True)
    grid = GridSearchCV(J48Classifier(), {"confidence": [0.05, 0.25], "min_num_obj": [2, 10]}, cv=3).fit(X, y)
    assert set(grid.best_params_) == {"confidence", "min_num_obj"} and 0.85 < grid.best_score_ <= 1
    # each candidate's score is cross_val_score's of those settings, the refit their fit on all rows
    for params, score in zip(grid.cv_results_["params"], grid.cv_results_["mean_test_score"]):
        assert cross_val_score(J48Classifier(**params), X, y, cv=3).mean() == pytest.approx(score, abs=1e-12)
    refit = clone(J48Classifier()).set_params(**grid.best_params_).fit(X, y)
    assert tree_to_dict(grid.best_estimator_.tree_) == tree_to_dict(refit.tree_)
    pipe = make_pipeline(StandardScaler(), J48Classifier()).fit(X, y)
    scaler = StandardScaler().fit(X)
    by_hand = J48Classifier().fit(scaler.transform(X), y)
    np.testing.assert_array_equal(pipe.predict_proba(X), by_hand.predict_proba(scaler.transform(X)))
    assert pickle.loads(pickle.dumps(pipe)).score(X, y) == pipe.score(X, y) > 0.9
