"""Learning: labelled datasets from demonstration traces (Parquet, ARFF for Weka), J48 as
Weka's C4.5 (`fit_j48`, and `J48Classifier`, its scikit-learn estimator), the registry of
learners (`LEARNERS`: J48, CART, SVM, kNN, AdaBoost behind one `Model`, and the MLP),
fitted by `fit_learner`, J48 within a leaf budget (`fit_within_leaves`), a teacher policy's
file for distillation (`Teacher`), and DAgger for any expert, learner and world (`dagger`).

Each learner registers itself when its module is imported: the built-in ones in
`learners`, the MLP in `neural`; a new learner's module is imported here, after them
(docs/extending.md, "A new learner"). `J48Classifier` loads on first use (it imports
scikit-learn, about 2 s)."""

from typing import TYPE_CHECKING

from .dataset import DatasetConfig, build_dataset, examples, filter_footprint, read_dataset, write_dataset
from .imitation import DaggerResult, MixedPolicy, beta_at, beta_draws, dagger, dagger_loop
from .j48 import J48Config, fit_j48
from .learners import (
                       LEARNERS,
                       FitRequest,
                       LearnerSpec,
                       Model,
                       check_features,
                       fit_learner,
                       learner_spec,
                       register_learner,
                       unregister_learner,
)
from .neural import MLPConfig, MLPPolicy, fit_mlp
from .teacher import Teacher, load_teacher, save_teacher, teacher_choice
from .tree_size import fit_within_leaves

if TYPE_CHECKING:  # loaded on first use, by __getattr__ below
    from .j48_estimator import J48Classifier

__all__ = ["DatasetConfig", "build_dataset", "examples", "filter_footprint", "read_dataset", "write_dataset",
           "J48Config", "fit_j48", "J48Classifier", "LEARNERS", "FitRequest", "LearnerSpec", "Model", "check_features",
           "fit_learner", "learner_spec", "register_learner", "unregister_learner", "MLPConfig", "MLPPolicy", "fit_mlp",
           "DaggerResult", "MixedPolicy", "beta_at", "beta_draws", "dagger", "dagger_loop", "Teacher", "load_teacher",
           "save_teacher", "teacher_choice", "fit_within_leaves"]


def __getattr__(name):
    if name == "J48Classifier":
        from .j48_estimator import J48Classifier

        return J48Classifier
    raise AttributeError(f"module 'cloning.learn' has no attribute {name!r}")
