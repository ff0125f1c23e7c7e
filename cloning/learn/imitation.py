"""DAgger (Ross, Gordon & Bagnell 2011) for any expert, any scikit-learn learner, any world.

:func:`dagger` is the whole method in one call::

    result = dagger(expert, DecisionTreeClassifier(), rollout, iterations=5, X=X0, y=y0)

- ``expert(states) -> actions``: the labels, (n,) for a batch of n states (where the
  expert cannot answer it may return ``no_label``: that state gives no row, and the
  mixture keeps the learner's action there);
- ``learner``: a scikit-learn classifier, cloned (``sklearn.base.clone``) and fitted on the
  aggregate at every iteration;
- ``rollout(policy) -> states``: drives the world with ``policy(states) -> actions`` (a
  batch (n, ...) -> (n,)) and returns the states it visited, (m, ...);
- ``features(states) -> X`` (m, d) is what the learner sees of a state (default: the
  states themselves).

Iteration 0 is the learner fitted on the demonstrations ``X``, ``y`` (without them there is
no learner yet and iteration 1 is driven by the expert alone, Ross et al.'s beta_1 = 1).
Iteration i = 1..N: the rollout is driven by the mixture "the expert's action with
probability beta_i, else the learner's of iteration i-1" (:class:`MixedPolicy`;
``beta[i-1]``, 0 past the schedule), the expert labels every visited state, the labelled
rows join the aggregate, and a fresh clone of the learner fitted on all of it is the
policy of iteration i.

:func:`dagger_loop` is the loop alone (collect with the previous policy, fit on every
batch so far), shared with the pipeline's DAgger (`cloning.app.dagger.run_dagger`), whose
iterations collect by driving the exported package and labelling with the A* instructor.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import numpy as np

__all__ = ["DaggerResult", "MixedPolicy", "beta_at", "beta_draws", "dagger", "dagger_loop"]


def beta_at(beta: Sequence[float], i: int) -> float:
    """beta of iteration i (1-based) of the schedule ``beta`` (beta_1, beta_2, ...); 0 past it."""
    return float(beta[i - 1]) if 0 < i <= len(beta) else 0.0


def beta_draws(seed: int, terrain_id, cycle: int) -> np.ndarray:
    """(n,) uniform [0, 1) draws of the beta mixture for terrains (n,) at one cycle: a cycle
    executes the expert's action where its draw is below beta."""
    return np.array([np.random.default_rng([int(seed), 7, int(t), int(cycle)]).random() for t in terrain_id])


def dagger_loop(first, collect: Callable[[int, Any, float], Any], fit: Callable[[int, list], Any],
                iterations: int, beta: Sequence[float] = (), progress: bool = False) -> tuple[list, list]:
    """The DAgger loop: ``batches[i-1] = collect(i, policies[i-1], beta_at(beta, i))`` (what the
    mixture of the expert and policy i-1 visited, labelled) and ``policies[i] = fit(i,
    batches[:i])`` (trained on every batch so far, plus whatever ``fit`` adds, e.g. the
    demonstrations), for i = 1..iterations, from ``policies[0] = first``.

    Returns (policies (iterations + 1,), batches (iterations,)). progress: a tqdm bar over
    the iterations."""
    from tqdm import tqdm

    if not (isinstance(iterations, (int, np.integer)) and iterations >= 0):
        raise ValueError(f"iterations: expected an integer >= 0, got {iterations!r}")
    policies, batches = [first], []
    for i in tqdm(range(1, int(iterations) + 1), desc="DAgger", unit="iteration", disable=not progress):
        batches.append(collect(i, policies[-1], beta_at(beta, i)))
        policies.append(fit(i, list(batches)))
    return policies, batches


@dataclasses.dataclass
class MixedPolicy:
    """``policy(states) -> actions`` of a DAgger iteration: with probability ``beta`` per
    state the expert's action (where it gives one), else ``learner``'s (None: the expert's).

    learner: ``learner(states) -> actions`` or None. expert: ``expert(states) -> actions``.
    beta: P(expert) per state. iteration: the DAgger iteration it drives (1-based).
    rng: the draws, one per state in the order the rollout asks. no_label: the expert's
    "no answer" action (None: it always answers)."""

    learner: Callable | None
    expert: Callable
    beta: float
    iteration: int
    rng: np.random.Generator
    no_label: Any = None

    def __call__(self, states) -> np.ndarray:
        if self.learner is None:
            return np.asarray(self.expert(states))
        actions = np.asarray(self.learner(states))
        if self.beta <= 0:
            return actions
        take = self.rng.random(len(actions)) < self.beta
        if not take.any():
            return actions
        expert = np.asarray(self.expert(states))
        take &= _labelled(expert, self.no_label)
        return np.where(take, expert, actions)


@dataclasses.dataclass(frozen=True)
class DaggerResult:
    """What :func:`dagger` returns.

    policies: (N + 1,) the fitted learner of each iteration (a clone of ``learner``;
      policies[0] is None without demonstrations). X: (rows, d) the aggregate's features,
      y: (rows,) its expert labels, iteration: (rows,) int the iteration whose rollout
      gave each row (0: the demonstrations). beta: (N,) beta of iterations 1..N.
      visited: (N,) int states each iteration's rollout visited (labelled or not).
    """

    policies: list
    X: np.ndarray
    y: np.ndarray
    iteration: np.ndarray
    beta: tuple[float, ...]
    visited: tuple[int, ...]


def _labelled(actions: np.ndarray, no_label) -> np.ndarray:
    """(n,) bool: the expert answered (its action is not ``no_label``)."""
    if no_label is None:
        return np.ones(actions.shape[0], bool)
    return actions != no_label


def dagger(expert: Callable, learner, rollout: Callable, *, iterations: int, beta: Sequence[float] = (),
           X=None, y=None, features: Callable | None = None, no_label=None, seed: int = 0,
           progress: bool = False) -> DaggerResult:
    """DAgger with `expert` (states -> (n,) actions), the scikit-learn classifier `learner`
    and `rollout` (policy -> visited states); see the module docstring.

    iterations: N >= 0. beta: (beta_1, beta_2, ...) P(expert's action) per state at
    iterations 1, 2, ...; 0 after. X (n0, d), y (n0,): demonstrations (None: none).
    features: states -> (m, d) rows (None: the states). no_label: the action the expert
    returns where it has no answer (no row; None: it always answers). seed: of the beta draws.
    progress: a tqdm bar over the iterations."""
    from sklearn.base import clone

    feats = features if features is not None else (lambda s: np.asarray(s))
    if (X is None) != (y is None):
        raise ValueError("X, y: give both demonstrations or neither")
    if any(not (0.0 <= float(b) <= 1.0) for b in beta):
        raise ValueError(f"beta: expected probabilities in [0, 1], got {tuple(beta)!r}")
    X0 = None if X is None else np.asarray(X)
    y0 = None if y is None else np.asarray(y)
    if X0 is not None and (X0.ndim != 2 or y0.shape != (X0.shape[0],)):
        raise ValueError(f"X, y: expected shapes (n, d) and (n,), got {X0.shape} and {y0.shape}")

    def act(est):
        return None if est is None else (lambda states: est.predict(feats(states)))

    def collect(i, est, b):
        policy = MixedPolicy(act(est), expert, b, i, np.random.default_rng([int(seed), i]), no_label)
        states = rollout(policy)
        actions = np.asarray(expert(states))
        keep = _labelled(actions, no_label)
        rows = np.asarray(feats(states))
        return rows[keep], actions[keep], int(len(actions))

    def fit(i, batches):
        Xs = ([X0] if X0 is not None else []) + [b[0] for b in batches]
        ys = ([y0] if y0 is not None else []) + [b[1] for b in batches]
        return clone(learner).fit(np.concatenate(Xs), np.concatenate(ys))

    first = None if X0 is None else clone(learner).fit(X0, y0)
    policies, batches = dagger_loop(first, collect, fit, iterations, tuple(beta), progress)
    parts = ([(X0, y0, 0)] if X0 is not None else []) + [(b[0], b[1], i + 1) for i, b in enumerate(batches)]
    if not parts:
        raise ValueError("dagger: no rows (no demonstrations and 0 iterations)")
    return DaggerResult(policies, np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                        np.concatenate([np.full(len(p[1]), p[2], np.int64) for p in parts]),
                        tuple(beta_at(tuple(beta), i) for i in range(1, int(iterations) + 1)),
                        tuple(b[2] for b in batches))
