"""Learning: labelled datasets from demonstration traces (Parquet, ARFF for Weka), J48 as
Weka's C4.5, and the registry of learners (`LEARNERS`: J48, CART, SVM, kNN, AdaBoost
behind one `Model`, and the MLP), fitted by `fit_learner`.

Each learner registers itself when its module is imported: the built-in ones in
`learners`, the MLP in `neural`; a new learner's module is imported here, after them
(docs/extending.md, "A new learner")."""

from .dataset import DatasetConfig, build_dataset, examples, filter_footprint, read_dataset, write_dataset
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

__all__ = ["DatasetConfig", "build_dataset", "examples", "filter_footprint", "read_dataset", "write_dataset",
           "J48Config", "fit_j48", "LEARNERS", "FitRequest", "LearnerSpec", "Model", "check_features", "fit_learner",
           "learner_spec", "register_learner", "unregister_learner", "MLPConfig", "MLPPolicy", "fit_mlp"]
