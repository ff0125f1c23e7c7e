"""A pipeline run's folder and what every stage reads from it.

`prepare_run(config, out_dir)` makes the folder (config.json, run.log, models/), draws the
three disjoint terrain sets and returns the `Run` every stage takes. `Stages` records the
finished stages in ``out_dir/stages.json`` with a fingerprint of everything each depends
on (`fingerprint`) and the sha256 of what it wrote (`file_sha`): a stage is reused only
while both match.
`save_results` / `load_results` keep one controller's episodes (`EpisodeResults`) as .npz.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import TYPE_CHECKING, Callable

import numpy as np

from cloning.app import runlog
from emu_mjx.files import FileError, atomic_target, atomic_write_json, read_json, read_npz

if TYPE_CHECKING:
    from cloning.app.config import PipelineConfig

__all__ = ["PIPELINE_LOCK", "Run", "Stages", "file_sha", "fingerprint", "load_results", "prepare_run", "read_stages",
           "run_header", "save_results"]


def fingerprint(obj) -> str:
    """sha256 of a JSON-able description (sorted keys; numbers and strings as JSON writes them)."""
    import hashlib

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_sha(path: str) -> str:
    """sha256 (hex) of a file's bytes: `search.shards.file_sha256`, the one file digest."""
    from search.shards import file_sha256

    return file_sha256(path)


PIPELINE_LOCK = "pipeline.lock"  # held by `run_pipeline` for the whole run (`search.shards.folder_lock`)


def read_stages(path: str) -> dict:
    """stages.json's record ({} when absent): stage key -> {"inputs": fingerprint,
    "outputs": {file relative to the run folder: sha256}}. A file that is not a JSON object
    of such entries is set aside (one line on stderr saying why) and every stage is redone;
    an entry of an older run (the fingerprint alone, no outputs) is kept as it is and its
    stage redone when it is asked for (`Stages.finished`)."""
    if not os.path.exists(path):
        return {}
    try:
        return read_json(path, dict)
    except FileError as e:
        _say(f"{path}: unreadable ({e.problem[:120]}); every stage is redone")
        return {}


def _say(line: str) -> None:
    import sys

    print(f"[emu] {line}", file=sys.stderr, flush=True)


class Stages:
    """Finished stages of one run folder: ``stages.json`` maps a stage key to the
    fingerprint of its inputs and the sha256 of each file it wrote (`read_stages`); a
    stage is reused only while both match, so an edited, truncated or swapped output is
    redone (one line on stderr naming the file), never read back."""

    def __init__(self, out_dir: str):
        self.out_dir = os.path.abspath(out_dir)
        self.path = os.path.join(self.out_dir, "stages.json")
        self.done = read_stages(self.path)

    def _name(self, path: str) -> str:
        return os.path.relpath(os.path.abspath(path), self.out_dir)

    def finished(self, key: str, fp: str, *files: str) -> bool:
        """Whether stage ``key`` ran from inputs of fingerprint ``fp`` and each of ``files``
        still holds the bytes it wrote."""
        entry = self.done.get(key)
        if not (isinstance(entry, dict) and entry.get("inputs") == fp and isinstance(entry.get("outputs"), dict)):
            return False
        for f in files:
            want = entry["outputs"].get(self._name(f))
            if not os.path.isfile(f) or want is None:
                return False
            if file_sha(f) != want:
                _say(f"{self._name(f)} changed since stage {key!r} wrote it (its sha256 differs); redoing the stage")
                return False
        return True

    def mark(self, key: str, fp: str, *files: str) -> None:
        """Record stage ``key`` finished from inputs ``fp``, with the sha256 of its ``files``."""
        self.done[key] = {"inputs": fp, "outputs": {self._name(f): file_sha(f) for f in files}}
        atomic_write_json(self.path, self.done)

    def reuse(self, key: str, inputs: dict, path: str, compute: Callable, save: Callable, load: Callable,
              also: tuple = ()):
        """Stage `key`'s result: ``load(path)`` when it was finished before from the same
        `inputs` (a JSON-able description, fingerprinted) and ``path`` (and the files of
        ``also`` that ``save`` writes beside it) still hold what it wrote, else ``compute()``,
        written with ``save(path, result)`` and marked finished. A file that matches its
        record yet does not read (`FileError`) is redone too. Returns (result, reused)."""
        fp = fingerprint(inputs)
        if self.finished(key, fp, path, *also):
            try:
                return load(path), True
            except FileError as e:  # its bytes match the record, yet it does not read: redone all the same
                _say(f"{e}; redoing stage {key!r}")
        result = compute()
        save(path, result)
        self.mark(key, fp, path, *also)
        return result, False


def save_results(path: str, r) -> None:
    with atomic_target(path) as tmp:  # the temporary name ends in .npz: np.savez adds nothing
        extra = {} if r.plain_actions is None else {"plain_actions": r.plain_actions}
        np.savez(tmp, controller=np.array(r.controller), outcome=np.asarray(r.outcome, str), steps=r.steps,
                 poses=r.poses, actions=r.actions, **extra)


def load_results(path: str):
    """One controller's `EpisodeResults` from ``save_results``' .npz; ValueError naming the
    file if it does not read as one."""
    from cloning.evaluate.harness import EpisodeResults

    try:
        z = read_npz(path, ("controller", "outcome", "steps", "poses", "actions"), ("plain_actions",))
        return EpisodeResults(str(z["controller"]), z["outcome"].astype(object), z["steps"], z["poses"],
                              z["actions"], z.get("plain_actions"))
    except FileError as e:
        raise FileError(path, f"not an episode results file ({e.problem})") from None
    except (ValueError, TypeError) as e:  # arrays of the wrong kind or shape
        raise FileError(path, f"not an episode results file ({type(e).__name__}: {str(e)[:120]})") from None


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

