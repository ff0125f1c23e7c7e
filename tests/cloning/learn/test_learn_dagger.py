"""cloning.learn.imitation with a toy expert and scikit-learn's DecisionTreeClassifier.

The world: a point on a line, x' = x - 0.4 a + noise; the expert's action is sign(x)
(-1 or +1, so it steers back to 0). The demonstrations cover only |x| >= 0.5 and leave
the learner's threshold at -0.5; the states its own rollouts visit near 0, labelled by
the expert, move it to 0. References: the expert itself (its actions and its episodes),
and the loop written out by hand with `sklearn.base.clone`."""

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.tree import DecisionTreeClassifier

from cloning.learn import MixedPolicy, beta_at, dagger, dagger_loop

GRID = np.linspace(-2, 2, 401)[:, None]
X0 = np.array([[0.5], [1.0], [1.5], [2.0], [-1.5], [-2.0]])  # no demonstration in (-1.5, 0.5)


def expert(states):
    """sign(x) of each state (n, 1), 0 counted positive: (n,) in {-1, +1}."""
    return np.where(np.asarray(states)[:, 0] >= 0, 1, -1)


class World:
    """Rollouts of 20 episodes x 15 steps from x0 ~ U(-2, 2); each call's noise from its own
    seed (the call's number), so a rerun with the same seed replays it exactly. ``log``:
    (visited states (300, 1), executed actions (300,)) of every call."""

    def __init__(self, episodes: int = 20, steps: int = 15):
        self.episodes, self.steps, self.log = episodes, steps, []

    def rollout(self, policy, seed=None):
        rng = np.random.default_rng([0, len(self.log) if seed is None else seed])
        x = rng.uniform(-2, 2, size=self.episodes)
        visited, executed = [], []
        for _ in range(self.steps):
            s = x[:, None]
            a = np.asarray(policy(s))
            visited.append(s)
            executed.append(a)
            x = x - 0.4 * a + rng.normal(0, 0.05, self.episodes)
        self.log.append((np.concatenate(visited), np.concatenate(executed)))
        return self.log[-1][0]


def disagreement(policy, states) -> float:
    return float(np.mean(policy.predict(states) != expert(states)))


@pytest.mark.parametrize("beta", [(), (0.5,)], ids=["beta0", "beta0.5"])
def test_the_learner_approaches_the_expert_over_iterations(beta):
    world = World()
    r = dagger(expert, DecisionTreeClassifier(random_state=0), world.rollout, iterations=4, X=X0, y=expert(X0),
               beta=beta)
    errors = [disagreement(p, GRID) for p in r.policies]
    # the plain clone is wrong on (-0.5, 0); DAgger's rows near 0 fix it
    assert errors[0] > 0.1 and max(errors[1:]) < 0.01 and errors[-1] == 0.0, errors
    # the last policy drives exactly as the expert does (same episodes, same noise)
    last = r.policies[-1]
    np.testing.assert_array_equal(world.rollout(lambda s: last.predict(s), seed=99),
                                  world.rollout(expert, seed=99))
    assert r.beta == tuple(beta_at(beta, i) for i in (1, 2, 3, 4)) and r.visited == (300,) * 4


def test_the_loop_written_out_by_hand_gives_the_same_aggregate_and_policies():
    world, ref_world = World(), World()
    r = dagger(expert, DecisionTreeClassifier(random_state=0), world.rollout, iterations=3, X=X0, y=expert(X0))
    X, y, fits = X0, expert(X0), [DecisionTreeClassifier(random_state=0).fit(X0, expert(X0))]
    for _ in range(3):  # beta 0: the learner of the previous iteration drives
        states = ref_world.rollout(fits[-1].predict)
        X, y = np.concatenate([X, states]), np.concatenate([y, expert(states)])
        fits.append(clone(fits[0]).fit(X, y))
    np.testing.assert_array_equal(r.X, X)
    np.testing.assert_array_equal(r.y, y)
    np.testing.assert_array_equal(r.iteration, np.repeat([0, 1, 2, 3], [len(X0), 300, 300, 300]))
    for mine, ref in zip(r.policies, fits):
        np.testing.assert_array_equal(mine.predict(GRID), ref.predict(GRID))


def test_beta_one_drives_with_the_expert_and_without_demonstrations_the_expert_starts():
    world = World()
    r = dagger(expert, DecisionTreeClassifier(random_state=0), world.rollout, iterations=2, beta=(1.0, 1.0))
    assert r.policies[0] is None and len(r.policies) == 3
    for visited, executed in world.log:  # iteration 1: the expert alone; 2: beta 1, every action the expert's
        np.testing.assert_array_equal(executed, expert(visited))
    assert set(np.unique(r.iteration)) == {1, 2}


def test_mixture_draws_per_state_and_keeps_the_learner_where_the_expert_has_no_label():
    states = np.linspace(-1, 1, 2000)[:, None]
    learner = lambda s: np.full(len(s), 7)  # noqa: E731
    unsure = lambda s: np.where(np.abs(np.asarray(s)[:, 0]) < 0.5, -9, expert(s))  # noqa: E731
    a = MixedPolicy(learner, unsure, 0.3, 1, np.random.default_rng(0), no_label=-9)(states)
    took = a != 7
    assert 0.25 < took.mean() / 0.5 < 0.35  # 30 % of the states the expert can label
    assert not took[np.abs(states[:, 0]) < 0.5].any()
    np.testing.assert_array_equal(a[took], expert(states[took]))


def test_the_expert_s_no_label_states_give_no_rows():
    world = World()
    unsure = lambda s: np.where(np.abs(np.asarray(s)[:, 0]) < 0.1, 0, expert(s))  # noqa: E731
    r = dagger(unsure, DecisionTreeClassifier(random_state=0), world.rollout, iterations=1, X=X0, y=expert(X0),
               no_label=0)
    visited = world.log[0][0]
    np.testing.assert_array_equal(r.X[len(X0):], visited[np.abs(visited[:, 0]) >= 0.1])
    assert 0 not in r.y


def test_dagger_loop_order_and_bad_settings():
    seen = []
    policies, batches = dagger_loop("p0", lambda i, p, b: seen.append((i, p, b)) or f"b{i}",
                                    lambda i, bs: f"p{i}:{'+'.join(bs)}", 3, beta=(0.5, 0.25))
    assert seen == [(1, "p0", 0.5), (2, "p1:b1", 0.25), (3, "p2:b1+b2", 0.0)]
    assert policies == ["p0", "p1:b1", "p2:b1+b2", "p3:b1+b2+b3"] and batches == ["b1", "b2", "b3"]
    tree = DecisionTreeClassifier()
    with pytest.raises(ValueError, match="iterations"):
        dagger(expert, tree, World().rollout, iterations=-1, X=X0, y=expert(X0))
    with pytest.raises(ValueError, match="beta"):
        dagger(expert, tree, World().rollout, iterations=1, beta=(1.5,))
    with pytest.raises(ValueError, match="X, y"):
        dagger(expert, tree, World().rollout, iterations=1, X=X0)
