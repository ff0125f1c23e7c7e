"""The Robot Stuck rule acts inside the harness's stuck window (issue 21).

A scripted stuck situation: the robot drives into a wall it cannot climb head-on, with an
exported J48 controller whose only leaf says "forward" (Laplace leaf estimate, as the
pipeline exports it). With the rule on, the controller tries another action before the
harness declares the episode stuck; with the rule off it never does. The paper's pf = 0.8
cannot leave that leaf in time, which is why the pipeline's default is smaller.

Both evaluation paths record the action without the rule (`EpisodeResults.plain_actions`):
the numpy harness as the package runtime's argmax P(a|s), the JAX loop as the tree's (its test is in
test_episodes_jax.py, where it runs in that file's compiled tree program).
"""

import os

import numpy as np
import pytest

from cloning.core.stuck import StuckParams, tries_to_switch
from cloning.deploy.export import export_controller
from cloning.evaluate.cloned import ClonedController, load_runtime, make_sensor
from cloning.evaluate.episodes_jax import TreePolicy
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from emu_mjx import TerrainSpec, build_terrain, make_backend

FORWARD = 1
N_EXAMPLES = 60  # tests/conftest.py forward_leaf: one pure leaf of 60 "forward" demonstrations


@pytest.fixture(scope="module")
def wall():
    h = np.zeros((11, 20))
    h[:, 8:] = 0.15  # a 15 cm step across the corridor at x = 1.3 m (higher walls flip the robot)
    terrain = build_terrain(TerrainSpec(kind="grid", heights=tuple(map(tuple, h)), block_width=0.1,
                                        flat_before=0.5, flat_after=0.0))
    return terrain, make_backend("native", [terrain])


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
    np.testing.assert_array_equal(off.plain_actions, off.actions)  # nothing changed the tree's choice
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


def test_plain_actions_are_the_runtimes_argmax_and_the_rule_changes_them(wall, forward_leaf, tmp_path):
    """The harness's plain actions against a fresh runtime of the package replaying the
    frames the controller saw: per step the first maximum of its Decision's P(a|s)."""
    terrain, backend = wall
    pkg = export_controller(forward_leaf, str(tmp_path / "pkg"), extractor="planes_deviations",
                            stuck=StuckParams(pf=0.5))
    sense, frames = make_sensor([terrain], cell=0.01, seed=0), []

    def recording(*args):
        out = sense(*args)
        frames.append(out[0])
        return out

    r = run_episodes(ClonedController(pkg, "forward leaf"), backend, np.zeros(1, int),
                     EpisodeConfig(step_budget=20, seed=0), sense=recording)
    n = int(r.steps[0])
    runtime = load_runtime(pkg)
    replay = runtime.Controller(runtime.load_model_file(os.path.join(pkg, "emu_controller", "model.json")))
    decisions = [replay.act(f, explain=False) for f in frames]
    assert len(decisions) == n and r.plain_actions.shape == r.actions.shape
    np.testing.assert_array_equal(r.plain_actions[0, :n], [int(np.argmax(d.proba)) for d in decisions])
    np.testing.assert_array_equal(r.actions[0, :n], [d.action for d in decisions])
    assert np.all(r.plain_actions[0, n:] == -1)
    changed = np.flatnonzero(r.actions[0, :n] != r.plain_actions[0, :n])
    assert len(changed) > 0 and np.all(r.plain_actions[0, changed] == FORWARD)
    assert all(decisions[t].penalty[FORWARD] < 1 for t in changed)  # the rule's penalty made the change


def test_pf_override_drives_as_a_package_exported_with_that_pf(wall, forward_leaf, tmp_path):
    """`ClonedController.stuck_override` (what `emu stuck-pf` sweeps) runs a pf = 0.5 package
    exactly as a package exported with pf = 0.8 runs, on both evaluation paths; the memory's
    settings are overridden alike, and a bad override is refused naming it."""
    terrain, backend = wall
    ref, cfg = _drive(wall, forward_leaf, tmp_path, stuck_on=True, pf=0.8)
    pkg = export_controller(forward_leaf, str(tmp_path / "pkg-override"), extractor="planes_deviations",
                            stuck=StuckParams(pf=0.5))
    over = run_episodes(ClonedController(pkg, "forward leaf", stuck_override=(("pf", 0.8),)), backend, np.zeros(1, int), cfg,
                        sense=make_sensor([terrain], cell=0.01, seed=0))
    np.testing.assert_array_equal(over.actions, ref.actions)
    assert over.outcome[0] == ref.outcome[0] == "stuck"
    assert TreePolicy.from_package(pkg, stuck_override=(("pf", 0.8),)).stuck == StuckParams(pf=0.8)
    assert TreePolicy.from_package(pkg).stuck == StuckParams(pf=0.5)
    wide = (("radius", 0.2), ("heading_tol_deg", 30))
    assert TreePolicy.from_package(pkg, stuck_override=wide).stuck == StuckParams(pf=0.5, radius=0.2,
                                                                                 heading_tol_deg=30.0)
    state = ClonedController(pkg, "forward leaf", stuck_override=wide).reset(1)
    assert state.controllers[0].stuck_params.to_dict() == StuckParams(pf=0.5, radius=0.2, heading_tol_deg=30.0).to_dict()
    with pytest.raises(ValueError, match="unknown settings .'capacity'."):
        TreePolicy.from_package(pkg, stuck_override=(("capacity", 8),))
    with pytest.raises(ValueError, match="StuckParams.pf"):
        ClonedController(pkg, "forward leaf", stuck_override=(("pf", 1.5),)).reset(1)
