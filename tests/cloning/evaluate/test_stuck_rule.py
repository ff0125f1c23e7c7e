"""The Robot Stuck rule acts inside the harness's stuck window (issue 21).

A scripted stuck situation: the robot drives into a wall it cannot climb head-on, with an
exported J48 controller whose only leaf says "forward" (Laplace leaf estimate, as the
pipeline exports it). With the rule on, the controller tries another action before the
harness declares the episode stuck; with the rule off it never does. The paper's pf = 0.8
cannot leave that leaf in time, which is why the pipeline's default is smaller.
"""

import numpy as np
import pytest

from cloning.core.stuck import StuckParams, tries_to_switch
from cloning.deploy.export import export_controller
from cloning.evaluate.cloned import ClonedController, make_sensor
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.learn.learners import fit_learner
from emu_mjx import build_terrain, make_backend
from emu_mjx.terrain import TerrainSpec

FORWARD = 1
N_EXAMPLES = 60  # one pure leaf of 60 "forward" demonstrations


@pytest.fixture(scope="module")
def wall():
    h = np.zeros((11, 20))
    h[:, 8:] = 0.15  # a 15 cm step across the corridor at x = 1.3 m (higher walls flip the robot)
    terrain = build_terrain(TerrainSpec(kind="grid", heights=tuple(map(tuple, h)), block_width=0.1,
                                        flat_before=0.5, flat_after=0.0))
    return terrain, make_backend("native", [terrain])


@pytest.fixture(scope="module")
def forward_leaf():
    X = np.random.default_rng(0).normal(size=(N_EXAMPLES, 100)).astype(np.float32)
    return fit_learner("j48", X, np.full(N_EXAMPLES, FORWARD), laplace=True)


def _drive(wall, model, tmp_path, stuck_on: bool, pf: float):
    terrain, backend = wall
    pkg = export_controller(model, str(tmp_path / f"pkg-{stuck_on}-{pf}"), extractor="planes_deviations",
                            stuck=StuckParams(pf=pf), stuck_enabled=stuck_on)
    cfg = EpisodeConfig(step_budget=20, seed=0)
    r = run_episodes(ClonedController(pkg, "forward leaf"), backend, np.zeros(1, int), cfg,
                     sense=make_sensor([terrain], cell=0.01, seed=0))
    return r, cfg


def test_leaf_is_pure_forward_with_laplace_pseudocounts(forward_leaf):
    assert forward_leaf.tree.n_nodes == 1
    p = forward_leaf.predict_proba(np.zeros((1, 100), np.float32))[0]
    np.testing.assert_allclose(p[FORWARD], (N_EXAMPLES + 1) / (N_EXAMPLES + 8))
    assert tries_to_switch(p, 0.5) < EpisodeConfig().stuck_window <= tries_to_switch(p, 0.8)


def test_rule_tries_another_action_inside_the_stuck_window(wall, forward_leaf, tmp_path):
    off, _ = _drive(wall, forward_leaf, tmp_path, stuck_on=False, pf=0.5)
    on, _ = _drive(wall, forward_leaf, tmp_path, stuck_on=True, pf=0.5)
    # without the rule: forward into the step until the harness declares the episode stuck
    assert off.outcome[0] == "stuck" and np.all(off.actions[0, : off.steps[0]] == FORWARD)
    # with it: the same drive (same seeds) until another action is tried, before that cycle
    acts = on.actions[0, : on.steps[0]]
    first_other = int(np.argmax(acts != FORWARD)) if np.any(acts != FORWARD) else None
    assert first_other is not None and first_other < off.steps[0] - 1, (acts, off.steps[0])
    np.testing.assert_array_equal(on.poses[0, : first_other + 1], off.poses[0, : first_other + 1])


def test_paper_pf_cannot_leave_the_leaf_in_time(wall, forward_leaf, tmp_path):
    off, _ = _drive(wall, forward_leaf, tmp_path, stuck_on=False, pf=0.8)
    on, _ = _drive(wall, forward_leaf, tmp_path, stuck_on=True, pf=0.8)
    assert on.outcome[0] == "stuck" and np.all(on.actions[0, : on.steps[0]] == FORWARD)
    assert on.steps[0] == off.steps[0]
