"""A small neural policy trained by behavioural cloning: the MLP baseline beside the trees.

Registered as the learner ``"mlp"`` (`cloning.learn.learners.LEARNERS`):
``fit_learner("mlp", X, y, seed=s, **options)`` is ``fit_mlp(X, y, MLPConfig(**options,
seed=s))``, its options the fields of `MLPConfig` but the seed (`MLP_DEFAULTS`).

`fit_mlp(X, y, config)` trains a multilayer perceptron P(a|s) on the same examples as
J48 (features = inputs, instructor action = class) with optax (AdamW, softmax
cross-entropy, minibatches), in JAX on the CPU; `MLPPolicy.predict_proba` runs the
trained network in numpy alone, so the controller (`cloning.evaluate.learner_controller`)
and a robot need no JAX. The forward pass (inputs, layers, softmax) is
`cloning.core.policy_net`'s, for training (jax.numpy) and prediction (numpy) alike, and the
exported package (`cloning.deploy.export`) ships that very file: ``MLPPolicy.net`` is the
`PolicyNet` it writes into the model file, and the package's ``Controller.proba`` is
``predict_proba``.

Unknown features (NaN: regions the world model has not observed): each feature is
standardised with the mean and standard deviation of its *known* training values, an
unknown value becomes the mean (0 after standardising), and a missing-indicator input
(1 = unknown, 0 = known) is added per feature, so the network sees both "no data here"
and the imputed value: ``inputs(X) = [z, isnan(X)]``, (n, 2 d). A feature never known in
training has mean 0 and scale 1 (its z is always 0; its indicator carries the information).

Network: ``2 d -> hidden[0] -> ... -> 8`` dense layers, ReLU between, softmax at the end
(He-normal weights, zero biases). The class set is fixed to ``n_classes`` (8): an action
absent from the training data gets a small, not a zero, probability.

Early stopping: a seeded random 10 % of the examples (``MLPConfig.validation``) is held
out and the weights of the epoch with the lowest held-out cross-entropy are kept; on the
400-sequence dataset (4,014 examples, 91 % "forward") the network otherwise fits its
training set exactly within 60 epochs.

Reproducible: the same examples, config and seed give bit-identical weights on the
CPU (initialisation from ``PRNGKey(seed)``, epoch ``e``'s shuffle from
``fold_in(PRNGKey(seed), e)``; the last minibatch of an epoch is padded with zero-weight
rows, so every minibatch has one shape and every example counts once per epoch).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from cloning.core.policy_net import PolicyNet, net_inputs, net_logits, net_proba
from cloning.learn.learners import N_CLASSES, FitRequest, LearnerSpec, check_features, register_learner

__all__ = ["MLPConfig", "MLPPolicy", "fit_mlp", "MLP_DEFAULTS"]


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """Static training settings.

    hidden: units of each hidden layer. epochs: passes over the examples. batch_size:
    examples per optimiser step. learning_rate, weight_decay: AdamW's. validation: the
    fraction of the examples held out (a seeded random subset) to pick the epoch whose
    weights are kept, the one of the lowest held-out cross-entropy (early stopping); 0:
    train on all and keep the last epoch's. seed: of the initial weights, the shuffles and
    the held-out subset.
    """

    hidden: tuple[int, ...] = (64, 64)
    epochs: int = 60
    batch_size: int = 128
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    validation: float = 0.1
    seed: int = 0

    def __post_init__(self):
        hidden = tuple(self.hidden)
        if not hidden or any(not isinstance(h, int) or isinstance(h, bool) or h < 1 for h in hidden):
            raise ValueError(f"MLPConfig.hidden: expected one or more layer widths (integers >= 1), got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"MLPConfig.{name}: expected an integer >= 1, got {v!r}")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"MLPConfig.learning_rate: expected a number > 0, got {self.learning_rate!r}")
        if not (np.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"MLPConfig.weight_decay: expected a number >= 0, got {self.weight_decay!r}")
        if not (0.0 <= self.validation < 1.0):
            raise ValueError(f"MLPConfig.validation: expected a fraction in [0, 1), got {self.validation!r}")

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "hidden": list(self.hidden)}


@dataclasses.dataclass(frozen=True, eq=False)
class MLPPolicy:
    """A trained MLP, usable wherever a `cloning.learn.learners.Model` gives P(a|s).

    Attributes:
      n_classes, n_features: 8 actions; d features (NaN = unknown).
      mean, scale: (d,) float32 standardisation of the known training values.
      weights: ((W (in, out) float32, b (out,) float32), ...) per layer, input first.
      config: the `MLPConfig` it was trained with.
      losses: (epochs,) mean training cross-entropy of each epoch (nats).
      val_losses: (epochs,) held-out cross-entropy after each epoch (empty without validation).
      best_epoch: the epoch (0-based) whose weights these are.
      train_seconds: wall time of the training (compilation included).
    """

    n_classes: int
    n_features: int
    mean: np.ndarray
    scale: np.ndarray
    weights: tuple
    config: MLPConfig
    losses: np.ndarray
    val_losses: np.ndarray
    best_epoch: int
    train_seconds: float = 0.0
    kind: str = "mlp"

    @property
    def exportable(self) -> bool:
        """True: `cloning.deploy.export` ships it as a network model file (`net`)."""
        return True

    @property
    def net(self) -> PolicyNet:
        """The network as `cloning.core.policy_net.PolicyNet` (mean, scale, layers)."""
        return PolicyNet(self.mean, self.scale, tuple(self.weights))

    @property
    def options(self) -> dict:
        """The settings it was trained with (JSON-able): ``config.to_dict()``."""
        return self.config.to_dict()

    @property
    def n_params(self) -> int:
        return int(sum(W.size + b.size for W, b in self.weights))

    def inputs(self, X) -> np.ndarray:
        """The network's inputs for X (n, d), NaN = unknown: (n, 2 d) float32 ``[z, isnan(X)]``."""
        return net_inputs(check_features(X, self.n_features), self.mean, self.scale, np)

    def predict_proba(self, X) -> np.ndarray:
        """P(a|s): X (n, d) float -> (n, n_classes) float64, rows sum to 1 (numpy only):
        `cloning.core.policy_net.net_proba`, the exported runtime's function."""
        return net_proba(self.net, check_features(X, self.n_features))

    def predict(self, X) -> np.ndarray:
        """First most probable class: (n,) int."""
        return np.argmax(self.predict_proba(X), axis=1)


def _standardisation(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, scale) (d,) float32 of each feature's known values (0 and 1 where none or constant)."""
    known = ~np.isnan(X)
    n = known.sum(axis=0)
    mean = np.where(n > 0, np.nansum(X, axis=0) / np.maximum(n, 1), 0.0)
    var = np.where(n > 0, np.nansum((X - mean) ** 2, axis=0) / np.maximum(n, 1), 1.0)
    scale = np.where(var > 1e-12, np.sqrt(var), 1.0)
    return mean.astype(np.float32), scale.astype(np.float32)


def _init(key, sizes):
    import jax
    import jax.numpy as jnp

    params = []
    for k, (a, b) in zip(jax.random.split(key, len(sizes) - 1), zip(sizes[:-1], sizes[1:])):
        params.append((jax.random.normal(k, (a, b), jnp.float32) * jnp.sqrt(2.0 / a), jnp.zeros(b, jnp.float32)))
    return params


def _epoch_fn(opt, batch: int):
    """Jitted epoch: (params, opt_state, perm (steps * batch,), Z, y, w) -> (params, opt_state,
    mean minibatch loss); ``perm`` indexes the rows of Z (inputs), y (classes), w (weights)."""
    import jax
    import jax.numpy as jnp
    import optax

    def loss_fn(params, z, y, w):
        ce = optax.softmax_cross_entropy_with_integer_labels(net_logits(params, z, jnp), y)
        return jnp.sum(w * ce) / jnp.maximum(jnp.sum(w), 1e-12)

    @jax.jit
    def epoch(params, state, perm, Z, y, w):
        def step(carry, idx):
            params, state = carry
            loss, g = jax.value_and_grad(loss_fn)(params, Z[idx], y[idx], w[idx])
            upd, state = opt.update(g, state, params)
            return (optax.apply_updates(params, upd), state), loss

        (params, state), losses = jax.lax.scan(step, (params, state), perm.reshape(-1, batch))
        return params, state, jnp.mean(losses)

    return epoch


def validation_split(n: int, validation: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(training rows, held-out rows) of n examples: a seeded random `validation` fraction
    held out (at least one row each when validation > 0 and n >= 2)."""
    k = int(round(validation * n)) if n >= 2 else 0
    k = min(max(k, 1 if validation > 0 and n >= 2 else 0), n - 1)
    perm = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6D6C70])).permutation(n)
    return np.sort(perm[k:]), np.sort(perm[:k])


def fit_mlp(X, y, config: MLPConfig = MLPConfig(), *, n_classes: int = N_CLASSES, sample_weight=None) -> MLPPolicy:
    """Train the MLP on X (n, d) float (NaN = unknown), y (n,) int in [0, n_classes) by
    behavioural cloning (module docstring). sample_weight: (n,) >= 0 or None (1 each)."""
    import jax
    import jax.numpy as jnp
    import optax

    t0 = time.perf_counter()
    X = check_features(X)
    y = np.asarray(y).astype(np.int64)
    n, d = X.shape
    if y.shape != (n,) or n == 0 or y.min() < 0 or y.max() >= n_classes:
        raise ValueError(f"y: expected shape ({n},) with class ids in [0, {n_classes}) and at least one row")
    w = np.ones(n, np.float32) if sample_weight is None else np.asarray(sample_weight, np.float32)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"sample_weight: expected ({n},) finite weights >= 0")
    cfg = config
    tr, va = validation_split(n, cfg.validation, cfg.seed)
    mean, scale = _standardisation(X[tr])
    Z = net_inputs(X, mean, scale, np)
    m = len(tr)
    batch = min(cfg.batch_size, m)
    steps = -(-m // batch)
    # the training rows, then one zero-weight dummy row that pads the last minibatch
    Zp = jnp.asarray(np.concatenate([Z[tr], np.zeros((1, 2 * d), np.float32)]))
    yp = jnp.asarray(np.concatenate([y[tr], [0]]).astype(np.int32))
    wp = jnp.asarray(np.concatenate([w[tr], [0.0]]).astype(np.float32))
    key = jax.random.PRNGKey(cfg.seed)
    params = _init(key, (2 * d, *cfg.hidden, n_classes))
    opt = optax.adamw(cfg.learning_rate, weight_decay=cfg.weight_decay)
    state = opt.init(params)
    epoch = _epoch_fn(opt, batch)
    held = jax.jit(lambda p: jnp.sum(jnp.asarray(w[va]) * optax.softmax_cross_entropy_with_integer_labels(
        net_logits(p, jnp.asarray(Z[va]), jnp), jnp.asarray(y[va], jnp.int32))) / max(float(w[va].sum()), 1e-12))
    losses, val, best = [], [], (np.inf, -1, params)
    for e in range(cfg.epochs):
        perm = jax.random.permutation(jax.random.fold_in(key, e), m)
        perm = jnp.concatenate([perm, jnp.full(steps * batch - m, m, perm.dtype)])
        params, state, loss = epoch(params, state, perm, Zp, yp, wp)
        losses.append(float(loss))
        if len(va):
            val.append(float(held(params)))
        score = val[-1] if len(va) else -e  # without held-out rows: the last epoch
        if score < best[0]:
            best = (score, e, params)
    weights = tuple((np.asarray(W, np.float32), np.asarray(b, np.float32)) for W, b in best[2])
    return MLPPolicy(n_classes, d, mean, scale, weights, cfg, np.asarray(losses), np.asarray(val), int(best[1]),
                     time.perf_counter() - t0)


MLP_DEFAULTS = {k: v for k, v in dataclasses.asdict(MLPConfig()).items() if k != "seed"}  # fit_learner's options


def _fit_request(req: FitRequest) -> MLPPolicy:
    """`fit_mlp` of a `fit_learner` request: the options as `MLPConfig` fields, its seed the config's."""
    return fit_mlp(req.X, req.y, MLPConfig(**req.options, seed=req.seed), n_classes=req.n_classes,
                   sample_weight=req.sample_weight)


def _weights(model: MLPPolicy, n_examples: int) -> str:
    return f"{model.n_params:,} weights ({'-'.join(map(str, model.config.hidden))} hidden)"


# exportable: the package holds the network (`cloning.core.policy_net`, model kind "mlp")
register_learner(LearnerSpec("mlp", "MLP", MLP_DEFAULTS, _fit_request, exportable=True, describe_size=_weights))
