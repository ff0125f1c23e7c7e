"""The main job, as a list of stages: instructors' demonstrations -> datasets -> J48 ->
exported controllers -> held-out evaluation -> report.

`run_pipeline(config, out_dir)` runs these stages, each a function of its inputs:

    instruct       the autonomous instructor (A* over teleported rollouts, `search.batch`)
                   demonstrates on the training terrains
    dataset        its demonstrations replayed through the simulated sensors, world model
                   and both feature extractors
    select         its training size chosen by task performance on the selection terrains
                   (paper II-D): one tree per fraction of the examples, each run there
    train+export   per cloned controller (instructor x extractor x Robot Stuck on/off): J48
                   on the instructor's examples, exported as a numpy-only package
    dagger         (dagger_iterations) DAgger iterations per tree, one shipped (`cloning.app.dagger`)
    stuck pf       (stuck_pf_choices) each shipped Robot Stuck tree's pf chosen on validation
                   terrains and its package exported again with it (`cloning.app.stuck_pf`)
    evaluate       per controller, episodes on the held-out terrains: the cloned ones and
                   the baselines (Always Forward, Default MDP, the A* oracle, Human Expert)
    report         `cloning.evaluate.report` over all of them

The stages live in `cloning.app.demonstrations` (instruct, dataset) and
`cloning.app.stages` (the rest); what they share is public in `cloning.app.run` (the run
folder, `Run`, stage fingerprints), `cloning.app.training` (examples, J48 fits, export)
and `cloning.app.evaluation` (controllers' episodes); the settings in `cloning.app.config`.

An instructor is a function of the run that returns its labelled examples and how
controllers are cloned from them (`cloning.app.training.TrainingSet`), or None when the configuration gives
it nothing; `cloning.app.stages.TRAINING_SETS` lists them. Two today: the autonomous instructor (the
instruct, dataset and select stages) and the human console's demonstrations
(`PipelineConfig.human_train_dir`: all examples, no sensing footprint). Another
instructor is another function in that list; the stages after it take the list as it is.

The run folder::

    out_dir/
      config.json              the exact configuration and seeds
      run.log                  every `[emu]` line of every run on the folder, with UTC times
                               (`cloning.app.runlog`; a header line starts each run)
      instruct/                demonstration traces (search.batch, resumable) + manifest
      dataset.parquet          labelled examples (both feature sets), every step
      dataset.<extractor>.arff each tree's training set exactly (footprint filter, fraction), for Weka
      dataset.human.parquet    the human demonstrations' examples (with human_train_dir)
      selection.json           training size chosen by task performance
      stuck_pf.json            the Robot Stuck pf sweep and choice (with stuck_pf_choices)
      models/<package>/        exported controller packages (numpy only); rules.txt, every tree as text
      eval/<selection|evaluation>/  finished episodes, one file per controller
      stages.json              the finished stages: their inputs' fingerprints, their outputs' sha256
      pipeline.lock            while a run holds the folder (a second run is refused)
      report/                  the evaluation report: summary.md, results.json, figures, rules,
                               config, rerun recordings

The default is small enough for a 2-core CPU in a few minutes; `PipelineConfig.full()`
is the paper's size (500 evaluation episodes per controller) for a GPU machine.

Resumable: killed and started again with the same configuration on the same folder, a
run keeps what it finished. The instructor's shards are kept by `search.batch`; the
dataset and every controller's episodes (size selection and evaluation) are recorded in
``out_dir/stages.json`` with a fingerprint of everything they depend on (configuration,
input files' contents, the controller package's model file) and the sha256 of the file
they wrote, and are reused only while both match (`cloning.app.run.Stages.reuse`): an
edited or truncated output is redone, with one line on stderr naming it. Training and export are redone (deterministic, and cheap next
to episodes). Training and evaluation terrains come from different seeds and
`check_disjoint` refuses any overlap; the size-selection terrains come from a third seed.
"""

from __future__ import annotations

import os
import time

from cloning.app.config import PipelineConfig
from cloning.app.run import PIPELINE_LOCK, prepare_run
from cloning.app.stages import (
    TRAINING_SETS,
    choose_stuck_pf,
    dagger_stage,
    evaluate_held_out,
    train_and_export,
    write_run_report,
)
from search.shards import folder_lock

__all__ = ["PipelineConfig", "run_pipeline"]


def run_pipeline(cfg: PipelineConfig, out_dir: str, progress: bool = True, scale=None) -> dict:
    """Run the whole pipeline into `out_dir`; returns the report's summary dict. scale: a
    `search.distributed.Scale` runs the instructor's shards, the evaluation episodes of the
    native harness path and the DAgger labels on Ray or local workers, with the same results
    (None: all in this process)."""
    t_start = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    with folder_lock(out_dir, PIPELINE_LOCK, "emu pipeline"):  # a second run on the folder is refused
        run = prepare_run(cfg, out_dir, progress, scale)
        training = [t for instructor in TRAINING_SETS for t in [instructor(run)] if t is not None]
        clones, fits = train_and_export(run, training)
        dagger_clones, curves = dagger_stage(run, training, fits, clones)
        clones, dagger_clones, stuck_pf = choose_stuck_pf(run, clones, dagger_clones, curves)
        results, terrains = evaluate_held_out(run, [c.controller for c in clones + dagger_clones])
        return write_run_report(run, training, clones + dagger_clones, results, terrains, t_start, curves, stuck_pf)

