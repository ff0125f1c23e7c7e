"""The Default MDP's decision (`search.default_mdp.plan_actions`), written once for numpy
and jax.numpy: the same actions in both (float64 numpy against JAX in float32 and in
float64), the first maximum on ties, and the planner's obvious choices."""

from types import SimpleNamespace as Observation  # the fields of cloning.evaluate.controllers.Observation it reads

import numpy as np
import pytest

from search import default_mdp
from search.default_mdp import DefaultMDP, plan_actions

PLANNERS = (DefaultMDP(), DefaultMDP(horizon=2, margin=0.1, heading_weight=0.4))


def _random_poses(n: int, seed: int = 0):
    """(pose (n, 3), corridor (n, 2)): robots anywhere in and around corridors of 0.3-1.5 m,
    headings in [-4, 4] rad (some past +-pi, so the heading penalty wraps)."""
    rng = np.random.default_rng(seed)
    pose = np.c_[rng.uniform(0, 3, n), rng.uniform(-0.8, 0.8, n), rng.uniform(-4, 4, n)]
    width, centre = rng.uniform(0.3, 1.5, n), rng.uniform(-0.3, 0.3, n)
    return pose, np.c_[centre - width / 2, centre + width / 2]


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: f"H{p.horizon}")
def test_numpy_and_jax_plan_the_same_actions(planner):
    import jax
    import jax.numpy as jnp

    pose, corridor = _random_poses(1000)
    ref, _ = planner.act(None, Observation(pose=pose, corridor=corridor))
    assert ref.dtype == np.int32 and ref.shape == (1000,) and len(set(ref.tolist())) >= 4
    np.testing.assert_array_equal(ref, plan_actions(pose, corridor, planner, np))
    plan = jax.jit(lambda p, c: plan_actions(p, c, planner, jnp))
    f32 = plan(jnp.asarray(pose, jnp.float32), jnp.asarray(corridor, jnp.float32))
    assert f32.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(f32), ref)
    with jax.enable_x64(True):
        np.testing.assert_array_equal(np.asarray(plan(jnp.asarray(pose), jnp.asarray(corridor))), ref)


def test_ties_go_to_the_first_maximum_in_both(monkeypatch):
    """Actions 2 and 5 with the same (best) effect: every tie between their sequences goes
    to the lower action, in numpy and in JAX."""
    import jax.numpy as jnp

    effects = np.zeros((8, 3))
    effects[[2, 5]] = (0.2, 0.0, 0.0)
    monkeypatch.setattr(default_mdp, "FLAT_GROUND_EFFECTS", effects)
    pose, corridor = np.zeros((3, 3)), np.tile([-1.0, 1.0], (3, 1))
    for xp in (np, jnp):
        assert np.asarray(plan_actions(xp.asarray(pose), xp.asarray(corridor), DefaultMDP(), xp)).tolist() == [2] * 3


def test_the_planner_drives_forward_and_back_into_the_corridor():
    corridor = np.tile([-0.5, 0.5], (3, 1))
    pose = np.array([[0.0, 0.0, 0.0],  # centred, heading +x: straight forward
                     [0.0, 0.3, 0.0],  # near the left edge: forward, turning right
                     [0.0, 0.0, np.pi]])  # facing backwards: reverse (the heading penalty is mild)
    actions, _ = DefaultMDP().act(None, Observation(pose=pose, corridor=corridor))
    assert actions[0] == 1 and actions[1] == 2 and actions[2] in (5, 6, 7)
