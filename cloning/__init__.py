"""cloning: from demonstrations to a controller, and its evaluation.

World model and feature extractors (one definition for numpy and jax.numpy), datasets
from traces, learners (J48 as Weka's, scikit-learn's), the tree evaluator, the Robot Stuck
rule, export of the numpy-only controller package, the evaluation harness and the
pipeline. Names load lazily, so `import cloning.features` stays numpy-only.
"""

import importlib

_EXPORTS = {
    "WorldModelParams": "world_model", "FeatureParams": "features",
    "block_patterns_spec": "features", "planes_deviations_spec": "features",
    "fit_j48": "j48", "J48Config": "j48",
    "Tree": "tree", "predict_proba": "tree", "to_text": "tree", "decision_path_rules": "tree",
    "fit_learner": "learners", "Model": "learners", "LEARNERS": "learners",
    "DatasetConfig": "dataset", "build_dataset": "dataset", "read_dataset": "dataset", "filter_footprint": "dataset",
    "StuckParams": "stuck", "stuck_init": "stuck", "stuck_penalty": "stuck", "stuck_update": "stuck",
    "export_controller": "export",
    "AlwaysForward": "controllers", "DefaultMDP": "controllers", "ClonedController": "cloned",
    "EpisodeConfig": "evaluation", "run_episodes": "evaluation", "wilson_interval": "evaluation",
    "PipelineConfig": "pipeline", "run_pipeline": "pipeline",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"cloning.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'cloning' has no attribute {name!r}")
