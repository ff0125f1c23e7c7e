"""Any fitted learner in the harness: the runtime's features, the learner's P(a|s), the Robot Stuck rule.

`LearnerController` drives B robots with a model that gives P(a|s) for feature rows
(`cloning.learn.learners.Model` of any kind: j48, cart, svm, knn, adaboost; or the MLP
of `cloning.learn.neural`). Each cycle, for each robot with a frame:

1. features: `cloning.core.features.step_extractor` fuses the frame into the robot's world
   model and computes the vector of the controller's extractor (any of
   `cloning.core.features.EXTRACTORS`), exactly as the dataset replay made the training
   examples (`cloning.learn.dataset`, by ``features.step``) and as the exported runtime
   computes them (its feature code is a verbatim copy of `cloning.core`, tested against
   ``features.step``); a dropped frame gives all NaN;
2. P(a|s) = ``model.predict_proba`` of the active robots' rows in one call (n, 8);
3. the action: with the rule on (``stuck`` a `StuckParams`), `cloning.core.stuck.stuck_act`
   on the frame's tracked pose, as the runtime's ``Controller.decide``; with it off
   (``stuck=None``), the first most probable action.

So a J48 model here decides exactly as its exported package (tests/cloning/evaluate/
test_learner_controller.py holds both that and every learner against ``predict_proba`` +
the rule on recorded frames). The state is pure: per robot its world store and stuck
memory, replaced (never mutated) each cycle.

Which learners can ship as a numpy-only package: those registered ``exportable``
(`cloning.learn.learners.LEARNERS`): the trees (j48, cart), whose ``Model.tree`` is the
runtime's tree kind, and the MLP, whose network (`cloning.learn.neural.MLPPolicy.net`) is its
"mlp" kind, evaluated by the same `cloning.core.policy_net` in both (`cloning.deploy.export`;
tests/cloning/evaluate/test_learner_controller.py holds an MLP here and its package to the
same decisions on recorded frames). The others cannot today: svm (RBF support vectors + Platt sigmoids), knn (the
whole training set) and adaboost (50 depth-3 trees + an imputer) would need their own
evaluators in the runtime. They run here, with scikit-learn, on the same features.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cloning.core import features as F
from cloning.core import world_model as W
from cloning.core.stuck import StuckParams, stuck_act, stuck_init

__all__ = ["LearnerController", "LearnerState", "frame_features", "camera_of"]

FORWARD = 1  # the action of a robot without a frame, as the cloned controller's


@dataclasses.dataclass(frozen=True)
class LearnerState:
    """The state of B robots: worlds (B `WorldState`), memories (B `StuckState`), plain
    (B,) int32 the last decision without the rule (argmax P(a|s); -1: no frame)."""

    worlds: tuple
    memories: tuple
    plain: np.ndarray


def frame_features(world: W.WorldState, frame, cam: W.Camera, extractor: str,
                   params: F.FeatureParams = F.FeatureParams()) -> tuple[W.WorldState, np.ndarray]:
    """Fuse one sensor frame and return (new world state, the extractor's features (d,)
    float32, NaN = unknown): `cloning.core.features.step_extractor` (numpy) of any
    registered extractor, the vector `cloning.core.features.step` gives for it."""
    world, _, x = F.step_extractor(world, frame, cam, extractor, params, np)
    return world, x


def camera_of(sensor_params=None) -> W.Camera:
    """The range imager of `sensor_params` (None: `emu_mjx.sensors.SensorParams()`) as the
    world model's `Camera` arrays."""
    from emu_mjx.sensors import SensorParams, camera_arrays

    return W.Camera(*camera_arrays(sensor_params or SensorParams()))


@dataclasses.dataclass(frozen=True, eq=False)
class LearnerController:
    """A fitted learner as a batched controller (module docstring).

    Attributes:
      model: any object with ``predict_proba(X (n, d)) -> (n, 8)`` and ``n_features``.
      name: label in reports.
      extractor: the feature extractor the model was trained on (a key of
        `cloning.core.features.EXTRACTORS`).
      stuck: the Robot Stuck rule's settings, or None for the rule off.
      feature_params, sensor_params: as the training examples were made (defaults: the
        dataset's; None sensor_params = `emu_mjx.sensors.SensorParams()`).
    """

    model: object
    name: str
    extractor: str = "planes_deviations"
    stuck: StuckParams | None = StuckParams()
    feature_params: F.FeatureParams = F.FeatureParams()
    sensor_params: object = None
    needs_frames: bool = True

    def __post_init__(self):
        spec = F.extractor(self.extractor).spec(self.feature_params)  # ValueError naming the extractor
        d = getattr(self.model, "n_features", None)
        if d != len(spec):
            raise ValueError(f"LearnerController.model: expected a model of {len(spec)} {self.extractor} features, "
                             f"got n_features {d!r}")
        if self.stuck is not None and not isinstance(self.stuck, StuckParams):
            raise ValueError(f"LearnerController.stuck: expected StuckParams or None, got {type(self.stuck).__name__}")
        object.__setattr__(self, "_cam", camera_of(self.sensor_params))

    def reset(self, batch: int) -> LearnerState:
        sp = self.stuck or StuckParams()
        return LearnerState(tuple(W.init_state(self.feature_params.world, np) for _ in range(batch)),
                            tuple(stuck_init(sp.capacity, np, sp.n_actions) for _ in range(batch)),
                            np.full(batch, -1, np.int32))

    def act(self, state: LearnerState, obs) -> tuple[np.ndarray, LearnerState]:
        """(actions (B,) int32, new state); forward for a robot without a frame."""
        B = len(state.worlds)
        worlds, memories = list(state.worlds), list(state.memories)
        actions = np.full(B, FORWARD, np.int32)
        plain = np.full(B, -1, np.int32)
        active = [i for i, fr in enumerate(obs.frames) if fr is not None]
        if not active:
            return actions, LearnerState(state.worlds, state.memories, plain)
        rows = []
        for i in active:
            worlds[i], x = frame_features(worlds[i], obs.frames[i], self._cam, self.extractor, self.feature_params)
            rows.append(x)
        proba = np.asarray(self.model.predict_proba(np.stack(rows)), np.float64)
        for j, i in enumerate(active):
            plain[i] = int(np.argmax(proba[j]))
            if self.stuck is None:
                actions[i] = plain[i]
            else:
                a, _, memories[i] = stuck_act(memories[i], obs.frames[i].pose, proba[j], np, self.stuck)
                actions[i] = int(a)
        return actions, LearnerState(tuple(worlds), tuple(memories), plain)

    def plain_actions(self, state: LearnerState) -> np.ndarray:
        """(B,) int32: the last `act`'s actions without the Robot Stuck rule (-1: no frame)."""
        return state.plain
