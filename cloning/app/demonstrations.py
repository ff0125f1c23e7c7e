"""The autonomous instructor's demonstrations of a run: `instruct` (its traces on
training-family terrains, kept and resumed by `search.batch`) and `replay_dataset` (those
traces replayed through the simulated sensors, world model and feature extractors into
labelled examples, reused while their inputs are the same). The pipeline's first two
stages, and DAgger's "more data alone".
"""

from __future__ import annotations

import os

from cloning.app import runlog
from cloning.app.run import Run, file_sha

__all__ = ["instruct", "replay_dataset"]


def instruct(run: Run, folder: str = "instruct", n_terrains: int | None = None, first: int = 0
              ) -> tuple[dict, list[str]]:
    """Stage instruct: the autonomous instructor on the training terrains (its shards are
    kept and resumed by `search.batch`), or on `n_terrains` of the training family from id
    `first` into out_dir/`folder`. Returns the batch's summary and its shard files."""
    from search.batch import run_batch

    cfg = run.cfg
    n = cfg.train_terrains if n_terrains is None else n_terrains
    runlog.log(run, f"4c more data alone: the autonomous instructor on {runlog.count(n)} training-family terrains from id {first} "
         f"(seed {cfg.train_seed}, {cfg.backend})" if first else
         f"1/5 autonomous instructor on {runlog.count(n)} training terrains (seed {cfg.train_seed}, {cfg.backend})")
    out = os.path.join(run.out_dir, folder)
    summary = run_batch(out, n, cfg.train_seed, cfg.backend, pool=cfg.instruct_pool, config=run.cfg.instructor_config(),
                        progress=run.progress, first_terrain=first, scale=run.scale)
    runlog.log(run, f"    solved {runlog.count(summary.get('solved'))}/{runlog.count(summary.get('terrains'))} terrains, "
         f"{runlog.count(summary.get('steps'))} steps, {runlog.count(summary.get('expansions'))} node expansions")
    shards = sorted(os.path.join(out, "shards", f)
                    for f in os.listdir(os.path.join(out, "shards")) if f.endswith(".parquet"))
    return summary, shards


def replay_dataset(run: Run, shards: list[str], name: str = "dataset"):
    """Stage dataset: the demonstrations replayed through the simulated sensors, world
    model and feature extractors (reused while the shards' contents and the replay
    settings are the same), written as <name>.parquet (every step; the ARFF files of
    the training sets are written with the trees)."""
    from cloning.learn.dataset import build_dataset, config_inputs, read_dataset, write_dataset

    runlog.log(run, ("2/5 dataset" if name == "dataset" else f"4c {name}")
         + ": replaying demonstrations through sensors, world model and feature extractors")
    dcfg = run.cfg.dataset_config()
    inputs = {"shards": [(os.path.basename(f), file_sha(f)) for f in shards], "config": config_inputs(dcfg)}
    table, reused = run.stages.reuse(name, inputs, os.path.join(run.out_dir, f"{name}.parquet"),
                                     lambda: build_dataset(shards, dcfg, functions=run.replay, progress=run.progress,
                                                                   scale=run.scale),
                                     write_dataset,
                                     read_dataset)
    if reused:
        runlog.log(run, "    (finished before)")
    runlog.log(run, f"    {runlog.count(table.num_rows)} examples")
    if table.num_rows < 4:
        raise RuntimeError("pipeline: the instructor produced too few examples to learn from; "
                           "raise train_terrains or max_expansions")
    return table

