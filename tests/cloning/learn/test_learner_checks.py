"""Conformance checks every registered learner passes, in the manner of scikit-learn's
estimator checks (`sklearn.utils.estimator_checks`): each check is a plain function of a
learner's name, run here for every entry of `LEARNERS` (the MLP included) and for a
learner registered at test time.

A learner must: have a name and a label; fit a small dataset (NaN = unknown) and answer
P(a|s) (n, 8) and labels (n,) in the action range; give the same answer for the same
seed; refuse bad rows, labels and options with a ValueError that says what is wrong; and
either export to the numpy-only runtime, whose decisions are then the learner's, or be
refused by the export, naming the learners that export.
"""

import os

import numpy as np
import pytest

from cloning.core import features as F
from cloning.deploy.export import export_controller
from cloning.evaluate.cloned import load_runtime
from cloning.learn.learners import (
    LEARNERS,
    N_CLASSES,
    FitRequest,
    LearnerSpec,
    fit_learner,
    learner_spec,
    register_learner,
    unregister_learner,
)

EXTRACTOR = "planes_deviations"  # the checks' rows are this extractor's, so a tree of them exports
D = F.extractor(EXTRACTOR).size()
CLASSES = (0, 1, 4, 6)
# settings that make a check's fit quick (the checks test the interface, not the fit), as
# sklearn's _set_checking_parameters does; any other learner runs with its defaults
QUICK = {"mlp": {"hidden": (16,), "epochs": 5}}


def _dataset(n: int, seed: int, nan: float = 0.05):
    """(X (n, D) float32 with a fraction ``nan`` unknown, y (n,) int in CLASSES by a rule on
    features 0 and 1 (every class at least twice, as svm's Platt scaling needs))."""
    g = np.random.default_rng(seed)
    X = g.normal(size=(n, D)).astype(np.float32)
    y = np.asarray(CLASSES)[(X[:, 0] > 0).astype(int) * 2 + (X[:, 1] > 0).astype(int)]
    X[g.random(X.shape) < nan] = np.nan
    return X, y


@pytest.fixture(scope="module")
def data():
    """Training rows, held-out rows (some all unknown), and a cache of each learner's fit."""
    (X, y), (Xt, _) = _dataset(160, 0), _dataset(40, 1, nan=0.2)
    Xt[:3] = np.nan
    return {"X": X, "y": y, "Xt": Xt, "fits": {}}


def _fit(name: str, X, y, seed: int = 0):
    return fit_learner(name, X, y, seed=seed, **QUICK.get(name, {}))


def _fitted(name: str, data):
    """The learner's fit on the training rows with seed 0, fitted once per module."""
    if name not in data["fits"]:
        data["fits"][name] = _fit(name, data["X"], data["y"])
    return data["fits"][name]


# ------------------------------------------------------------------------------ the checks


def check_spec(name: str, data, tmp_path) -> None:
    """Registered under its own name, with a label for reports and its options."""
    spec = learner_spec(name)
    assert isinstance(spec, LearnerSpec) and spec.name == name
    assert isinstance(spec.label, str) and spec.label.strip()
    assert all(isinstance(k, str) for k in spec.options) and len(set(spec.options)) == len(spec.options)
    assert callable(spec.fit) and isinstance(spec.exportable, bool)


def check_fit_predict(name: str, data, tmp_path) -> None:
    """Fits the small dataset; P(a|s) is (n, 8), finite, >= 0, rows sum to 1; predict is
    (n,) integer labels in [0, 8), the first most probable class; rows of unknowns too."""
    m, Xt = _fitted(name, data), data["Xt"]
    assert m.kind == name and m.n_features == D and m.exportable == learner_spec(name).exportable
    assert isinstance(m.options, dict)
    p = m.predict_proba(Xt)
    assert p.shape == (len(Xt), N_CLASSES) and np.all(np.isfinite(p)) and np.all(p >= 0)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-9)
    labels = m.predict(Xt)
    assert labels.shape == (len(Xt),) and np.issubdtype(labels.dtype, np.integer)
    assert np.all((labels >= 0) & (labels < N_CLASSES))
    np.testing.assert_array_equal(labels, np.argmax(p, axis=1))
    assert isinstance(learner_spec(name).size_of(m, len(data["y"])), str)


def check_deterministic(name: str, data, tmp_path) -> None:
    """The same rows and seed give the same P(a|s), bit for bit."""
    again = _fit(name, data["X"], data["y"], seed=0)
    np.testing.assert_array_equal(again.predict_proba(data["Xt"]), _fitted(name, data).predict_proba(data["Xt"]))


def check_refuses_bad_input(name: str, data, tmp_path) -> None:
    """Bad rows, labels and options: a ValueError naming what is wrong, at fit and predict."""
    X, y = data["X"], data["y"]
    bad_fits = [((X[:, 0], y), {}, "X: expected shape"),
                ((np.where(np.arange(D) == 3, np.inf, X), y), {}, "infinite"),
                ((X, np.full(len(y), N_CLASSES)), {}, "class ids"),
                ((X, -np.ones(len(y), int)), {}, "class ids"),
                ((X, y[:-1]), {}, "y: expected shape"),
                ((X, y), {"no_such_option": 1}, "unknown options")]
    for args, options, message in bad_fits:
        with pytest.raises(ValueError, match=message):
            fit_learner(name, *args, **options)
    m = _fitted(name, data)
    with pytest.raises(ValueError, match="features"):
        m.predict_proba(X[:4, :-1])
    with pytest.raises(ValueError, match="infinite"):
        m.predict_proba(np.full((2, D), np.inf))


def check_export_round_trip(name: str, data, tmp_path) -> None:
    """An exportable learner's model exports to the numpy-only package, whose runtime gives
    the learner's P(a|s) and decisions; any other's is refused by the export, by name."""
    m, Xt = _fitted(name, data), data["Xt"]
    if not learner_spec(name).exportable:
        with pytest.raises(ValueError, match=r"no tree or network; only .* export"):
            export_controller(m, str(tmp_path / name), extractor=EXTRACTOR)
        return
    pkg = export_controller(m, str(tmp_path / name), extractor=EXTRACTOR)
    runtime = load_runtime(pkg)
    ctl = runtime.Controller.load(os.path.join(pkg, "emu_controller", "model.json"))
    np.testing.assert_array_equal(ctl.proba(Xt), m.predict_proba(Xt))
    want = m.predict(Xt)
    assert [ctl.decide(x, explain=False).action for x in Xt] == want.tolist()


CHECKS = (check_spec, check_fit_predict, check_deterministic, check_refuses_bad_input, check_export_round_trip)


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", list(LEARNERS))
def test_registered_learner(name, check, data, tmp_path):
    check(name, data, tmp_path)


def test_the_paper_learners_and_the_mlp_are_registered():
    assert {"j48", "cart", "svm", "knn", "adaboost", "mlp"} <= set(LEARNERS)
    assert {k for k, s in LEARNERS.items() if s.exportable} >= {"j48", "cart", "mlp"}


# ------------------------------------------------------------------------------ a learner of one's own


class _NaiveBayes:
    """Gaussian naive Bayes over median-imputed rows (the worked example of docs/extending.md)."""

    def __init__(self, var_smoothing: float):
        from sklearn.impute import SimpleImputer
        from sklearn.naive_bayes import GaussianNB
        from sklearn.pipeline import make_pipeline

        self.pipeline = make_pipeline(SimpleImputer(strategy="median", keep_empty_features=True),
                                      GaussianNB(var_smoothing=var_smoothing))

    def fit(self, X, y, sample_weight=None):
        self.pipeline.fit(X, y, gaussiannb__sample_weight=sample_weight)
        return self

    def predict_proba(self, X):
        return self.pipeline.predict_proba(X)


def _fit_naive_bayes(req: FitRequest):
    if len(req.classes) == 1:  # the answer is constant
        return req.model()
    est = _NaiveBayes(req.options["var_smoothing"]).fit(req.X, req.y, req.sample_weight)
    return req.model(estimator=est)


def test_a_learner_registered_at_test_time_passes_the_checks_and_fits(data, tmp_path):
    spec = LearnerSpec("naive_bayes", "Naive Bayes", {"var_smoothing": 1e-9}, _fit_naive_bayes,
                       describe_size=lambda m, n: f"{len(m.classes)} Gaussians per feature")
    assert register_learner(spec) is spec
    try:
        assert "naive_bayes" in LEARNERS
        with pytest.raises(ValueError, match="registered already"):
            register_learner(spec)
        for check in CHECKS:
            check("naive_bayes", data, tmp_path)
        m = fit_learner("naive_bayes", data["X"], data["y"], var_smoothing=1e-6)
        assert m.options == {"var_smoothing": 1e-6, "seed": 0}
        assert np.mean(m.predict(data["X"]) == data["y"]) > 0.6  # the rule on features 0 and 1, learnt
        assert spec.size_of(m, len(data["y"])) == "4 Gaussians per feature"
    finally:
        data["fits"].pop("naive_bayes", None)
        assert unregister_learner("naive_bayes") is spec
    assert "naive_bayes" not in LEARNERS
    with pytest.raises(ValueError, match="unknown learner 'naive_bayes'"):
        fit_learner("naive_bayes", data["X"], data["y"])


def test_bad_specs_are_refused_by_field():
    fit = _fit_naive_bayes
    with pytest.raises(ValueError, match="LearnerSpec.label"):
        LearnerSpec("x", "", {}, fit)
    with pytest.raises(ValueError, match="LearnerSpec.fit"):
        LearnerSpec("x", "X", {}, None)
    with pytest.raises(ValueError, match="LearnerSpec.min_class_examples"):
        LearnerSpec("x", "X", {}, fit, min_class_examples=0)
    with pytest.raises(ValueError, match="LearnerSpec"):
        register_learner({"name": "x"})
    with pytest.raises(ValueError, match="unknown learner"):
        unregister_learner("no_such_learner")
    spec = LearnerSpec("x", "X", {"a": 1}, fit)
    with pytest.raises(TypeError):
        spec.defaults["a"] = 2  # read-only: the registry's defaults cannot drift
