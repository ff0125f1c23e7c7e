"""The MLP policy: seeded and reproducible on the CPU, its numpy forward pass against JAX's,
the documented NaN handling, early stopping, and that it learns what a rule says."""

import numpy as np
import pytest

from cloning.core.policy_net import net_logits
from cloning.learn import neural
from cloning.learn.neural import MLPConfig, fit_mlp

CFG = MLPConfig(hidden=(32, 16), epochs=40, batch_size=32, learning_rate=3e-3, seed=3)


@pytest.fixture(scope="module")
def task():
    """Class from a rule: 3 where feature 0 is unknown, else 1 (x1 > 0) or 0 / 2 by x2's sign."""
    g = np.random.default_rng(0)
    X = g.normal(size=(600, 6)).astype(np.float32)
    X[g.random(600) < 0.2, 0] = np.nan
    X[:, 5] = np.nan  # a feature never known
    y = np.where(np.isnan(X[:, 0]), 3, np.where(X[:, 1] > 0, 1, np.where(X[:, 2] > 0, 0, 2)))
    return X, y


@pytest.fixture(scope="module")
def fitted(task):
    return fit_mlp(*task, CFG)


def test_training_is_seeded_and_reproducible(task, fitted):
    again = fit_mlp(*task, CFG)
    for (W1, b1), (W2, b2) in zip(fitted.weights, again.weights):
        assert np.array_equal(W1, W2) and np.array_equal(b1, b2)
    np.testing.assert_array_equal(fitted.losses, again.losses)
    other = fit_mlp(*task, MLPConfig(**{**CFG.to_dict(), "hidden": CFG.hidden, "seed": 4}))
    assert not np.array_equal(other.weights[0][0], fitted.weights[0][0])


def test_fit_learner_mlp_is_fit_mlp(task, fitted):
    """The registered learner "mlp": fit_learner's options are MLPConfig's fields, its seed the config's."""
    from cloning.learn.learners import LEARNERS, fit_learner

    options = {k: v for k, v in CFG.to_dict().items() if k != "seed"}
    assert set(options) == set(LEARNERS["mlp"].defaults) and LEARNERS["mlp"].label == "MLP"
    m = fit_learner("mlp", *task, seed=CFG.seed, **options)
    assert isinstance(m, neural.MLPPolicy) and m.config == CFG and m.options == CFG.to_dict()
    for (W1, b1), (W2, b2) in zip(fitted.weights, m.weights):
        assert np.array_equal(W1, W2) and np.array_equal(b1, b2)


def test_numpy_forward_matches_jax(task, fitted):
    """The forward pass of `cloning.core.policy_net` run by jax.numpy (as in training) and by
    numpy (predict_proba, and the exported runtime) give the same P(a|s)."""
    import jax
    import jax.numpy as jnp

    X, _ = task
    params = [(jnp.asarray(W), jnp.asarray(b)) for W, b in fitted.weights]
    ref = np.asarray(jax.nn.softmax(net_logits(params, jnp.asarray(fitted.inputs(X)), jnp), axis=1))
    p = fitted.predict_proba(X)
    np.testing.assert_allclose(p, ref, atol=1e-5)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    assert p.shape == (len(X), 8) and fitted.n_params == 12 * 32 + 32 + 32 * 16 + 16 + 16 * 8 + 8


def test_unknown_values_are_mean_imputed_with_an_indicator(task, fitted):
    X, _ = task
    tr, _ = neural.validation_split(len(X), CFG.validation, CFG.seed)
    known = X[tr, 0][~np.isnan(X[tr, 0])]
    Z = fitted.inputs(X)
    i = np.flatnonzero(~np.isnan(X[:, 0]))[0]
    j = np.flatnonzero(np.isnan(X[:, 0]))[0]
    np.testing.assert_allclose(Z[i, 0], (X[i, 0] - known.mean()) / known.std(), rtol=1e-4)
    assert Z[j, 0] == 0.0 and Z[j, 6] == 1.0 and Z[i, 6] == 0.0  # imputed value = the mean; indicator
    assert np.all(Z[:, 5] == 0.0) and np.all(Z[:, 11] == 1.0)  # never known: z 0, indicator 1


def test_keeps_the_weights_of_the_best_held_out_epoch(task, fitted):
    X, y = task
    _, va = neural.validation_split(len(X), CFG.validation, CFG.seed)
    ce = -np.mean(np.log(fitted.predict_proba(X[va])[np.arange(len(va)), y[va]]))
    assert len(fitted.val_losses) == CFG.epochs
    np.testing.assert_allclose(ce, fitted.val_losses[fitted.best_epoch], rtol=1e-4)
    assert fitted.val_losses[fitted.best_epoch] == fitted.val_losses.min()


def test_learns_the_rule_including_unknown_values(task, fitted):
    g = np.random.default_rng(9)
    X = g.normal(size=(400, 6)).astype(np.float32)
    X[g.random(400) < 0.2, 0] = np.nan
    X[:, 5] = np.nan
    y = np.where(np.isnan(X[:, 0]), 3, np.where(X[:, 1] > 0, 1, np.where(X[:, 2] > 0, 0, 2)))
    pred = fitted.predict(X)
    assert np.mean(pred == y) > 0.9
    assert np.mean(pred[np.isnan(X[:, 0])] == 3) > 0.95  # the indicator carries "unknown"


@pytest.mark.parametrize("bad, field", [({"hidden": ()}, "hidden"), ({"epochs": 0}, "epochs"),
                                        ({"learning_rate": -1.0}, "learning_rate"), ({"validation": 1.0}, "validation")])
def test_bad_settings_are_refused_by_name(bad, field):
    with pytest.raises(ValueError, match=f"MLPConfig.{field}"):
        MLPConfig(**bad)


def test_bad_labels_are_refused(task):
    X, y = task
    with pytest.raises(ValueError, match="class ids"):
        fit_mlp(X, y + 8, CFG)
