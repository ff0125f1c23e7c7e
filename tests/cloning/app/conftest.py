"""Fixtures of the app tests: one tiny finished pipeline run per test process, shared by the
files that read a run folder and never change it (tests that damage files damage copies)."""

import pytest


@pytest.fixture(scope="session")
def tiny_run_config():
    """The tiny run's `PipelineConfig`: 2 training terrains, 3 held-out episodes of 12
    control cycles, one extractor's tree with the Robot Stuck rule, no selection terrains."""
    from cloning.app.config import PipelineConfig
    from search import SearchConfig

    return PipelineConfig(train_terrains=2, eval_episodes=3, select_episodes=0, step_budget=12,
                          search=SearchConfig(max_expansions=300, heuristic_weight=2.0, batch_nodes=4),
                          extractors=("planes_deviations",), stuck_variants=(True,), recordings=0)


@pytest.fixture(scope="session")
def tiny_pipeline_run(tmp_path_factory, tiny_run_config):
    """The folder of `tiny_run_config`'s finished run (config.json, dataset.parquet, eval/,
    models/planes_deviations-stuck, report/)."""
    from cloning.app.pipeline import run_pipeline

    out = tmp_path_factory.mktemp("tiny_pipeline_run")
    run_pipeline(tiny_run_config, str(out), progress=False)
    return out
