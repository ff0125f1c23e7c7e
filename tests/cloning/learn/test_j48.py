"""Tests for cloning.learn.j48 (Weka J48 port), cloning.core.tree (array format + evaluator), cloning.learn.arff."""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from cloning.core.tree import (
    decision_path_rules,
    num_leaves,
    num_nodes,
    predict,
    predict_proba,
    to_text,
    tree_from_dict,
    tree_to_dict,
)
from cloning.learn.arff import read_arff, write_arff
from cloning.learn.j48 import J48Config, fit_j48, weka_add_errs

ROOT = Path(__file__).resolve().parents[3]

# The weather data (Witten & Frank) with outlook one-hot and windy as 0/1.
_WEATHER_ROWS = [
    ("sunny", 85, 85, False, "no"), ("sunny", 80, 90, True, "no"), ("overcast", 83, 86, False, "yes"),
    ("rainy", 70, 96, False, "yes"), ("rainy", 68, 80, False, "yes"), ("rainy", 65, 70, True, "no"),
    ("overcast", 64, 65, True, "yes"), ("sunny", 72, 95, False, "no"), ("sunny", 69, 70, False, "yes"),
    ("rainy", 75, 80, False, "yes"), ("sunny", 75, 70, True, "yes"), ("overcast", 72, 90, True, "yes"),
    ("overcast", 81, 75, False, "yes"), ("rainy", 71, 91, True, "no"),
]
WEATHER_NAMES = ["sunny", "overcast", "rainy", "temperature", "humidity", "windy"]


def weather():
    X = np.array([[o == "sunny", o == "overcast", o == "rainy", t, h, w] for o, t, h, w, _ in _WEATHER_ROWS],
                 dtype=np.float64)
    y = np.array([p == "no" for *_, p in _WEATHER_ROWS], dtype=np.int64)
    return X, y


# Weka 3.8.7 J48 output for the data above (java weka.classifiers.trees.J48 -C 0.25 -M 2 / -U -M 1).
WEKA_WEATHER_PRUNED = """overcast <= 0
|   windy <= 0
|   |   sunny <= 0: yes (3.0)
|   |   sunny > 0: no (3.0/1.0)
|   windy > 0: no (4.0/1.0)
overcast > 0: yes (4.0)

Number of Leaves  : \t4

Size of the tree : \t7
"""
WEKA_WEATHER_UNPRUNED_M1 = """overcast <= 0
|   windy <= 0
|   |   sunny <= 0: yes (3.0)
|   |   sunny > 0
|   |   |   temperature <= 70: yes (1.0)
|   |   |   temperature > 70: no (2.0)
|   windy > 0
|   |   sunny <= 0: no (2.0)
|   |   sunny > 0
|   |   |   temperature <= 75: yes (1.0)
|   |   |   temperature > 75: no (1.0)
overcast > 0: yes (4.0)

Number of Leaves  : \t7

Size of the tree : \t13
"""


def noisy_data(n=600, d=6, K=3, noise=0.25, seed=0, missing=0.0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    y = (X[:, 0] > 0).astype(int) + (X[:, 1] > 0.5).astype(int)
    flip = rng.random(n) < noise
    y[flip] = rng.integers(0, K, flip.sum())
    if missing:
        X[rng.random(X.shape) < missing] = np.nan
    return X, y.astype(np.int64), K


# ----------------------------------------------------------------------------- learner


def test_weather_tree_matches_weka_text():
    X, y = weather()
    t = fit_j48(X, y, 2, feature_names=WEATHER_NAMES, class_names=["yes", "no"])
    assert to_text(t) == WEKA_WEATHER_PRUNED
    assert (num_leaves(t), num_nodes(t)) == (4, 7)
    u = fit_j48(X, y, 2, config=J48Config(prune=False, min_num_obj=1), feature_names=WEATHER_NAMES,
                class_names=["yes", "no"])
    assert to_text(u) == WEKA_WEATHER_UNPRUNED_M1


def _ent(counts):
    c = np.asarray(counts, float)
    p = c[c > 0] / c.sum()
    return float(-(p * np.log2(p)).sum())


def test_weather_numeric_only_by_hand():
    """temperature + humidity only: hand-computed C4.5 gains; the MDL penalty kills every split."""
    X, y = weather()
    X = X[:, 3:5]
    # by hand: best humidity cut (<= 80: 7 yes / 2 no, > 80: 2 yes / 3 no) and the number
    # of admissible cuts (both sides >= minSplit = max(2, 0.1*14/2) = 2)
    h = X[:, 1]
    vals = np.unique(h)
    gains, cuts = [], 0
    for v in vals[:-1]:
        L, R = y[h <= v], y[h > v]
        if len(L) >= 2 and len(R) >= 2:
            cuts += 1
            g = _ent(np.bincount(y)) - (len(L) * _ent(np.bincount(L, minlength=2))
                                        + len(R) * _ent(np.bincount(R, minlength=2))) / 14
            gains.append((g, v))
    g_best, v_best = max(gains, key=lambda t: t[0])
    assert v_best == 80 and math.isclose(g_best, 0.151836, abs_tol=1e-5)
    assert g_best - math.log2(cuts) / 14 < 0  # MDL-corrected gain <= 0
    t = fit_j48(X, y, 2, feature_names=["temperature", "humidity"], class_names=["yes", "no"])
    assert to_text(t).splitlines()[0] == ": yes (14.0/5.0)"
    # without the MDL correction the humidity split is taken, at the observed value 80
    t2 = fit_j48(X, y, 2, config=J48Config(use_mdl_correction=False, prune=False))
    assert t2.feature[0] == 1 and t2.threshold[0] == 80.0


def test_add_errs_hand_values():
    # e = 0: N (1 - CF^(1/N))
    assert math.isclose(weka_add_errs(6, 0, 0.25), 6 * (1 - 0.25 ** (1 / 6)), rel_tol=1e-12)
    # e >= 1: upper limit of the normal approximation, z = Phi^-1(0.75) = 0.6744897501960817
    z, N, e = 0.6744897501960817, 14.0, 5.0
    f = (e + 0.5) / N
    r = (f + z * z / (2 * N) + z * math.sqrt(f / N - f * f / N + z * z / (4 * N * N))) / (1 + z * z / N)
    assert math.isclose(weka_add_errs(N, e, 0.25), r * N - e, rel_tol=1e-12)
    assert weka_add_errs(3, 2.6, 0.25) == pytest.approx(0.4)  # e + 0.5 >= N: N - e


def test_pruning_reduces_size_on_noisy_data():
    rng = np.random.default_rng(0)
    n = 1000
    X = np.round(rng.normal(size=(n, 3)) * 2) / 2
    y = (X[:, 0] > 0).astype(np.int64)
    flip = rng.random(n) < 0.3  # 30 % label noise
    y[flip] = 1 - y[flip]
    unpruned = fit_j48(X, y, 2, config=J48Config(prune=False))
    pruned = fit_j48(X, y, 2)
    assert num_nodes(pruned) < 0.5 * num_nodes(unpruned)
    assert pruned.feature[0] == 0 and pruned.threshold[0] == 0.0  # the real split survives
    # pruning trades training fit for size
    assert np.mean(predict(pruned, X) == y) <= np.mean(predict(unpruned, X) == y)


def test_absent_classes_and_weights():
    X, y, _ = noisy_data(n=300)
    t = fit_j48(X, y, 8)  # classes 3..7 never occur
    p = predict_proba(t, X)
    assert p.shape == (300, 8) and np.all(p[:, 3:] == 0)
    np.testing.assert_allclose(p.sum(1), 1.0)
    # a zero-weight row adds nothing to any distribution (it is still counted by Weka's
    # instance-count check and can add a candidate cut, so only the root totals are compared)
    w = np.ones(301)
    w[-1] = 0.0
    Xa = np.vstack([X, np.full((1, X.shape[1]), 1e6)])
    ya = np.append(y, 2)
    ta = fit_j48(Xa, ya, 8, sample_weight=w)
    assert num_nodes(ta) >= 1
    np.testing.assert_allclose(ta.value[0], t.value[0])


def test_bad_inputs_raise_clear_errors():
    X, y, K = noisy_data(n=20)
    with pytest.raises(ValueError, match="y: class ids"):
        fit_j48(X, y + 5, 3)
    with pytest.raises(ValueError, match=r"X: expected shape"):
        fit_j48(X[:, 0], y, 3)
    with pytest.raises(ValueError, match="sample_weight"):
        fit_j48(X, y, 3, sample_weight=-np.ones(20))
    with pytest.raises(ValueError, match="feature_names"):
        fit_j48(X, y, 3, feature_names=["a"])


# ----------------------------------------------------------------------------- missing values


def _stump():
    """Root splits on x0 <= 0 (training weights 30 left / 10 right)."""
    X = np.concatenate([np.full(30, -1.0), np.full(10, 1.0)])[:, None]
    y = np.concatenate([np.zeros(27, int), np.ones(3, int), np.ones(10, int)])
    return fit_j48(X, y, 2), X, y


def test_missing_value_is_weighted_sum_of_branches():
    t, X, y = _stump()
    assert t.feature[0] == 0 and num_leaves(t) == 2
    assert t.missing_left[0] == pytest.approx(0.75)
    pl, pr = predict_proba(t, np.array([[-1.0], [1.0]]))
    pm = predict_proba(t, np.array([[np.nan]]))[0]
    np.testing.assert_allclose(pm, 0.75 * pl + 0.25 * pr)
    # one_side: the unknown goes to the heavier (left) child
    np.testing.assert_allclose(predict_proba(t, np.array([[np.nan]]), missing="one_side")[0], pl)


def test_laplace_leaves_by_hand():
    """-A: (n_a + 1) / (n + K) at every leaf, K counting absent classes; the tree is unchanged."""
    t, X, y = _stump()  # leaves: 27 / 3 (left), 0 / 10 (right)
    a = fit_j48(X, y, 2, config=J48Config(laplace=True))
    for name in ("feature", "threshold", "left", "right", "parent", "missing_left"):
        np.testing.assert_array_equal(getattr(a, name), getattr(t, name))
    pl, pr = predict_proba(a, np.array([[-1.0], [1.0]]))
    np.testing.assert_allclose(pl, [28 / 32, 4 / 32], rtol=0, atol=1e-15)
    np.testing.assert_allclose(pr, [1 / 12, 11 / 12], rtol=0, atol=1e-15)
    # an unknown value sums the leaves' Laplace probabilities in the training proportions
    np.testing.assert_allclose(predict_proba(a, np.array([[np.nan]]))[0], 0.75 * pl + 0.25 * pr, atol=1e-15)
    # with 8 classes, the 6 absent ones get 1 / (n + 8) each
    a8 = fit_j48(X, y, 8, config=J48Config(laplace=True))
    np.testing.assert_allclose(predict_proba(a8, np.array([[1.0]]))[0], np.array([1, 11, 1, 1, 1, 1, 1, 1]) / 18,
                               atol=1e-15)


def test_laplace_passes_through_fit_learner():
    from cloning.learn.learners import fit_learner

    X, y, _ = noisy_data(n=300, missing=0.1)
    m = fit_learner("j48", X, y, laplace=True)
    ref = fit_j48(X, y, 8, config=J48Config(laplace=True))
    np.testing.assert_allclose(m.predict_proba(X), predict_proba(ref, X), rtol=0, atol=1e-15)
    assert m.options["laplace"] is True and np.all(m.predict_proba(X) > 0)
    assert "laplace" not in fit_learner("j48", X, y).options  # default fits record what they did before


def test_laplace_of_a_fit_equals_a_laplace_fit():
    """-A changes the leaves only: deriving them from a plain fit gives the Laplace fit."""
    from cloning.learn.learners import fit_learner, with_laplace

    X, y, _ = noisy_data(n=300, missing=0.1)
    derived, fitted = with_laplace(fit_learner("j48", X, y)), fit_learner("j48", X, y, laplace=True)
    np.testing.assert_array_equal(derived.tree.value, fitted.tree.value)
    np.testing.assert_array_equal(derived.tree.feature, fitted.tree.feature)
    assert derived.options == fitted.options
    with pytest.raises(ValueError, match="J48's option"):
        with_laplace(fit_learner("cart", X, y))


def test_missing_in_training_are_fractional():
    X, y, K = noisy_data(n=400, noise=0.0)
    X[:40, 0] = np.nan  # unknown on the root feature
    t = fit_j48(X, y, K)
    # every training instance is counted once in total, across all leaves
    assert t.value[t.feature < 0].sum() == pytest.approx(400.0)
    # NaN on a feature the tree never uses changes nothing; NaN on the root mixes
    x = X[50:60].copy()
    unused = [j for j in range(X.shape[1]) if j not in set(t.feature.tolist())]
    x2 = x.copy()
    x2[:, unused] = np.nan
    np.testing.assert_allclose(predict_proba(t, x2), predict_proba(t, x))
    x3 = x.copy()
    x3[:, t.feature[0]] = np.nan
    assert not np.allclose(predict_proba(t, x3), predict_proba(t, x))


# ----------------------------------------------------------------------------- evaluator


@pytest.fixture(scope="module")
def nan_tree():
    X, y, K = noisy_data(n=800, d=8, K=5, noise=0.1, missing=0.15, seed=3)
    return fit_j48(X, y, 8), X


def test_numpy_and_jax_evaluators_agree(nan_tree):
    jax = pytest.importorskip("jax")
    jnp = jax.numpy
    t, X = nan_tree
    rng = np.random.default_rng(1)
    Xq = X[rng.permutation(len(X))[:300]].copy()
    Xq[rng.random(Xq.shape) < 0.3] = np.nan
    with jax.enable_x64(True):
        for mode in ("fractional", "one_side"):
            p_np = predict_proba(t, Xq, xp=np, missing=mode)
            f = jax.jit(lambda x, mode=mode: predict_proba(t, x, xp=jnp, missing=mode))
            p_jx = np.asarray(f(jnp.asarray(Xq)))
            np.testing.assert_allclose(p_jx, p_np, rtol=0, atol=1e-12)
            # vmap over single rows gives the same
            g = jax.vmap(lambda r, mode=mode: predict_proba(t, r[None, :], xp=jnp, missing=mode)[0])
            np.testing.assert_allclose(np.asarray(g(jnp.asarray(Xq[:50]))), p_np[:50], atol=1e-12)
    # float32 (jax default) agrees away from thresholds; the namespace can be given by name
    p32 = np.asarray(predict_proba(t, jnp.asarray(Xq, dtype=jnp.float32), xp="jax"))
    assert np.mean(np.abs(p32 - predict_proba(t, Xq)).max(1) < 1e-5) > 0.98


def test_fractional_distribution_sums_to_one(nan_tree):
    t, X = nan_tree
    p = predict_proba(t, X)
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-12)
    assert np.array_equal(predict(t, X), p.argmax(1))


def test_dict_json_roundtrip_and_rules(nan_tree):
    t, X = nan_tree
    d = json.loads(json.dumps(tree_to_dict(t)))
    t2 = tree_from_dict(d)
    np.testing.assert_array_equal(predict_proba(t2, X), predict_proba(t, X))
    names = [f"roi{i}_height" for i in range(X.shape[1])]
    units = ["m"] * X.shape[1]
    txt = to_text(t, names, units, [f"a{k}" for k in range(8)])
    assert "roi" in txt and "(m) <= " in txt and "|   " in txt and "Size of the tree" in txt
    x = X[0].copy()
    rules = decision_path_rules(t, x, names, units)
    assert len(rules) == 1 and rules[0]["weight"] == pytest.approx(1.0)
    assert all("(m)" in c for c in rules[0]["conditions"])
    x[t.feature[0]] = np.nan
    rules = decision_path_rules(t, x, names, units)
    assert len(rules) >= 2 and sum(r["weight"] for r in rules) == pytest.approx(1.0)
    assert rules[0]["conditions"][0].startswith(f"{names[t.feature[0]]} (m) = ? -> ")


def test_tree_validation():
    t, _, _ = _stump()
    d = tree_to_dict(t)
    d["parent"] = [0, 2, 0]
    with pytest.raises(ValueError, match="parents-first"):
        tree_from_dict(d)
    with pytest.raises(ValueError, match="missing"):
        predict_proba(t, np.zeros((1, 1)), missing="left")
    with pytest.raises(ValueError, match=r"X: expected shape \(n, 1\)"):
        predict_proba(t, np.zeros((1, 3)))


# ----------------------------------------------------------------------------- ARFF


def test_arff_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(25, 4)) * 10.0 ** rng.integers(-8, 8, size=(25, 4))
    X[rng.random(X.shape) < 0.2] = np.nan
    y = rng.integers(0, 3, 25)
    w = rng.random(25) + 0.5
    names = ["plain", "with space", "quote'd", "unit(m)"]
    classes = ["forward", "turn left", "back"]
    p = tmp_path / "d.arff"
    write_arff(p, X, y, classes, names, relation="emu test", sample_weight=w)
    r = read_arff(p)
    assert r.feature_names == names and r.class_names == classes and r.relation == "emu test"
    np.testing.assert_array_equal(np.isnan(r.X), np.isnan(X))
    np.testing.assert_array_equal(r.X[~np.isnan(X)], X[~np.isnan(X)])  # exact doubles
    np.testing.assert_array_equal(r.y, y)
    np.testing.assert_array_equal(r.sample_weight, w)
    assert "?" in p.read_text()
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".arff-")]


# ----------------------------------------------------------------------------- real Weka


@pytest.fixture(scope="module")
def weka():
    if shutil.which("java") is None or shutil.which("mvn") is None:
        pytest.skip("java and mvn are needed to fetch and run Weka 3.8.7 (not on PATH)")
    sys.path.insert(0, str(ROOT / "tools" / "weka"))
    import weka_j48

    weka_j48.weka_classpath()  # fetches weka-stable 3.8.7 from Maven Central on first use
    return weka_j48


def _weka_case(name):
    rng = np.random.default_rng(7)
    if name == "iris_nan":
        from sklearn.datasets import load_iris

        X, y = load_iris(return_X_y=True)
        X = X.copy()
        X[rng.random(X.shape) < 0.1] = np.nan
        perm = rng.permutation(len(y))
        return X[perm[:100]], y[perm[:100]], X[perm[100:]], y[perm[100:]], 3, None
    # 8 classes, 3 of them absent, coarse tie-heavy values, NaNs and instance weights
    n = 500
    X = np.round(rng.normal(size=(n, 12)) * 3) / 3
    y = np.clip(np.floor(X[:, 0] + X[:, 1] * X[:, 2] + rng.normal(size=n) * 0.7) + 2, 0, 4).astype(int)
    X[rng.random(X.shape) < 0.12] = np.nan
    w = rng.choice([0.5, 1.0, 2.0], size=n)
    return X[:350], y[:350], X[350:], y[350:], 8, w[:350]


@pytest.mark.parametrize("laplace", [False, True], ids=["default", "laplace"])
@pytest.mark.parametrize("name", ["iris_nan", "synthetic8_weighted"])
def test_agrees_with_weka(weka, tmp_path, name, laplace):
    Xtr, ytr, Xte, yte, K, w = _weka_case(name)
    cn = [f"c{k}" for k in range(K)]
    write_arff(tmp_path / "tr.arff", Xtr, ytr, cn, sample_weight=w)
    write_arff(tmp_path / "te.arff", Xte, yte, cn)
    r = weka.run_j48(tmp_path / "tr.arff", tmp_path / "te.arff",
                     options=("-C", "0.25", "-M", "2", *(("-A",) if laplace else ())))
    t = fit_j48(Xtr, ytr, K, sample_weight=w, class_names=cn, config=J48Config(laplace=laplace))
    assert (num_leaves(t), num_nodes(t)) == (r["n_leaves"], r["size"])
    # Weka prints the same tree with and without -A; a Laplace fit has the plain fit's
    # structure and leaf class weights + 1 (to_text of it would print the pseudo-counts)
    plain = fit_j48(Xtr, ytr, K, sample_weight=w, class_names=cn) if laplace else t
    for field in ("feature", "threshold", "left", "right", "parent", "missing_left"):
        np.testing.assert_array_equal(getattr(t, field), getattr(plain, field))
    np.testing.assert_array_equal(t.value, plain.value + laplace * plain.is_leaf[:, None])
    body = "\n".join(ln for ln in r["tree_text"].splitlines()[3:] if ln.strip())
    assert "\n".join(ln for ln in to_text(plain).splitlines() if ln.strip()) == body
    np.testing.assert_allclose(predict_proba(t, Xte), np.asarray(r["dist"]), atol=1e-9)
    assert np.mean(predict(t, Xte) == np.asarray(r["pred"])) >= 0.99


def test_vectorised_split_search_equals_reference_transcription():
    rng = np.random.default_rng(5)
    X = np.round(rng.normal(size=(400, 7)) * 3) / 3  # many ties
    X[:, 6] = rng.normal(size=400) * 1e-6  # values closer than Weka's 1e-5 cut tolerance
    y = (np.nan_to_num(X[:, 0]) + rng.normal(size=400) > 0).astype(int) + (X[:, 1] > 0.3)
    X[rng.random(X.shape) < 0.15] = np.nan
    w = rng.choice([0.25, 1.0, 3.0], size=400)
    a = fit_j48(X, y, 8, sample_weight=w)
    b = fit_j48(X, y, 8, sample_weight=w, reference_impl=True)
    assert tree_to_dict(a) == tree_to_dict(b)
