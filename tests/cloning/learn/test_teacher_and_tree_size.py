"""The teacher file (cloning.learn.teacher) and J48 within a leaf budget (cloning.learn.tree_size),
against references: the saved MLP's own predict_proba, a hand-sorted margin, and plain J48
fits at the chosen and the next smaller minimum leaf size."""

import json

import numpy as np
import pytest

from cloning.core import features as F
from cloning.core.tree import num_leaves
from cloning.learn.learners import fit_learner
from cloning.learn.teacher import load_teacher, save_teacher, teacher_choice
from cloning.learn.tree_size import CONFIDENCES, fit_within_leaves
from emu_mjx.files import FileError


def _noisy(n=800, d=6, seed=0):
    """Rows whose class is a noisy function of the first features: J48 grows a large tree."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)).astype(np.float32)
    y = (np.floor(2 * X[:, 0]) + np.floor(2 * X[:, 1])).astype(int) % 8  # a checkerboard: many leaves
    flip = rng.random(n) < 0.05
    y[flip] = rng.integers(0, 8, flip.sum())
    return X, y


def test_the_teacher_file_gives_back_the_same_policy_bit_for_bit(tmp_path):
    d = len(F.extractor("planes_deviations").spec(F.FeatureParams()))
    rng = np.random.default_rng(2)
    X = rng.normal(size=(120, d)).astype(np.float32)
    X[rng.random(X.shape) < 0.2] = np.nan
    m = fit_learner("mlp", X, np.where(np.nan_to_num(X[:, 0]) > 0, 1, 6), epochs=3, hidden=(8, 4))
    path = save_teacher(str(tmp_path / "t.npz"), m, "planes_deviations")
    t = load_teacher(path)
    assert t.extractor == "planes_deviations" and len(t.sha256) == 64
    assert np.array_equal(t.model.predict_proba(X), m.predict_proba(X))
    import zipfile

    with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp_path / "again.npz", "w") as dst:  # other write times
        for info in src.infolist():
            info.date_time = (2001, 2, 3, 4, 5, 6)
            dst.writestr(info, src.read(info.filename))
    assert (tmp_path / "again.npz").read_bytes() != (tmp_path / "t.npz").read_bytes()
    assert load_teacher(str(tmp_path / "again.npz")).sha256 == t.sha256  # the digest is of the arrays
    m2 = fit_learner("mlp", X, np.where(np.nan_to_num(X[:, 0]) > 0, 1, 6), epochs=3, hidden=(8, 4), seed=1)
    assert load_teacher(save_teacher(str(tmp_path / "other_seed.npz"), m2, "planes_deviations")).sha256 != t.sha256
    t.check_features(F.FeatureParams(), "here")  # the defaults it was saved with: no complaint
    with pytest.raises(ValueError, match="n_features"):
        save_teacher(str(tmp_path / "bad.npz"), m, "height_patch")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FileError, match="junk.npz"):
        load_teacher(str(tmp_path / "junk.npz"))
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(tmp_path / "other.npz", **{**arrays, "format": np.array("emu-dataset")})
    with pytest.raises(FileError, match="not a teacher file"):
        load_teacher(str(tmp_path / "other.npz"))
    spec = json.loads(str(arrays["spec"]))
    np.savez(tmp_path / "old.npz", **{**arrays, "spec": np.array(json.dumps({**spec, "version": "pd-0"}))})
    with pytest.raises(ValueError, match="here: .*pd-0"):
        load_teacher(str(tmp_path / "old.npz")).check_features(F.FeatureParams(), "here")


def test_the_choice_is_the_first_argmax_and_the_weight_the_top_two_margin():
    p = np.array([[0.1, 0.6, 0.3, 0.0], [0.4, 0.1, 0.4, 0.1], [0.25, 0.25, 0.25, 0.25], [0.0, 0.0, 0.1, 0.9]])
    action, margin = teacher_choice(p)
    assert action.tolist() == [1, 0, 0, 3]  # ties: the lowest action id, as np.argmax
    np.testing.assert_allclose(margin, [0.3, 0.0, 0.0, 0.8])
    with pytest.raises(ValueError, match="proba"):
        teacher_choice(np.ones(3))


@pytest.mark.parametrize("n, seed, budget", [(800, 0, 5), (800, 0, 12), (800, 0, 30), (400, 1, 20)])
def test_a_budget_is_kept_with_the_largest_tree_the_search_finds(n, seed, budget):
    X, y = _noisy(n=n, seed=seed)
    plain = int(num_leaves(fit_learner("j48", X, y).tree))
    assert plain > 30  # every budget here binds
    model, m = fit_within_leaves(X, y, budget)
    leaves = int(num_leaves(model.tree))
    c = model.options["confidence"]
    assert leaves <= budget and m > 2 and model.options["min_num_obj"] == m
    ref = fit_learner("j48", X, y, min_num_obj=m, confidence=c)  # the same tree as a plain fit at that M and C
    assert np.array_equal(ref.tree.feature, model.tree.feature) and np.array_equal(ref.tree.value, model.tree.value)
    m_star = m if c == 0.25 else m + 1  # step 4 takes M* - 1 with a smaller C
    assert int(num_leaves(fit_learner("j48", X, y, min_num_obj=m_star - 1).tree)) > budget  # one less does not fit
    for cc in CONFIDENCES:  # and no candidate of step 4 is a larger tree within the budget
        k = int(num_leaves(fit_learner("j48", X, y, min_num_obj=m_star - 1, confidence=cc).tree))
        assert k > budget or k <= leaves
    if (n, seed) == (400, 1):  # here step 4 finds a larger tree than M* at the default C: it is the one returned
        assert c < 0.25 and leaves > int(num_leaves(fit_learner("j48", X, y, min_num_obj=m_star).tree))


def test_a_budget_the_plain_tree_fits_changes_nothing_and_weights_count():
    X, y = _noisy(n=200)
    plain = fit_learner("j48", X, y)
    model, m = fit_within_leaves(X, y, int(num_leaves(plain.tree)))
    assert m == 2 and np.array_equal(model.tree.feature, plain.tree.feature)
    w = np.full(len(y), 0.1)  # tiny weights: -M counts weight, so a small M already prunes hard
    wm, _ = fit_within_leaves(X, y, 3, sample_weight=w)
    assert int(num_leaves(wm.tree)) <= 3
    with pytest.raises(ValueError, match="max_leaves"):
        fit_within_leaves(X, y, 0)
