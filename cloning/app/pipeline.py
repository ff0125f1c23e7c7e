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

An instructor is a function of the run that returns its labelled examples and how
controllers are cloned from them (`_TrainingSet`), or None when the configuration gives
it nothing; `_INSTRUCTORS` lists them. Two today: the autonomous instructor (the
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
      stages.json              fingerprints of the finished stages
      report/                  the evaluation report: summary.md, results.json, figures, rules,
                               config, rerun recordings

The default is small enough for a 2-core CPU in a few minutes; `PipelineConfig.full()`
is the paper's size (500 evaluation episodes per controller) for a GPU machine.

Resumable: killed and started again with the same configuration on the same folder, a
run keeps what it finished. The instructor's shards are kept by `search.batch`; the
dataset and every controller's episodes (size selection and evaluation) are recorded in
``out_dir/stages.json`` with a fingerprint of everything they depend on (configuration,
input files' contents, the controller package's model file) and are reused only when it
matches (`_Stages.reuse`). Training and export are redone (deterministic, and cheap next
to episodes). Training and evaluation terrains come from different seeds and
`check_disjoint` refuses any overlap; the size-selection terrains come from a third seed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable

import numpy as np

from cloning.app import runlog
from cloning.core import features as F
from emu_mjx.files import atomic_target, atomic_write, atomic_write_json, read_json

__all__ = ["PipelineConfig", "run_pipeline"]



@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Sizes and seeds of one pipeline run.

    Attributes:
      train_terrains, train_seed: terrains the autonomous instructor demonstrates on.
      eval_episodes, eval_seed: held-out terrains, one episode each per controller.
      select_episodes, select_seed, select_fractions: training-size selection on the task
        (fractions of the training examples; one random subset per fraction).
      backend: "native" (CPU) or "mjx" (GPU) for the instructor, the dataset replay (JAX), DAgger and evaluation.
      step_budget: control cycles per evaluation episode.
      footprint: the paper's sensing-footprint filter (m) for training examples, or None.
      extractors: feature extractors to clone with.
      stuck_variants: evaluate each cloned tree with the Robot Stuck rule on and/or off.
      laplace: J48's leaves estimate P(a|s) with Weka's Laplace correction (``-A``:
        (n_a + 1) / (n + 8)) instead of relative frequencies, so that no action has P = 0
        and the Robot Stuck rule can leave any leaf (docs/decisions.md, "Robot Stuck").
      stuck_pf: the Robot Stuck rule's penalty factor (docs/decisions.md, "Robot Stuck").
      stuck_pf_choices: candidate penalty factors; when given, the pf of each Robot Stuck tree
        the run ships (every instructor's plain clone and DAgger's shipped iteration) is
        chosen among them on `stuck_pf_terrains` fresh validation terrains of the training
        family (`cloning.app.stuck_pf.choose_setting`: most successes, then fewer stuck), never
        on the held-out ones, and its package re-exported with it (a pf of 1 is the rule
        off). Trees not shipped (the other DAgger iterations, "more data") keep `stuck_pf`.
        (): every tree has `stuck_pf`.
      stuck_pf_terrains: validation terrains for that choice (training-family ids from 1000 on).
      max_expansions: node budget of each 1 m A* search.
      heuristic_weight: w of the instructor's weighted A* (1 = optimal A*; the full size
        uses 2, which finds paths as short with far fewer expansions: docs/instructor.md).
      batch_nodes: K, frontier nodes each search expands per backend call. With w = 2 a
        small K wastes fewer expansions per demonstration step (docs/instructor.md, "Choosing
        K"); a large K takes fewer rounds when few searches run at once.
      instruct_pool: sequences searched together (None: 4 native, 256 MJX); changes
        only speed, not the traces.
      sensor_cell: height-grid cell the simulated range imager casts against (m).
      recordings: episodes per controller written as rerun recordings (a success, then
        failures of each kind: 2 gives one success and one failure where both exist).
      oracle_episodes: held-out episodes of the A* oracle (it plans in the simulator every
        cycle: costly on a CPU, so 0 by default).
      human_dir: the human console's evaluation folder, for the Human Expert baseline
        (its terrains must be disjoint from the training terrains), or None.
      human_train_dir: the human console's demonstrations (its `train/` folder of solved
        runs): the human-instructor controllers of the paper's eight permutations are
        cloned from them (all examples; human steps have no sensing footprint). None:
        only the autonomous instructor's four permutations.
      dagger_iterations: DAgger iterations after the plain clone of each autonomous tree
        (`cloning.app.dagger`; 0: none).
      dagger_terrains: fresh training-family terrains the clone drives per iteration.
      dagger_beta: P(execute the instructor's action) at iterations 1, 2, ...; 0 after.
      dagger_weighting: "none" or "viper" (examples weighted by how much the choice matters).
      dagger_more_data: also clone with as many more instructor demonstrations as DAgger
        added examples ("more data alone", `cloning.app.dagger.more_data`).
    """

    train_terrains: int = 6
    train_seed: int = 11
    eval_episodes: int = 16
    eval_seed: int = 22
    select_episodes: int = 6
    select_seed: int = 33
    select_fractions: tuple[float, ...] = (0.5, 1.0)
    backend: str = "native"
    step_budget: int = 40
    footprint: tuple[float, float] | None = (0.5, 1.0)
    extractors: tuple[str, ...] = ("planes_deviations", "block_patterns")
    stuck_variants: tuple[bool, ...] = (True, False)
    laplace: bool = True
    stuck_pf: float = 0.3
    stuck_pf_choices: tuple[float, ...] = ()
    stuck_pf_terrains: int = 150
    max_expansions: int = 1500
    heuristic_weight: float = 1.0
    batch_nodes: int = 16
    instruct_pool: int | None = None
    sensor_cell: float = 0.01
    recordings: int = 2
    oracle_episodes: int = 0
    human_dir: str | None = None
    human_train_dir: str | None = None
    dagger_iterations: int = 0
    dagger_terrains: int = 6
    dagger_beta: tuple[float, ...] = (0.5,)
    dagger_weighting: str = "none"
    dagger_more_data: bool = True

    def __post_init__(self):
        if not (isinstance(self.stuck_pf, (int, float)) and 0.0 < float(self.stuck_pf) <= 1.0):
            raise ValueError(f"PipelineConfig.stuck_pf: expected a penalty factor 0 < pf <= 1, got {self.stuck_pf!r}")
        if self.stuck_pf_choices:
            self.stuck_sweep_config()  # refused before any work, naming the field
        if not isinstance(self.laplace, bool):
            raise ValueError(f"PipelineConfig.laplace: expected True or False, got {self.laplace!r}")
        self.dagger_config()  # DAgger settings refused before any work, naming the field

    def instructor_config(self):
        """The autonomous instructor's settings (demonstrations and DAgger labels alike)."""
        from search.astar import SearchConfig
        from search.instructor import InstructorConfig

        return InstructorConfig(search=SearchConfig(max_expansions=self.max_expansions, batch_nodes=self.batch_nodes,
                                                    heuristic_weight=self.heuristic_weight))

    def stuck_sweep_config(self):
        """The `cloning.app.stuck_pf.StuckSweepConfig` of the stuck_pf_* fields (the rule's
        memory settings are each package's own)."""
        from cloning.app.stuck_pf import StuckSweepConfig

        try:
            sc = StuckSweepConfig(pfs=tuple(self.stuck_pf_choices), terrains=self.stuck_pf_terrains)
        except ValueError as e:
            raise ValueError(str(e).replace("StuckSweepConfig.pfs", "PipelineConfig.stuck_pf_choices")
                             .replace("StuckSweepConfig.terrains", "PipelineConfig.stuck_pf_terrains")) from None
        used = self.train_terrains + self.dagger_iterations * self.dagger_terrains
        if used > sc.first:  # known before any work; "more data"'s terrains are checked when they exist
            raise ValueError(f"PipelineConfig.stuck_pf_choices: the validation terrains start at training-family id "
                             f"{sc.first}, but the demonstrations and DAgger use ids 0-{used - 1}")
        return sc

    def dagger_config(self):
        """The `cloning.app.dagger.DaggerConfig` of the dagger_* fields."""
        from cloning.app.dagger import DaggerConfig

        return DaggerConfig(iterations=self.dagger_iterations, terrains=self.dagger_terrains, beta=self.dagger_beta,
                            weighting=self.dagger_weighting)

    @staticmethod
    def full() -> "PipelineConfig":
        """The paper's sizes: 500 held-out episodes per controller, many training terrains;
        each shipped tree's Robot Stuck pf chosen on 150 validation terrains; DAgger 3 x 100
        terrains without the beta mixture (beta 0 from iteration 1: the clone drives inside
        the JAX episode loop, docs/decisions.md "Every stage on the device")."""
        return PipelineConfig(train_terrains=400, eval_episodes=500, select_episodes=100,
                              select_fractions=(0.1, 0.25, 0.5, 1.0), backend="mjx", step_budget=60,
                              max_expansions=4000, heuristic_weight=2.0, batch_nodes=2,
                              instruct_pool=1024, sensor_cell=0.005, recordings=3,
                              oracle_episodes=100, dagger_iterations=3, dagger_terrains=100, dagger_beta=(),
                              stuck_pf_choices=(1.0, 0.5, 0.3, 0.2, 0.1))

    @staticmethod
    def small_dagger() -> "PipelineConfig":
        """`emu dagger`'s small default: the small pipeline with weighted A* (w = 2, K = 4,
        600 node expansions) for the demonstrations and the labels alike, and 2 DAgger
        iterations of 4 terrains; a few minutes on a 2-core CPU. (With the small default's
        optimal A*, a clone's off-path states cost the instructor about 1.5 s of CPU per
        label.)"""
        return PipelineConfig(heuristic_weight=2.0, batch_nodes=4, max_expansions=600, dagger_iterations=2,
                              dagger_terrains=4)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PipelineConfig":
        """The configuration `to_dict` wrote (config.json's "pipeline"; lists back to tuples);
        an unknown key is refused, a missing one takes its default."""
        if not isinstance(d, dict):
            raise ValueError(f"PipelineConfig: expected a JSON object of settings, got {type(d).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"PipelineConfig: unknown settings {unknown} (known: {', '.join(sorted(fields))})")
        tuples = ("select_fractions", "footprint", "extractors", "stuck_variants", "dagger_beta", "stuck_pf_choices")
        return cls(**{k: tuple(v) if k in tuples and isinstance(v, list) else v for k, v in d.items()})


def _log(msg: str, run: "_Run | None" = None) -> None:
    """Print ``[emu] msg``; with `run`, also append it to the run folder's run.log (`runlog.RunLog`)."""
    runlog.log(run, msg)


def _fingerprint(obj) -> str:
    """sha256 of a JSON-able description (sorted keys; numbers and strings as JSON writes them)."""
    import hashlib

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _file_sha(path: str) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class _Stages:
    """Finished stages of one run folder: ``stages.json`` maps a stage key to the
    fingerprint of its inputs; a stage is reused only while its fingerprint matches."""

    def __init__(self, out_dir: str):
        self.path = os.path.join(out_dir, "stages.json")
        self.done = {}
        if os.path.exists(self.path):
            with open(self.path) as f:
                self.done = json.load(f)

    def finished(self, key: str, fingerprint: str, *files: str) -> bool:
        return self.done.get(key) == fingerprint and all(os.path.exists(f) for f in files)

    def mark(self, key: str, fingerprint: str) -> None:
        self.done[key] = fingerprint
        atomic_write_json(self.path, self.done)

    def reuse(self, key: str, inputs: dict, path: str, compute: Callable, save: Callable, load: Callable):
        """Stage `key`'s result: ``load(path)`` when it was finished before from the same
        `inputs` (a JSON-able description, fingerprinted), else ``compute()``, written with
        ``save(path, result)`` and marked finished. Returns (result, reused)."""
        fingerprint = _fingerprint(inputs)
        if self.finished(key, fingerprint, path):
            return load(path), True
        result = compute()
        save(path, result)
        self.mark(key, fingerprint)
        return result, False


def _save_results(path: str, r) -> None:
    with atomic_target(path) as tmp:  # the temporary name ends in .npz: np.savez adds nothing
        extra = {} if r.plain_actions is None else {"plain_actions": r.plain_actions}
        np.savez(tmp, controller=np.array(r.controller), outcome=np.asarray(r.outcome, str), steps=r.steps,
                 poses=r.poses, actions=r.actions, **extra)


def _load_results(path: str):
    from cloning.evaluate.harness import EpisodeResults

    z = np.load(path)
    plain = z["plain_actions"] if "plain_actions" in z.files else None
    return EpisodeResults(str(z["controller"]), z["outcome"].astype(object), z["steps"], z["poses"], z["actions"],
                          plain)


def _controller_identity(c) -> dict:
    from cloning.evaluate.cloned import ClonedController

    if isinstance(c, ClonedController):
        ident = {"cloned": _file_sha(c._model_file()), "name": c.name}
        return ident if not c.stuck_override else {**ident, "stuck_override": dict(c.stuck_override)}
    params = None
    if dataclasses.is_dataclass(c):  # its settings: the fields that define it (a simulator it holds does not)
        params = {f.name: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
                  for f in dataclasses.fields(c) if f.compare for v in [getattr(c, f.name)]}
    return {"controller": type(c).__name__, "name": c.name, "params": params}


@dataclasses.dataclass(frozen=True)
class _Run:
    """What every stage reads: the configuration, the run folder and its record of
    finished stages, the three disjoint terrain sets (`TerrainSpec` tuples) and what
    config.json holds."""

    cfg: PipelineConfig
    out_dir: str  # absolute
    progress: bool
    stages: _Stages
    train_specs: tuple
    select_specs: tuple
    eval_specs: tuple
    config: dict  # {"pipeline": cfg.to_dict(), "train_seeds": [...], "eval_seeds": [...]}
    log: runlog.RunLog | None = None  # out_dir/run.log (None: lines are only printed)
    scale: object = None  # search.distributed.Scale: instructor, episodes and labels on workers (None: here)

    @property
    def models_dir(self) -> str:
        return os.path.join(self.out_dir, "models")

    def instructor_config(self):
        """The autonomous instructor's settings (demonstrations and DAgger labels alike)."""
        return self.cfg.instructor_config()

    def dataset_config(self):
        """How every instructor's demonstrations are replayed into examples: on the MJX
        backend in JAX on the device (`cloning.learn.dataset`'s batched replay), else numpy."""
        from cloning.learn.dataset import DatasetConfig

        return DatasetConfig(seed=self.cfg.train_seed, sensor_cell=self.cfg.sensor_cell,
                             backend="jax" if self.cfg.backend == "mjx" else "numpy")


@dataclasses.dataclass(frozen=True)
class _Examples:
    """Labelled examples as J48 trains on them.

    Attributes:
      table: `cloning.learn.dataset` table, one row per demonstration step.
      footprint: the sensing-footprint filter (m) for steps that have a footprint, or None.
      seed: seed of the random subset when a fraction of the examples is kept.
    """

    table: object
    footprint: tuple[float, float] | None
    seed: int


@dataclasses.dataclass(frozen=True)
class _TrainingSet:
    """One instructor's examples and how controllers are cloned from them.

    Attributes:
      instructor: the paper's name for it ("Autonomous", "Human"); starts each controller's label.
      package_prefix: its packages are models/<prefix><extractor>-<stuck|nostuck>.
      examples: its labelled examples.
      fractions: extractor -> fraction of the examples each tree is trained on.
      provenance: extractor -> what each package records of its training (plus "examples").
      notes: entries it adds to the report's configuration.
      fits: extractor -> the `_Fit` of its fraction where one was made already (the size
        selection's candidate); the others are fitted by train+export.
    """

    instructor: str
    package_prefix: str
    examples: _Examples
    fractions: dict
    provenance: dict
    notes: dict
    fits: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)


@dataclasses.dataclass(frozen=True)
class _Clone:
    """An exported cloned controller: the controller, its tree as text, the number of
    examples it was trained on and its number of leaves; what exported it (`_clone`'s fit,
    extractor and provenance), so that it can be exported again with another pf."""

    controller: object  # cloning.evaluate.cloned.ClonedController
    rules: str
    examples: int
    leaves: int
    fit: object = dataclasses.field(default=None, compare=False, repr=False)  # _Fit
    extractor: str | None = None
    provenance: dict | None = dataclasses.field(default=None, compare=False, repr=False)
    stuck: bool = False  # exported with the Robot Stuck rule on


def _training_table(examples: _Examples, fraction: float):
    """The rows J48 trains on: the sensing-footprint filter (autonomous steps; human steps
    have none), then a random `fraction` of them (seed `examples.seed`)."""
    table = examples.table
    if examples.footprint:
        from cloning.learn.dataset import filter_footprint

        table = filter_footprint(table, *examples.footprint, keep_unknown=True)
    if fraction < 1.0 and table.num_rows:
        rng = np.random.default_rng(examples.seed)
        n = table.num_rows
        table = table.take(np.sort(rng.choice(n, max(2, int(round(fraction * n))), replace=False)))
    return table


@dataclasses.dataclass(frozen=True)
class _Fit:
    """One J48 fit: the model (Laplace leaves with ``cfg.laplace``), its rules as text (from
    the training counts: Weka prints the same tree with ``-A``), its training table (the
    rows it saw), their number and the tree's leaves."""

    model: object  # cloning.learn.learners.Model
    rules: str
    table: object
    examples: int
    leaves: int


def _fit_table(table, extractor: str, laplace: bool, sample_weight=None) -> _Fit:
    """J48 on the rows of `table` with `extractor`'s features (one fit; Laplace leaves
    derived from it); sample_weight: (n,) instance weights (None: 1 each)."""
    from cloning.core.tree import num_leaves, to_text
    from cloning.learn.dataset import examples as rows
    from cloning.learn.learners import fit_learner, with_laplace
    from emu_mjx.robot import ACTION_NAMES

    X, y, spec = rows(table, extractor)
    names = [f["name"] for f in spec["features"]]
    units = [f.get("unit", "") for f in spec["features"]]
    plain = fit_learner("j48", X, y, feature_names=names, units=units, class_names=ACTION_NAMES,
                        sample_weight=sample_weight)
    model = with_laplace(plain) if laplace else plain
    return _Fit(model, to_text(plain.tree, names, units, None), table, len(y), int(num_leaves(plain.tree)))


def _fit(examples: _Examples, extractor: str, fraction: float, laplace: bool) -> _Fit:
    """J48 on `fraction` of `examples` with `extractor`'s features."""
    return _fit_table(_training_table(examples, fraction), extractor, laplace)


def _fit_all(jobs: list[tuple]) -> list[_Fit]:
    """`_fit` of each (examples, extractor, fraction, laplace) job: in worker processes
    when there are several jobs and cores (J48 is numpy on one core; a Block Patterns tree
    on 4,000 examples takes 15-20 s), else here. The fits are deterministic: the same
    trees either way. The workers are spawned, not forked (this process may hold JAX's
    threads)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    workers = min(len(jobs), os.cpu_count() or 1)
    if workers < 2:
        return [_fit(*job) for job in jobs]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(_fit, *zip(*jobs)))


def _clone(fit: _Fit, extractor: str, stuck: bool, package: str, label: str, provenance: dict,
           cfg: PipelineConfig, pf: float | None = None) -> _Clone:
    """Export -> controller: `fit` exported to the folder `package` with the Robot Stuck
    rule (penalty factor `pf`, default ``cfg.stuck_pf``) on or off, as the controller called
    `label`."""
    from cloning.core.stuck import StuckParams
    from cloning.deploy.export import export_controller
    from cloning.evaluate.cloned import ClonedController

    export_controller(fit.model, package, extractor=extractor, stuck=StuckParams(pf=cfg.stuck_pf if pf is None else pf),
                      stuck_enabled=stuck, overwrite=True, provenance={**provenance, "examples": fit.examples})
    return _Clone(ClonedController(package, label), fit.rules, fit.examples, fit.leaves, fit, extractor, provenance,
                  stuck)


def episodes_of(controllers, backend, terrains, ec, sense, cfg: PipelineConfig, progress: bool, compiled,
                scale=None) -> list:
    """Each controller's episodes on `terrains` (`EpisodeResults`, in the controllers'
    order). On MJX every controller with a JAX policy (`episodes_jax.policy_for`: the cloned
    trees, Always Forward, Default MDP) runs inside the JAX episode loop, all of them in
    one batch (`run_policies_jax`: the trees share one compiled program, their programs
    from `compiled`, the `CompiledEpisodes` of `backend`); the others (the A* oracle) and
    every controller on the native backend run through the Python harness with the
    exported package's runtime, on the workers of `scale` where given
    (`cloning.evaluate.sharded`: the same results; not the oracle, which plans in this
    process's backend)."""
    from cloning.evaluate.episodes_jax import policy_for, run_policies_jax
    from cloning.evaluate.harness import run_episodes

    controllers = list(controllers)
    policies = [policy_for(c) if cfg.backend == "mjx" else None for c in controllers]
    jax_at = [i for i, p in enumerate(policies) if p is not None]
    out = [None] * len(controllers)
    if jax_at:
        results = run_policies_jax([policies[i] for i in jax_at], backend, terrains, ec, sensor_cell=cfg.sensor_cell,
                                   compiled=compiled)
        for i, r in zip(jax_at, results):
            out[i] = r
    for i, c in enumerate(controllers):
        if out[i] is not None:
            continue
        if scale is not None and cfg.backend == "native" and not hasattr(c, "backend"):
            from cloning.evaluate.sharded import run_episodes_sharded

            out[i] = run_episodes_sharded(c, terrains, ec, scale=scale, backend=cfg.backend,
                                          sensor_cell=cfg.sensor_cell, sensor_seed=ec.seed, progress=progress)
        else:
            out[i] = run_episodes(c, backend, np.arange(len(terrains)), ec, sense=sense, progress=progress)
    return out


def _evaluate(run: _Run, tag: str, controllers, backend, terrains, seed: int, progress: bool, compiled) -> dict:
    """Stage evaluate, per controller: name -> `EpisodeResults` on `terrains` (one episode
    each, noise and episode seed `seed`). A controller whose episodes were finished before
    (same identity, episode settings, terrains, backend and sensor cell) is read back from
    ``eval/<tag>/`` instead of run again; the others run together (`episodes_of`: on MJX in
    one batch of the JAX episode loop). compiled: the `episodes_jax.CompiledEpisodes` of
    `backend`, shared by every evaluation on it."""
    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.harness import EpisodeConfig

    cfg = run.cfg
    sense = make_sensor(terrains, cell=cfg.sensor_cell, seed=seed)
    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=seed)
    out, todo = {}, []
    for c in controllers:
        inputs = {"controller": _controller_identity(c), "episodes": dataclasses.asdict(ec),
                  "terrains": [t.spec.to_json() for t in terrains], "backend": cfg.backend,
                  "sensor_cell": cfg.sensor_cell}
        key, fingerprint = f"episodes/{tag}/{c.name}", _fingerprint(inputs)
        path = os.path.join(run.out_dir, "eval", tag, _fingerprint(c.name)[:16] + ".npz")
        if run.stages.finished(key, fingerprint, path):
            out[c.name] = _load_results(path)
        else:
            todo.append((c, key, fingerprint, path))
    t0 = time.perf_counter()
    for (c, key, fingerprint, path), r in zip(todo, episodes_of([t[0] for t in todo], backend, terrains, ec, sense,
                                                                 cfg, progress, compiled, run.scale)):
        _save_results(path, r)
        run.stages.mark(key, fingerprint)
        out[c.name] = r
    took = runlog.seconds(time.perf_counter() - t0) + (f" for all {len(todo)} run" if len(todo) > 1 else "")
    ran = {t[0].name for t in todo}
    for c in controllers:
        r = out[c.name]
        _log(f"  {c.name}: {runlog.rate(r.successes, r.n)} reached the goal; {runlog.outcomes(r.breakdown())} "
             f"({took if c.name in ran else 'finished before'})", run)
    return out


def _prepare(cfg: PipelineConfig, out_dir: str, progress: bool, scale=None) -> _Run:
    """The run folder, the three terrain sets (checked pairwise disjoint) and config.json;
    scale: the run's workers (`_Run.scale`)."""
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
    log.header(_run_header(cfg))
    return _Run(cfg, out_dir, progress, _Stages(out_dir), tuple(train_specs), tuple(select_specs),
                tuple(eval_specs), config, log, scale)


def _run_header(cfg: PipelineConfig) -> str:
    """run.log's first line of a run: the command line and the settings that differ from
    `PipelineConfig`'s defaults (config.json holds all of them)."""
    import shlex
    import sys

    default = PipelineConfig().to_dict()
    changed = [f"{k}={v}" for k, v in cfg.to_dict().items() if v != default[k]]
    return (f"run: {shlex.join(sys.argv)}; settings: {', '.join(changed) or 'the defaults'} "
            f"(all of them in config.json)")


def _instruct(run: _Run, folder: str = "instruct", n_terrains: int | None = None, first: int = 0
              ) -> tuple[dict, list[str]]:
    """Stage instruct: the autonomous instructor on the training terrains (its shards are
    kept and resumed by `search.batch`), or on `n_terrains` of the training family from id
    `first` into out_dir/`folder`. Returns the batch's summary and its shard files."""
    from search.batch import run_batch

    cfg = run.cfg
    n = cfg.train_terrains if n_terrains is None else n_terrains
    _log(f"4c more data alone: the autonomous instructor on {runlog.count(n)} training-family terrains from id {first} "
         f"(seed {cfg.train_seed}, {cfg.backend})" if first else
         f"1/5 autonomous instructor on {runlog.count(n)} training terrains (seed {cfg.train_seed}, {cfg.backend})",
         run)
    out = os.path.join(run.out_dir, folder)
    summary = run_batch(out, n, cfg.train_seed, cfg.backend, pool=cfg.instruct_pool, config=run.instructor_config(),
                        progress=run.progress, first_terrain=first, scale=run.scale)
    _log(f"    solved {runlog.count(summary.get('solved'))}/{runlog.count(summary.get('terrains'))} terrains, "
         f"{runlog.count(summary.get('steps'))} steps, {runlog.count(summary.get('expansions'))} node expansions", run)
    shards = sorted(os.path.join(out, "shards", f)
                    for f in os.listdir(os.path.join(out, "shards")) if f.endswith(".parquet"))
    return summary, shards


def _dataset(run: _Run, shards: list[str], name: str = "dataset"):
    """Stage dataset: the demonstrations replayed through the simulated sensors, world
    model and feature extractors (reused while the shards' contents and the replay
    settings are the same), written as <name>.parquet (every step; the ARFF files of
    the training sets are written with the trees)."""
    from cloning.learn.dataset import build_dataset, read_dataset, write_dataset

    _log(("2/5 dataset" if name == "dataset" else f"4c {name}")
         + ": replaying demonstrations through sensors, world model and feature extractors", run)
    dcfg = run.dataset_config()
    inputs = {"shards": [(os.path.basename(f), _file_sha(f)) for f in shards], "config": dataclasses.asdict(dcfg)}
    table, reused = run.stages.reuse(name, inputs, os.path.join(run.out_dir, f"{name}.parquet"),
                                     lambda: build_dataset(shards, dcfg, progress=run.progress, scale=run.scale),
                                     write_dataset,
                                     read_dataset)
    if reused:
        _log("    (finished before)", run)
    _log(f"    {runlog.count(table.num_rows)} examples", run)
    if table.num_rows < 4:
        raise RuntimeError("pipeline: the instructor produced too few examples to learn from; "
                           "raise train_terrains or max_expansions")
    return table


def _select(run: _Run, examples: _Examples) -> tuple[dict, dict]:
    """Stage select (paper II-D): per extractor, one tree per fraction of `examples`, each
    exported (models/<extractor>-<fraction>) and run on the selection terrains; the
    fraction with the highest success rate (then the most examples) is kept. Without
    selection terrains, all examples. The candidates are fitted together (`_fit_all`) and
    run in one batch. Writes selection.json. Returns (extractor -> fraction kept,
    extractor -> the curve of candidates, extractor -> the kept candidate's `_Fit`)."""
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from emu_mjx import build_terrain, make_backend

    cfg = run.cfg
    _log(f"3/5 J48 per extractor; training size chosen on {runlog.count(cfg.select_episodes)} selection terrains",
         run)
    terrains = [build_terrain(s) for s in run.select_specs]
    backend = make_backend(cfg.backend, terrains) if terrains else None
    compiled = CompiledEpisodes(backend) if backend is not None else None
    fractions, selection = {}, {}
    jobs = [(ex, frac) for ex in cfg.extractors for frac in (cfg.select_fractions if backend is not None else (1.0,))]
    fits = _fit_all([(examples, ex, frac, cfg.laplace) for ex, frac in jobs])
    candidates = {(ex, frac): _clone(fit, ex, True, os.path.join(run.models_dir, f"{ex}-{frac:g}"),
                                     f"{F.EXTRACTORS[ex].label} ({frac:g})",
                                     {"train_seed": cfg.train_seed, "fraction": frac}, cfg)
                  for (ex, frac), fit in zip(jobs, fits)}
    results = _evaluate(run, "selection", [c.controller for c in candidates.values()], backend, terrains,
                        cfg.select_seed, run.progress, compiled) if backend is not None else {}
    for ex in cfg.extractors:
        curve, shown = [], []
        for (e, frac), c in candidates.items():
            if e != ex:
                continue
            res = results.get(c.controller.name)
            rate = None if res is None else res.successes / max(res.n, 1)
            shown.append(f"{runlog.count(c.examples)} examples -> "
                         + (runlog.rate(res.successes, res.n) if res is not None else "not evaluated"))
            curve.append({"fraction": frac, "examples": c.examples, "success_rate": rate,
                          "package": c.controller.package_dir, "leaves": c.leaves})
        best = max(curve, key=lambda c: (c["success_rate"] or 0.0, c["examples"]))
        fractions[ex], selection[ex] = best["fraction"], curve
        _log(f"    {F.EXTRACTORS[ex].label}: " + ", ".join(shown) + f"; keep {runlog.count(best['examples'])}", run)
    atomic_write_json(os.path.join(run.out_dir, "selection.json"), selection)
    return fractions, selection, {ex: candidates[(ex, f)].fit for ex, f in fractions.items()}


def _autonomous_instructor(run: _Run) -> _TrainingSet:
    """The autonomous instructor: its demonstrations (instruct), their examples (dataset,
    with the sensing-footprint filter) and the training size kept (select)."""
    cfg = run.cfg
    summary, shards = _instruct(run)
    examples = _Examples(_dataset(run, shards), cfg.footprint, cfg.train_seed)
    fractions, selection, fits = _select(run, examples)
    return _TrainingSet("Autonomous", "", examples, fractions,
                        {ex: {"train_seed": cfg.train_seed, "fraction": f} for ex, f in fractions.items()},
                        {"instructor_summary": summary, "selection": selection}, fits)


def _human_instructor(run: _Run) -> _TrainingSet | None:
    """The human console's demonstrations (`PipelineConfig.human_train_dir`, its train/
    folder of solved runs; their terrains must be disjoint from the held-out ones): all
    examples (human steps have no sensing footprint), written as dataset.human.parquet."""
    from cloning.evaluate.harness import check_disjoint
    from cloning.learn.dataset import build_dataset, write_dataset
    from emu_mjx.terrain import TerrainSpec
    from search.traces import read_traces, table_to_episodes

    cfg = run.cfg
    if not cfg.human_train_dir:
        return None
    sub = os.path.join(cfg.human_train_dir, "train")
    folder = sub if os.path.isdir(sub) else cfg.human_train_dir
    files = sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.endswith(".parquet"))
    if not files:
        raise ValueError(f"human_train_dir: no demonstration traces (*.parquet) in {folder!r}")
    specs = [TerrainSpec.from_json(e.terrain_spec) for f in files for e in table_to_episodes(read_traces(f))]
    check_disjoint(specs, run.eval_specs)
    table = build_dataset(files, run.dataset_config(), progress=run.progress, scale=run.scale)
    write_dataset(os.path.join(run.out_dir, "dataset.human.parquet"), table)
    _log(f"    human demonstrations: {runlog.count(len(files))} runs, {runlog.count(table.num_rows)} examples", run)
    return _TrainingSet("Human", "human-", _Examples(table, None, cfg.train_seed),
                        {ex: 1.0 for ex in cfg.extractors}, {ex: {"instructor": "human"} for ex in cfg.extractors}, {})


# The instructors, in the report's order: each a function of the run -> _TrainingSet or None.
_INSTRUCTORS: tuple[Callable[[_Run], _TrainingSet | None], ...] = (_autonomous_instructor, _human_instructor)


def _train_and_export(run: _Run, training: list[_TrainingSet]) -> tuple[list[_Clone], dict]:
    """Stage train+export, per controller: every instructor x extractor x Robot Stuck
    variant (models/<prefix><extractor>-<stuck|nostuck>); every tree's rules in
    models/rules.txt. Returns (the clones, (package prefix, extractor) -> its `_Fit`)."""
    _log("4/5 export: numpy-only controller packages", run)
    clones, fits = [], {}
    todo = [(i, ex) for i, t in enumerate(training) for ex in run.cfg.extractors if ex not in t.fits]
    made = dict(zip(todo, _fit_all([(training[i].examples, ex, training[i].fractions[ex], run.cfg.laplace)
                                    for i, ex in todo])))
    for i, t in enumerate(training):
        for ex in run.cfg.extractors:
            fit = fits[(t.package_prefix, ex)] = t.fits.get(ex) or made[(i, ex)]  # one tree
            for stuck in run.cfg.stuck_variants:
                label = f"{t.instructor} / {F.EXTRACTORS[ex].label} / {'Robot Stuck' if stuck else 'no Robot Stuck'}"
                package = os.path.join(run.models_dir, f"{t.package_prefix}{ex}-{'stuck' if stuck else 'nostuck'}")
                clones.append(_clone(fit, ex, stuck, package, label, t.provenance[ex], run.cfg))
            _training_arff(run, t, ex, fit.table)
    atomic_write(os.path.join(run.models_dir, "rules.txt"),
                 "\n\n".join(f"== {c.controller.name}\n{c.rules}" for c in clones))
    return clones, fits


def _dagger(run: _Run, training: list[_TrainingSet], fits: dict, clones: list[_Clone]) -> tuple[list[_Clone], dict]:
    """Stage dagger (`cloning.app.dagger`), per extractor of the autonomous instructor's
    trees: N iterations from the plain clone, the one to ship chosen on the selection
    terrains. Returns (the clones of iterations 1..N, tree label -> its curve for the
    report, iteration 0 being the plain clone with the Robot Stuck rule)."""
    from cloning.app.dagger import run_dagger, select_iteration
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from emu_mjx import build_terrain, make_backend

    cfg = run.cfg
    auto = next((t for t in training if t.instructor == "Autonomous"), None)
    if not cfg.dagger_iterations or auto is None:
        return [], {}
    dc = cfg.dagger_config()
    _log(f"4b DAgger: {dc.iterations} iteration{'s' if dc.iterations > 1 else ''} x {runlog.count(dc.terrains)} "
         f"fresh terrains per tree (beta "
         f"{', '.join(f'{b:g}' for b in dc.beta) or '0'}, weighting {dc.weighting})", run)
    terrains = [build_terrain(s) for s in run.select_specs]
    backend = make_backend(cfg.backend, terrains) if terrains else None
    compiled = CompiledEpisodes(backend) if backend is not None else None
    out, curves, targets = [], {}, {}
    for ex in cfg.extractors:
        curve = run_dagger(run, dc, auto, ex, fits[(auto.package_prefix, ex)])
        shipped = select_iteration(run, curve, backend, terrains, compiled) if backend is not None else dc.iterations
        plain = next((c.controller.name for c in clones if c.controller.name ==
                      f"{auto.instructor} / {F.EXTRACTORS[ex].label} / Robot Stuck"), None)
        if plain is None:  # no plain clone with the rule among the evaluated ones: evaluate iteration 0's package
            plain = curve[0]["clone"].controller.name
            out.append(curve[0]["clone"])
        curves[F.EXTRACTORS[ex].label] = [
            {"iteration": c["iteration"], "controller": plain if c["iteration"] == 0 else c["clone"].controller.name,
             "examples": c["examples"], "leaves": c["leaves"],
             **{f"labels_{k}": (c["summary"] or {}).get(k) for k in ("states", "labelled", "budget", "exhausted")},
             "selection_rate": c.get("selection_rate"), "shipped": c["iteration"] == shipped,
             "package": c["clone"].controller.package_dir} for c in curve]
        out += [c["clone"] for c in curve[1:]]
        if False in cfg.stuck_variants and shipped > 0:
            ship = curve[shipped]["clone"]
            out.append(dataclasses.replace(ship, controller=_without_rule(ship.controller)))
        targets[ex] = curve[-1]["examples"] - fits[(auto.package_prefix, ex)].examples
        _log(f"    {F.EXTRACTORS[ex].label}: ship DAgger iteration {shipped} (selection success "
             + ", ".join(f"{c['iteration']}: {_selection_rate(c.get('selection_rate'), len(terrains))}"
                         for c in curve) + ")", run)
    if cfg.dagger_more_data:
        from cloning.app.dagger import more_data

        for ex, (clone, _n) in more_data(run, auto, {ex: fits[(auto.package_prefix, ex)] for ex in targets},
                                         targets).items():
            out.append(clone)
            curves[F.EXTRACTORS[ex].label].append(
                {"iteration": None, "controller": clone.controller.name, "examples": clone.examples,
                 "leaves": clone.leaves, "labels_states": None, "labels_labelled": None, "labels_budget": None,
                 "labels_exhausted": None,
                 "selection_rate": None, "shipped": False, "package": clone.controller.package_dir})
    atomic_write_json(os.path.join(run.out_dir, "dagger", "curves.json"), curves)
    return out, curves


def _choose_stuck_pf(run: _Run, clones: list[_Clone], dagger_clones: list[_Clone], curves: dict
                     ) -> tuple[list[_Clone], list[_Clone], dict]:
    """Stage 4c (``stuck_pf_choices``): each shipped Robot Stuck tree (models/<prefix><extractor>-stuck
    and DAgger's shipped iteration) driven with every candidate pf on the validation
    terrains (`cloning.app.stuck_pf.drive_settings`), its pf chosen (`choose_setting`) and
    its package exported again with it; the sweep in stuck_pf.json. Returns (clones, DAgger
    clones) with those packages, and package name -> its chosen pf."""
    from cloning.app.stuck_pf import choose_setting, drive_settings, stuck_pf_markdown, validation_terrains

    cfg = run.cfg
    if not cfg.stuck_pf_choices:
        return clones, dagger_clones, {}
    sc = cfg.stuck_sweep_config()
    shipped = {e["package"] for curve in curves.values() for e in curve if e["shipped"] and e["iteration"]}
    targets = [c for c in clones if c.stuck]
    targets += [c for c in dagger_clones if c.controller.package_dir in shipped and not c.controller.stuck_override]
    packages = {os.path.basename(c.controller.package_dir): c.controller.package_dir for c in targets}
    if not packages:  # no tree ships with the rule (stuck_variants without True, no DAgger)
        return clones, dagger_clones, {}
    specs = validation_terrains(cfg, sc, run.out_dir)
    _log(f"4c Robot Stuck pf: {len(packages)} tree{'s' if len(packages) != 1 else ''} x pf "
         f"{', '.join(f'{pf:g}' for pf in sc.pfs)} on {runlog.count(len(specs))} validation terrains", run)
    inputs = {"packages": {k: _file_sha(os.path.join(v, "emu_controller", "model.json")) for k, v in packages.items()},
              "sweep": dataclasses.asdict(sc), "terrains": [t.to_json() for t in specs], "backend": cfg.backend,
              "step_budget": cfg.step_budget, "sensor_cell": cfg.sensor_cell}
    path = os.path.join(run.out_dir, "stuck_pf.json")

    def sweep():
        rows = drive_settings(packages, specs, cfg, sc, run.progress, run.scale)
        return {"config": {**dataclasses.asdict(sc), "train_seed": cfg.train_seed, "backend": cfg.backend},
                "packages": packages, "rows": rows, "chosen": choose_setting(rows)}

    result, reused = run.stages.reuse("stuck_pf", inputs, path, sweep, atomic_write_json, read_json)
    for line in stuck_pf_markdown(result):
        _log("    " + line, run)
    chosen = {k: float(result["chosen"][k]["pf"]) for k in packages}
    again = {}
    for c in targets:
        key = os.path.basename(c.controller.package_dir)
        choice = {"candidates": list(sc.pfs), "validation_terrains": len(specs),
                  "successes": {f"{r['pf']:g}": r["successes"] for r in result["rows"] if r["tree"] == key}}
        again[c.controller.name] = _clone(c.fit, c.extractor, True, c.controller.package_dir, c.controller.name,
                                       {**c.provenance, "stuck_pf_choice": choice}, cfg, pf=chosen[key])
        _log(f"    {c.controller.name}: pf {chosen[key]:g}" + (" (finished before)" if reused else ""), run)
    return ([again.get(c.controller.name, c) for c in clones], [again.get(c.controller.name, c) for c in dagger_clones],
            chosen)


def _without_rule(c):
    """A `ClonedController` whose package ships with the Robot Stuck rule (a DAgger
    iteration's), driven with the rule off as "<its name> / no Robot Stuck": pf = 1 makes
    every penalty 1, so the runtime takes the tree's first-maximum argmax, as a package
    exported without the rule does (the report's pairing, `report.stuck_rule_rows`)."""
    from cloning.evaluate.cloned import ClonedController
    from cloning.evaluate.report import RULE_OFF

    return ClonedController(c.package_dir, c.name + RULE_OFF, stuck_override=(("pf", 1.0),))


def _selection_rate(rate: float | None, n: int) -> str:
    """A DAgger iteration's success rate on the `n` selection terrains (successes / n, as
    `select_iteration` computes it) as ``3/6 (50 %)``; "not evaluated" without one."""
    return "not evaluated" if rate is None else runlog.rate(int(round(rate * n)), n)


def _training_arff(run: _Run, t: _TrainingSet, extractor: str, table) -> str:
    """dataset.<prefix><extractor>.arff: `table`, the examples `t`'s trees with `extractor`
    were trained on (`_Fit.table`; Weka's J48 on it builds the project's tree), with their
    provenance."""
    from cloning.learn.dataset import export_arff

    about = [f"emu {t.instructor.lower()}-instructor training set for J48 ({extractor}): {table.num_rows} examples",
             f"sensing footprint filter: {t.examples.footprint} m (None: all steps); fraction kept: "
             f"{t.fractions[extractor]:g} (seed {t.examples.seed})",
             f"provenance: {json.dumps(t.provenance[extractor], sort_keys=True, default=str)}",
             f"J48 options: -C 0.25 -M 2{' -A' if run.cfg.laplace else ''}"]
    return export_arff(os.path.join(run.out_dir, f"dataset.{t.package_prefix}{extractor}.arff"), table, extractor,
                       comments=about)


def _evaluate_held_out(run: _Run, cloned: list) -> tuple[dict, list]:
    """Stage evaluate on the held-out terrains: Always Forward, Default MDP and the cloned
    controllers; the A* oracle on the first `oracle_episodes` terrains; the human console's
    recorded runs (Human Expert). Returns (name -> EpisodeResults, the held-out terrains)."""
    from cloning.evaluate.controllers import AlwaysForward
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from cloning.evaluate.harness import check_disjoint
    from emu_mjx import build_terrain, make_backend
    from search.default_mdp import DefaultMDP

    cfg = run.cfg
    _log(f"5/5 evaluation: {runlog.count(cfg.eval_episodes)} held-out episodes per controller (seed {cfg.eval_seed})",
         run)
    terrains = [build_terrain(s) for s in run.eval_specs]
    backend = make_backend(cfg.backend, terrains)
    compiled = CompiledEpisodes(backend)
    results = _evaluate(run, "evaluation", [AlwaysForward(), DefaultMDP(), *cloned], backend, terrains,
                        cfg.eval_seed, run.progress, compiled)
    if cfg.oracle_episodes:
        from search.oracle import AStarOracle

        # the first n held-out terrains (indices 0..n-1 of the same backend); cached like the rest
        n = min(cfg.oracle_episodes, len(terrains))
        results.update(_evaluate(run, "evaluation", [AStarOracle(backend)], backend, terrains[:n], cfg.eval_seed,
                                 run.progress, compiled))
    if cfg.human_dir:
        from cloning.evaluate.human import load_human_results

        human = load_human_results(cfg.human_dir, step_budget=cfg.step_budget)
        check_disjoint(run.train_specs, human.specs())
        results[human.results.controller] = human.results
        _log(f"  Human Expert: {runlog.rate(human.results.successes, human.results.n)} recorded runs reached the goal",
             run)
    return results, terrains


def _report(run: _Run, training: list[_TrainingSet], clones: list[_Clone], results: dict, terrains: list,
            t_start: float, dagger: dict | None = None, stuck_pf: dict | None = None) -> dict:
    """Stage report: `cloning.evaluate.report` into report/, with `recordings` held-out
    episodes of every controller (a success, then failures: `pick_recordings`) as rerun
    recordings and the size selection's learning curve. Returns its summary dict."""
    from cloning.evaluate.harness import EpisodeConfig
    from cloning.evaluate.human import HUMAN_NAME
    from cloning.evaluate.report import pick_recordings, selection_curves, write_report

    cfg = run.cfg
    # every controller but the Human Expert ran episode i on held-out terrain i (the oracle on the first ones)
    recordings = pick_recordings(results, terrains, {n: np.arange(r.n) for n, r in results.items() if n != HUMAN_NAME},
                                 cfg.recordings, episodes=EpisodeConfig(step_budget=cfg.step_budget, seed=cfg.eval_seed),
                                 sensor_cell=cfg.sensor_cell, packages={c.controller.name: c.controller.package_dir
                                                                        for c in clones})
    selection = next((t.notes["selection"] for t in training if t.notes.get("selection")), {})
    config = {**run.config, "wall_time_s": round(time.perf_counter() - t_start, 1)}
    for t in training:
        config.update(t.notes)
    if stuck_pf:
        config["stuck_pf_chosen"] = stuck_pf
    folder = os.path.join(run.out_dir, "report")
    rep = write_report(results, folder, config, {c.controller.name: c.rules for c in clones}, recordings,
                       title="emu pipeline: cloned controllers against the paper's baselines",
                       note=f"Backend {cfg.backend}; {cfg.eval_episodes} held-out episodes per controller.",
                       dagger=dagger, learning_curve=selection_curves(selection, cfg.select_episodes))
    _log(f"report: {folder} ({runlog.seconds(time.perf_counter() - t_start)})", run)
    return rep


def run_pipeline(cfg: PipelineConfig, out_dir: str, progress: bool = True, scale=None) -> dict:
    """Run the whole pipeline into `out_dir`; returns the report's summary dict. scale: a
    `search.distributed.Scale` runs the instructor's shards, the evaluation episodes of the
    native harness path and the DAgger labels on Ray or local workers, with the same results
    (None: all in this process)."""
    t_start = time.perf_counter()
    run = _prepare(cfg, out_dir, progress, scale)
    training = [t for instructor in _INSTRUCTORS for t in [instructor(run)] if t is not None]
    clones, fits = _train_and_export(run, training)
    dagger_clones, curves = _dagger(run, training, fits, clones)
    clones, dagger_clones, stuck_pf = _choose_stuck_pf(run, clones, dagger_clones, curves)
    results, terrains = _evaluate_held_out(run, [c.controller for c in clones + dagger_clones])
    return _report(run, training, clones + dagger_clones, results, terrains, t_start, curves, stuck_pf)
