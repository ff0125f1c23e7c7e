"""Evaluation with the controller inside the JAX loop (cloning.evaluate.episodes_jax) against the
Python harness (cloning.evaluate.harness.run_episodes) on the same MJX backend."""

import numpy as np
import pytest

from cloning.evaluate.controllers import AlwaysForward
from cloning.evaluate.episodes_jax import TreePolicy, run_episodes_jax
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from emu_mjx import TerrainSpec, build_terrain, flat_spec, make_backend


@pytest.fixture(scope="module")
def setup():
    wall = np.zeros((11, 11))
    wall[:, 3:] = 0.3
    terrains = [build_terrain(flat_spec(length=2.0, flat_before=0.4, flat_after=0.6)),
                build_terrain(TerrainSpec(kind="grid", heights=tuple(map(tuple, wall)), block_width=0.1,
                                          flat_before=0.4, flat_after=0.6))]
    return terrains, make_backend("mjx", terrains)


def test_always_forward_matches_the_python_harness(setup):
    terrains, be = setup
    cfg = EpisodeConfig(step_budget=9, stuck_window=4, seed=2)
    a = run_episodes(AlwaysForward(), be, np.arange(2), cfg)
    b = run_episodes_jax(TreePolicy(), be, terrains, cfg)
    assert list(a.outcome) == list(b.outcome)
    assert a.outcome[0] == "goal" and a.outcome[1] in ("stuck", "flipped")
    np.testing.assert_array_equal(a.steps, b.steps)
    assert np.nanmax(np.abs(a.poses - b.poses)) < 0.01


def test_a_cloned_tree_runs_inside_the_loop(setup, tmp_path):
    from cloning.core.features import planes_deviations_spec
    from cloning.deploy.export import export_controller
    from cloning.learn.learners import fit_learner

    terrains, be = setup
    d = len(planes_deviations_spec())
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, d)).astype(np.float32)
    X[rng.random(X.shape) < 0.2] = np.nan
    y = np.where(np.nan_to_num(X[:, 0]) > 0, 1, 3)  # forward or spin left
    pkg = export_controller(fit_learner("j48", X, y), str(tmp_path / "pkg"), extractor="planes_deviations")
    policy = TreePolicy.from_package(pkg)
    res = run_episodes_jax(policy, be, terrains, EpisodeConfig(step_budget=2, seed=1))
    assert res.n == 2 and set(res.outcome) <= {"goal", "flipped", "stuck", "left_corridor", "budget"}
    acted = res.actions[res.actions >= 0]
    assert len(acted) > 0 and set(acted.tolist()) <= {1, 3}
