"""cloning: from demonstrations to a controller, and its evaluation, by concern.

Subpackages follow the data flow of docs/design.md; each imports only those before it:

* `cloning.core`      the one numpy / JAX definition that ships onboard (array namespace,
                      world model, features, tree evaluator, Robot Stuck rule); numpy only.
* `cloning.learn`     datasets from traces, ARFF, J48 (as Weka's), scikit-learn learners.
* `cloning.deploy`    export of the numpy-only ``emu_controller`` package.
* `cloning.evaluate`  controllers, the episode harness (numpy and JAX), statistics, report.
* `cloning.console`   the human instructor console.
* `cloning.app`       the pipeline and the ``emu`` command; may import everything.

The names below load lazily, so ``import cloning.core`` stays numpy-only.
"""

import importlib

_EXPORTS = {
    "FeatureParams": "core", "WorldModelParams": "core", "StuckParams": "core", "Tree": "core",
    "DatasetConfig": "learn", "build_dataset": "learn", "fit_learner": "learn", "Model": "learn",
    "export_controller": "deploy",
    "ClonedController": "evaluate", "EpisodeConfig": "evaluate", "run_episodes": "evaluate",
    "PipelineConfig": "app", "run_pipeline": "app",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"cloning.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'cloning' has no attribute {name!r}")
