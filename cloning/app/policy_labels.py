"""DAgger labels from a teacher policy: a tree distilled from it, VIPER-style (issue 38, item 4).

`DaggerConfig.labeller` "policy" (``--dagger-labeller policy --dagger-teacher FILE``): the
visited states are labelled by a fitted policy (`cloning.learn.teacher.Teacher`, e.g. the MLP
on the height-map patch), with no search at all. DAgger's step 3 replays every visited
state's frames through the dataset path with the noise the clone saw; the replay here also
computes the teacher's extractor (`replay_config`: the same fused world model, one more
extractor of `cloning.core.features`), so each row holds both the student's features (the
tree's extractor) and the teacher's. The label of a state is the teacher's choice on its
own features of that row (`cloning.learn.teacher.teacher_choice`: the argmax of its
``predict_proba``, the first on ties), and the label's weight the margin P(best) -
P(second), which ``DaggerConfig.weighting`` "viper" uses (docs/decisions.md, "A teacher's
weight"). Every visited state is labelled and is a row (a teacher always answers; an
unknown feature is NaN, which the MLP reads as unknown).

`Labels` of the states: action the teacher's, status "teacher", footprint NaN (no search:
no sensing footprint), cost -1, goal_x NaN, expansions 0, weight the margin.

With the beta mixture (`PolicyMixed`), a cycle executes the teacher's action with
probability beta: the teacher drives as a `cloning.evaluate.learner_controller.LearnerController`
(rule off) fed the frames the clone sees, its world model its own, which fuses the same
frames in the same order as the replay, so the action executed is the label made afterwards.

The demonstrations' rows keep the instructor's labels (the teacher was fitted to them);
only DAgger's rows carry the teacher's. What differs from VIPER (Bastani et al. 2018): no
Q function (the weight is the margin), and the iteration shipped is chosen by the
pipeline's `select_iteration` on the selection terrains (VIPER picks the best on the task
too).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cloning.learn.imitation import beta_draws
from cloning.learn.teacher import Teacher, load_teacher
from search.labels import Labels

__all__ = ["PolicyMixed", "executed_labels", "load_checked_teacher", "policy_labels", "replay_config",
           "teacher_controller", "teacher_inputs"]


def load_checked_teacher(path: str, dataset_config) -> Teacher:
    """The teacher in the file `path`, checked against the run's features (`Teacher.check_features`
    with ``dataset_config.features``); ValueError naming DaggerConfig.teacher and the file."""
    from emu_mjx.files import FileError

    try:
        teacher = load_teacher(path)
    except FileError as e:
        raise ValueError(f"DaggerConfig.teacher: {e}") from None
    teacher.check_features(dataset_config.features, f"DaggerConfig.teacher {path!r}")
    return teacher


def teacher_inputs(teacher: Teacher) -> dict:
    """What the labels depend on of the teacher (a stage fingerprint's part): its arrays' sha256 and extractor."""
    return {"sha256": teacher.sha256, "extractor": teacher.extractor}


def replay_config(dataset_config, teacher: Teacher):
    """The `DatasetConfig` that replays the visited states with the teacher's extractor too."""
    return dataclasses.replace(dataset_config, extractors=(*dataset_config.extractors, teacher.extractor))


def policy_labels(teacher: Teacher, X) -> Labels:
    """The `Labels` of n states (module docstring) from the teacher's features X (n, d) there."""
    action, margin = teacher.choose(X)
    n = len(action)
    return Labels(action, np.full(n, "teacher"), np.full(n, math.nan), np.full(n, -1, np.int32),
                  np.full(n, math.nan), np.zeros(n, np.int64), margin)


def executed_labels(actions) -> Labels:
    """Stand-in `Labels` (every state labelled with the action executed there, (V,)) that make
    `dagger`'s replay keep every state as a row before the teacher relabels them."""
    a = np.asarray(actions, np.int32)
    n = len(a)
    return Labels(a, np.full(n, "executed"), np.full(n, math.nan), np.full(n, -1, np.int32), np.full(n, math.nan),
                  np.zeros(n, np.int64), np.zeros(n))


def teacher_controller(teacher: Teacher, dataset_config):
    """The teacher as a controller of its argmax (Robot Stuck rule off) on the run's sensors and features."""
    from cloning.evaluate.learner_controller import LearnerController

    return LearnerController(teacher.model, "teacher (labeller)", teacher.extractor, stuck=None,
                             feature_params=dataset_config.features, sensor_params=dataset_config.sensors)


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyMixed:
    """The clone driving, the teacher's action executed with probability beta (the draws of
    `cloning.learn.imitation.beta_draws`, as with the instructor). The teacher (a
    `LearnerController` with the rule off, `teacher_controller`) senses every cycle's frames."""

    clone: object  # cloning.evaluate.cloned.ClonedController
    teacher: object  # cloning.evaluate.learner_controller.LearnerController
    terrain_id: np.ndarray  # (B,) training-family ids
    seed: int
    beta: float
    name: str = "DAgger (mixed, teacher)"
    needs_frames: bool = True

    def reset(self, batch: int):
        return self.clone.reset(batch), self.teacher.reset(batch)

    def act(self, state, obs):
        clone_state, teacher_state = state
        actions, clone_state = self.clone.act(clone_state, obs)
        _, teacher_state = self.teacher.act(teacher_state, obs)
        taught = self.teacher.plain_actions(teacher_state)  # -1: no frame
        active = np.flatnonzero(taught >= 0)
        take = active[beta_draws(self.seed, self.terrain_id[active], int(obs.step)) < self.beta]
        actions = np.array(actions, np.int32)
        actions[take] = taught[take]
        return actions, (clone_state, teacher_state)

    def plain_actions(self, state):
        return self.clone.plain_actions(state[0])
