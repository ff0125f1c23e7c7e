"""Every learner in the harness decides as ``Model.predict_proba`` + the Robot Stuck rule on
recorded frames, with features computed by the exported runtime (the reference: a
verbatim copy of cloning.core shipped in the package), and a J48 model and an MLP decide
exactly as their exported packages do."""

import os

import numpy as np
import pytest

from cloning.core.stuck import StuckParams, stuck_act, stuck_init, tries_to_switch
from cloning.deploy.export import export_controller
from cloning.evaluate.cloned import ClonedController, load_runtime, make_sensor
from cloning.evaluate.controllers import Observation
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.evaluate.learner_controller import LearnerController
from cloning.learn.learners import LEARNERS, fit_learner
from cloning.learn.neural import MLPConfig, fit_mlp
from emu_mjx import build_terrain, make_backend, sequence_spec

EXTRACTOR = "planes_deviations"
T_MOVE, T_STILL = 8, 6  # recorded cycles, then the last frame again (the robot does not move)


class _Recorder:
    """Drives forward and keeps every frame it was given."""

    name, needs_frames = "recorder", True

    def __init__(self):
        self.frames = []

    def reset(self, batch):
        return None

    def act(self, state, obs):
        self.frames.append(list(obs.frames))
        return np.ones(len(obs.pose), np.int32), state


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two robots' frames over T_MOVE + T_STILL cycles, and the runtime's features of them."""
    terrain = build_terrain(sequence_spec(seed=5))
    rec = _Recorder()
    run_episodes(rec, make_backend("native", [terrain]), np.zeros(2, int), EpisodeConfig(step_budget=T_MOVE, seed=3),
                 sense=make_sensor([terrain], cell=0.01, seed=4))
    frames = rec.frames[:T_MOVE] + [rec.frames[T_MOVE - 1]] * T_STILL
    assert all(f is not None for fr in frames for f in fr)
    # the reference features: the exported package's runtime (any tree; features do not depend on it)
    X0 = np.random.default_rng(0).normal(size=(20, 100)).astype(np.float32)
    pkg = export_controller(fit_learner("j48", X0, np.arange(20) % 8), str(tmp_path_factory.mktemp("pkg") / "p"),
                            extractor=EXTRACTOR)
    runtime = load_runtime(pkg)
    X = []
    for b in range(2):
        ctl = runtime.Controller(runtime.load_model_file(os.path.join(pkg, "emu_controller", "model.json")))
        X.append(np.stack([ctl.features(fr[b]) for fr in frames]))
    return frames, np.stack(X), terrain


@pytest.fixture(scope="module")
def models(recorded):
    """Every learner (and the MLP) fitted on jittered copies of the recorded features with
    seeded random labels, so that P(a|s) varies from frame to frame."""
    _, X, _ = recorded
    g = np.random.default_rng(1)
    rows = X.reshape(-1, X.shape[-1])
    Xt = np.concatenate([rows + g.normal(0, 0.01, rows.shape) for _ in range(8)]).astype(np.float32)
    yt = g.integers(0, 8, len(Xt))
    out = {kind: fit_learner(kind, Xt, yt, seed=0, **({"laplace": True} if kind == "j48" else {}))
           for kind in LEARNERS}
    out["mlp"] = fit_mlp(Xt, yt, MLPConfig(hidden=(16,), epochs=5))
    return out


def _drive(controller, frames, terrain):
    state = controller.reset(2)
    acts, plain = [], []
    for t, fr in enumerate(frames):
        obs = Observation(pose=np.stack([f.pose for f in fr]).astype(np.float64),
                          corridor=np.tile([terrain.corridor.y_min, terrain.corridor.y_max], (2, 1)), frames=fr, step=t)
        a, state = controller.act(state, obs)
        acts.append(a)
        if hasattr(controller, "plain_actions"):
            plain.append(controller.plain_actions(state))
    return np.array(acts).T, (np.array(plain).T if plain else None)


def _reference(model, X, frames, stuck):
    """(B, T) actions: predict_proba on the runtime's features, then stuck_act in order."""
    out = np.zeros(X.shape[:2], np.int64)
    for b in range(X.shape[0]):
        P = model.predict_proba(X[b])
        mem = stuck_init(stuck.capacity if stuck else 64)
        for t, fr in enumerate(frames):
            if stuck is None:
                out[b, t] = np.argmax(P[t])
            else:
                a, _, mem = stuck_act(mem, fr[b].pose, P[t], np, stuck)
                out[b, t] = int(a)
    return out


@pytest.mark.parametrize("kind", [*LEARNERS, "mlp"])
def test_actions_are_predict_proba_and_the_stuck_rule(recorded, models, kind):
    frames, X, terrain = recorded
    model = models[kind]
    changed = 0
    for stuck in (StuckParams(pf=0.5), None):
        ctl = LearnerController(model, kind, extractor=EXTRACTOR, stuck=stuck)
        acts, plain = _drive(ctl, frames, terrain)
        np.testing.assert_array_equal(acts, _reference(model, X, frames, stuck))
        np.testing.assert_array_equal(plain, np.argmax(np.stack([model.predict_proba(x) for x in X]), axis=2))
        if stuck is not None:
            changed = int(np.sum(acts != plain))
        else:
            np.testing.assert_array_equal(acts, plain)
    # the robot stands still for T_STILL cycles: where the rule's theory says it leaves the
    # most likely action within them (pf**t P(a*) < P(second)), it must have (cart's pure
    # leaves give P = 1: the rule can never leave them)
    p_still = model.predict_proba(X[:, -1])
    assert (changed > 0) == bool(np.any(tries_to_switch(p_still, 0.5) < T_STILL - 1)), (kind, changed)


def test_j48_decides_as_its_exported_package(recorded, models, tmp_path):
    frames, _, terrain = recorded
    stuck = StuckParams(pf=0.5)
    pkg = export_controller(models["j48"], str(tmp_path / "j48"), extractor=EXTRACTOR, stuck=stuck)
    ours, ours_plain = _drive(LearnerController(models["j48"], "j48", extractor=EXTRACTOR, stuck=stuck), frames, terrain)
    theirs, theirs_plain = _drive(ClonedController(pkg, "j48 package"), frames, terrain)
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(ours_plain, theirs_plain)


def test_mlp_decides_as_its_exported_package(recorded, models, tmp_path):
    """The MLP's package (model kind "mlp"): its runtime's P(a|s) on the recorded feature rows
    is the learner's, and its decisions on the recorded frames, with the Robot Stuck rule and
    without it, are the harness's `LearnerController` ones."""
    frames, X, terrain = recorded
    stuck = StuckParams(pf=0.5)
    model = models["mlp"]
    pkg = export_controller(model, str(tmp_path / "mlp"), extractor=EXTRACTOR, stuck=stuck)
    runtime = load_runtime(pkg)
    ctl = runtime.Controller.load(os.path.join(pkg, "emu_controller", "model.json"))
    assert ctl.kind == "mlp" and ctl.tree is None and ctl.net.hidden == model.config.hidden
    for b in range(X.shape[0]):
        assert np.isnan(X[b]).any() and np.isfinite(X[b]).any()
        np.testing.assert_allclose(ctl.proba(X[b]), model.predict_proba(X[b]), rtol=0, atol=1e-12)
    ours, ours_plain = _drive(LearnerController(model, "mlp", extractor=EXTRACTOR, stuck=stuck), frames, terrain)
    theirs, theirs_plain = _drive(ClonedController(pkg, "mlp package"), frames, terrain)
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(ours_plain, theirs_plain)
    assert np.any(ours != ours_plain)  # standing still, the rule moved the network off its first choice
    np.testing.assert_array_equal(theirs, _reference(model, X, frames, stuck))


def test_refuses_a_model_of_other_features(models):
    with pytest.raises(ValueError, match="block_patterns"):
        LearnerController(models["cart"], "cart", extractor="block_patterns")
    with pytest.raises(ValueError, match="extractor"):
        LearnerController(models["cart"], "cart", extractor="edges")


def test_a_robot_without_a_frame_goes_forward(recorded, models):
    frames, _, terrain = recorded
    ctl = LearnerController(models["knn"], "knn", extractor=EXTRACTOR)
    state = ctl.reset(2)
    obs = Observation(pose=np.zeros((2, 3)), corridor=np.zeros((2, 2)), frames=[None, frames[0][1]])
    a, state = ctl.act(state, obs)
    assert a[0] == 1 and ctl.plain_actions(state)[0] == -1 and ctl.plain_actions(state)[1] >= 0
