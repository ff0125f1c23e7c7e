"""Learning: labelled datasets from demonstration traces (Parquet, ARFF for Weka), J48 as
Weka's C4.5, and scikit-learn learners behind one `Model`."""

from .dataset import DatasetConfig, build_dataset, examples, filter_footprint, read_dataset, write_dataset
from .j48 import J48Config, fit_j48
from .learners import LEARNERS, Model, fit_learner
from .neural import MLPConfig, MLPPolicy, fit_mlp

__all__ = ["DatasetConfig", "build_dataset", "examples", "filter_footprint", "read_dataset", "write_dataset",
           "J48Config", "fit_j48", "LEARNERS", "Model", "fit_learner", "MLPConfig", "MLPPolicy", "fit_mlp"]
