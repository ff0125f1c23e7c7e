"""A pipeline run's folder and what every stage reads from it.

`prepare_run(config, out_dir)` makes the folder (config.json, run.log, models/), draws the
three disjoint terrain sets and returns the `Run` every stage takes. `Stages` records the
finished stages in ``out_dir/stages.json`` with a fingerprint of everything each depends
on (`fingerprint`, `file_sha`): a stage is reused only while its fingerprint matches.
`save_results` / `load_results` keep one controller's episodes (`EpisodeResults`) as .npz.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import TYPE_CHECKING, Callable

import numpy as np

from cloning.app import runlog
from emu_mjx.files import atomic_target, atomic_write_json

if TYPE_CHECKING:
    from cloning.app.config import PipelineConfig

__all__ = ["Run", "Stages", "file_sha", "fingerprint", "load_results", "prepare_run", "run_header", "save_results"]


def fingerprint(obj) -> str:
    """sha256 of a JSON-able description (sorted keys; numbers and strings as JSON writes them)."""
    import hashlib

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_sha(path: str) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Stages:
    """Finished stages of one run folder: ``stages.json`` maps a stage key to the
    fingerprint of its inputs; a stage is reused only while its fingerprint matches."""

    def __init__(self, out_dir: str):
        self.path = os.path.join(out_dir, "stages.json")
        self.done = {}
        if os.path.exists(self.path):
            with open(self.path) as f:
                self.done = json.load(f)

    def finished(self, key: str, fp: str, *files: str) -> bool:
        return self.done.get(key) == fp and all(os.path.exists(f) for f in files)

    def mark(self, key: str, fp: str) -> None:
        self.done[key] = fp
        atomic_write_json(self.path, self.done)

    def reuse(self, key: str, inputs: dict, path: str, compute: Callable, save: Callable, load: Callable):
        """Stage `key`'s result: ``load(path)`` when it was finished before from the same
        `inputs` (a JSON-able description, fingerprinted), else ``compute()``, written with
        ``save(path, result)`` and marked finished. Returns (result, reused)."""
        fp = fingerprint(inputs)
        if self.finished(key, fp, path):
            return load(path), True
        result = compute()
        save(path, result)
        self.mark(key, fp)
        return result, False


def save_results(path: str, r) -> None:
    with atomic_target(path) as tmp:  # the temporary name ends in .npz: np.savez adds nothing
        extra = {} if r.plain_actions is None else {"plain_actions": r.plain_actions}
        np.savez(tmp, controller=np.array(r.controller), outcome=np.asarray(r.outcome, str), steps=r.steps,
                 poses=r.poses, actions=r.actions, **extra)


def load_results(path: str):
    from cloning.evaluate.harness import EpisodeResults

    z = np.load(path)
    plain = z["plain_actions"] if "plain_actions" in z.files else None
    return EpisodeResults(str(z["controller"]), z["outcome"].astype(object), z["steps"], z["poses"], z["actions"],
                          plain)



@dataclasses.dataclass(frozen=True)
class Run:
    """What every stage reads: the configuration, the run folder and its record of
    finished stages, the three disjoint terrain sets (`TerrainSpec` tuples) and what
    config.json holds; the JAX replay's compiled functions, shared by every replay of the
    run (demonstrations, DAgger's iterations, "more data")."""

    cfg: PipelineConfig
    out_dir: str  # absolute
    progress: bool
    stages: Stages
    train_specs: tuple
    select_specs: tuple
    eval_specs: tuple
    config: dict  # {"pipeline": cfg.to_dict(), "train_seeds": [...], "eval_seeds": [...]}
    log: runlog.RunLog | None = None  # out_dir/run.log (None: lines are only printed)
    scale: object = None  # search.distributed.Scale: instructor, episodes and labels on workers (None: here)
    replay: object = dataclasses.field(default=None, compare=False, repr=False)  # learn.dataset.ReplayFunctions of the run

    @property
    def models_dir(self) -> str:
        return os.path.join(self.out_dir, "models")




def prepare_run(cfg: PipelineConfig, out_dir: str, progress: bool, scale=None) -> Run:
    """The run folder, the three terrain sets (checked pairwise disjoint) and config.json;
    scale: the run's workers (`Run.scale`)."""
    from cloning.evaluate.harness import check_disjoint
    from emu_mjx import random_sequence_specs
    from search.batch import terrain_specs

    out_dir = os.path.abspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    if len({cfg.train_seed, cfg.eval_seed, cfg.select_seed}) != 3:
        raise ValueError("PipelineConfig: train_seed, eval_seed and select_seed must differ")
    train_specs = terrain_specs(cfg.train_terrains, cfg.train_seed)
    eval_specs = random_sequence_specs(cfg.eval_episodes, cfg.eval_seed)
    select_specs = random_sequence_specs(cfg.select_episodes, cfg.select_seed) if cfg.select_episodes else ()
    check_disjoint(train_specs, eval_specs)
    check_disjoint(train_specs, select_specs)
    check_disjoint(select_specs, eval_specs)
    config = {"pipeline": cfg.to_dict(), "train_seeds": sorted({int(s.seed) for s in train_specs}),
              "eval_seeds": sorted({int(s.seed) for s in eval_specs})}
    atomic_write_json(os.path.join(out_dir, "config.json"), config)
    os.makedirs(os.path.join(out_dir, "models"), exist_ok=True)
    log = runlog.RunLog(os.path.join(out_dir, "run.log"))
    log.header(run_header(cfg))
    from cloning.learn.dataset import ReplayFunctions

    return Run(cfg, out_dir, progress, Stages(out_dir), tuple(train_specs), tuple(select_specs),
                tuple(eval_specs), config, log, scale, ReplayFunctions())


def run_header(cfg: PipelineConfig) -> str:
    """run.log's first line of a run: the command line and the settings that differ from
    `PipelineConfig`'s defaults (config.json holds all of them)."""
    import shlex
    import sys

    default = type(cfg)().to_dict()
    changed = [f"{k}={v}" for k, v in cfg.to_dict().items() if v != default[k]]
    return (f"run: {shlex.join(sys.argv)}; settings: {', '.join(changed) or 'the defaults'} "
            f"(all of them in config.json)")

