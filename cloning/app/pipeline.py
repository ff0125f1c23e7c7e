"""The main job: terrains -> autonomous instructor -> dataset -> J48 -> export -> evaluation -> report.

`run_pipeline(config, out_dir)` writes::

    out_dir/
      config.json              the exact configuration and seeds
      instruct/                demonstration traces (search.batch, resumable) + manifest
      dataset.parquet          labelled examples (both feature sets) + dataset.<extractor>.arff
      models/<extractor>/      exported controller packages (numpy only), tree text
      selection.json           training size chosen by task performance (paper II-D)
      report/                  the evaluation report (cloning.evaluate.report): summary.md, figures,
                               rules, config, rerun recordings

The default is small enough for a 2-core CPU in a few minutes; `PipelineConfig.full()`
is the paper's size (500 evaluation episodes per controller) for a GPU machine.

Resumable: killed and started again with the same configuration on the same folder, a
run keeps what it finished. The instructor's shards are kept by `search.batch`; the
dataset and every controller's episodes (size selection and evaluation) are recorded in
``out_dir/stages.json`` with a fingerprint of everything they depend on (configuration,
input files' contents, the controller package's model file) and are reused only when it
matches. Training and export are redone (deterministic, and cheap next to episodes).
Training and evaluation terrains come from different seeds and `check_disjoint` refuses
any overlap; the size-selection terrains come from a third seed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

__all__ = ["PipelineConfig", "run_pipeline"]

EXTRACTOR_LABELS = {"planes_deviations": "Planes and Deviations", "block_patterns": "Block Patterns"}


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Sizes and seeds of one pipeline run.

    Attributes:
      train_terrains, train_seed: terrains the autonomous instructor demonstrates on.
      eval_episodes, eval_seed: held-out terrains, one episode each per controller.
      select_episodes, select_seed, select_fractions: training-size selection on the task
        (fractions of the training examples; one random subset per fraction).
      backend: "native" (CPU) or "mjx" (GPU) for instructor and evaluation.
      step_budget: control cycles per evaluation episode.
      footprint: the paper's sensing-footprint filter (m) for training examples, or None.
      extractors: feature extractors to clone with.
      stuck_variants: evaluate each cloned tree with the Robot Stuck rule on and/or off.
      max_expansions: node budget of each 1 m A* search.
      heuristic_weight: w of the instructor's weighted A* (1 = optimal A*; the full size
        uses 2: on 8 sequences the same path lengths with a fifth of the expansions,
        docs/instructor.md).
      batch_nodes: K, frontier nodes each search expands per backend call. With w = 2 a
        small K wastes fewer expansions (8 native sequences, w = 2: 11.8 expansions per
        demonstration step at K = 16, 4.2 at K = 4, 2.5 at K = 2, the same steps); a
        large K takes fewer rounds when few searches run at once.
      instruct_pool: sequences searched together (None: 4 native, 256 MJX); changes
        only speed, not the traces.
      sensor_cell: height-grid cell the simulated range imager casts against (m).
      recordings: episodes per controller written as rerun recordings.
      oracle_episodes: held-out episodes of the A* oracle (it plans in the simulator every
        cycle: costly on a CPU, so 0 by default).
      human_dir: the human console's evaluation folder, for the Human Expert baseline
        (its terrains must be disjoint from the training terrains), or None.
      human_train_dir: the human console's demonstrations (its `train/` folder of solved
        runs): the human-instructor controllers of the paper's eight permutations are
        cloned from them (all examples; human steps have no sensing footprint). None:
        only the autonomous instructor's four permutations.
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
    max_expansions: int = 1500
    heuristic_weight: float = 1.0
    batch_nodes: int = 16
    instruct_pool: int | None = None
    sensor_cell: float = 0.01
    recordings: int = 1
    oracle_episodes: int = 0
    human_dir: str | None = None
    human_train_dir: str | None = None

    @staticmethod
    def full() -> "PipelineConfig":
        """The paper's sizes: 500 held-out episodes per controller, many training terrains."""
        return PipelineConfig(train_terrains=400, eval_episodes=500, select_episodes=100,
                              select_fractions=(0.1, 0.25, 0.5, 1.0), backend="mjx", step_budget=60,
                              max_expansions=4000, heuristic_weight=2.0, batch_nodes=2,
                              instruct_pool=1024, sensor_cell=0.005, recordings=3,
                              oracle_episodes=100)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _log(msg: str) -> None:
    print(f"[emu] {msg}", flush=True)


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    os.replace(tmp, path)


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
        _write_json(self.path, self.done)


def _save_results(path: str, r) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}.npz"
    np.savez(tmp, controller=np.array(r.controller), outcome=np.asarray(r.outcome, str), steps=r.steps,
             poses=r.poses, actions=r.actions)
    os.replace(tmp, path)


def _load_results(path: str):
    from cloning.evaluate.harness import EpisodeResults

    z = np.load(path)
    return EpisodeResults(str(z["controller"]), z["outcome"].astype(object), z["steps"], z["poses"], z["actions"])


def _controller_identity(c) -> dict:
    from cloning.evaluate.cloned import ClonedController

    if isinstance(c, ClonedController):
        return {"cloned": _file_sha(c._model_file()), "name": c.name}
    params = None
    if dataclasses.is_dataclass(c):  # its settings: the fields that define it (a simulator it holds does not)
        params = {f.name: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
                  for f in dataclasses.fields(c) if f.compare for v in [getattr(c, f.name)]}
    return {"controller": type(c).__name__, "name": c.name, "params": params}


def _train(table, extractor: str, footprint, fraction: float, seed: int):
    from cloning.learn.dataset import examples, filter_footprint
    from cloning.learn.learners import fit_learner
    from emu_mjx.robot import ACTION_NAMES

    # the footprint filter applies to the autonomous instructor's steps; human steps have none
    t = filter_footprint(table, *footprint, keep_unknown=True) if footprint else table
    X, y, spec = examples(t, extractor)
    if fraction < 1.0 and len(y):
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(len(y), max(2, int(round(fraction * len(y)))), replace=False))
        X, y = X[keep], y[keep]
    names = [f["name"] for f in spec["features"]]
    units = [f.get("unit", "") for f in spec["features"]]
    model = fit_learner("j48", X, y, feature_names=names, units=units, class_names=ACTION_NAMES)
    return model, len(y), names, units


def _evaluate(controllers, backend, terrains, cfg: PipelineConfig, seed: int, progress: bool,
              stages: "_Stages | None" = None, tag: str = ""):
    """Episodes of every controller. On MJX, cloned controllers and Always Forward run with
    the controller inside the JAX loop (`cloning.evaluate.episodes_jax`); on the native backend, and
    for Default MDP, through the Python harness with the exported package's runtime.
    With `stages`, a controller whose episodes were finished before (same fingerprint) is
    read back from ``eval/<tag>/`` instead of run again."""
    from cloning.evaluate.cloned import ClonedController, make_sensor
    from cloning.evaluate.controllers import AlwaysForward
    from cloning.evaluate.episodes_jax import TreePolicy, run_episodes_jax
    from cloning.evaluate.harness import EpisodeConfig, run_episodes

    sense = make_sensor(terrains, cell=cfg.sensor_cell, seed=seed)
    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=seed)
    out = {}
    for c in controllers:
        t0 = time.perf_counter()
        fp = key = path = None
        if stages is not None:
            fp = _fingerprint({"controller": _controller_identity(c), "episodes": dataclasses.asdict(ec),
                               "terrains": [t.spec.to_json() for t in terrains], "backend": cfg.backend,
                               "sensor_cell": cfg.sensor_cell})
            key = f"episodes/{tag}/{c.name}"
            path = os.path.join(os.path.dirname(stages.path), "eval", tag, _fingerprint(c.name)[:16] + ".npz")
            if stages.finished(key, fp, path):
                out[c.name] = r = _load_results(path)
                _log(f"  {c.name}: {r.successes}/{r.n} reached the goal {r.breakdown()} (finished before)")
                continue
        if cfg.backend == "mjx" and isinstance(c, (ClonedController, AlwaysForward)):
            policy = TreePolicy.from_package(c.package_dir, c.name) if isinstance(c, ClonedController) else TreePolicy()
            r = run_episodes_jax(policy, backend, terrains, ec, sensor_cell=cfg.sensor_cell)
        else:
            r = run_episodes(c, backend, np.arange(len(terrains)), ec, sense=sense, progress=progress)
        out[c.name] = r
        if stages is not None:
            _save_results(path, r)
            stages.mark(key, fp)
        _log(f"  {c.name}: {r.successes}/{r.n} reached the goal {r.breakdown()} ({time.perf_counter() - t0:.1f} s)")
    return out


def run_pipeline(cfg: PipelineConfig, out_dir: str, progress: bool = True) -> dict:
    """Run the whole pipeline into `out_dir`; returns the report's summary dict."""
    from cloning.core.stuck import StuckParams
    from cloning.core.tree import num_leaves, to_text
    from cloning.deploy.export import export_controller
    from cloning.evaluate.cloned import ClonedController
    from cloning.evaluate.controllers import AlwaysForward
    from cloning.evaluate.harness import check_disjoint
    from cloning.evaluate.report import Recording, write_report
    from cloning.learn.dataset import DatasetConfig, build_dataset, export_arff, read_dataset, write_dataset
    from emu_mjx import build_terrain, make_backend, random_sequence_specs
    from search.astar import SearchConfig
    from search.batch import run_batch, terrain_specs
    from search.default_mdp import DefaultMDP
    from search.instructor import InstructorConfig

    t_start = time.perf_counter()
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
    _write_json(os.path.join(out_dir, "config.json"), config)

    # 1. The autonomous instructor (A* over teleported rollouts) on the training terrains.
    _log(f"1/5 autonomous instructor on {cfg.train_terrains} training terrains (seed {cfg.train_seed}, {cfg.backend})")
    icfg = InstructorConfig(search=SearchConfig(max_expansions=cfg.max_expansions, batch_nodes=cfg.batch_nodes,
                                                heuristic_weight=cfg.heuristic_weight))
    summary = run_batch(os.path.join(out_dir, "instruct"), cfg.train_terrains, cfg.train_seed, cfg.backend,
                        pool=cfg.instruct_pool, config=icfg, progress=progress)
    _log(f"    solved {summary.get('solved')}/{summary.get('terrains')} terrains, {summary.get('steps')} steps, "
         f"{summary.get('expansions')} node expansions")
    shards = sorted(os.path.join(out_dir, "instruct", "shards", f)
                    for f in os.listdir(os.path.join(out_dir, "instruct", "shards")) if f.endswith(".parquet"))

    # 2. Dataset: replay with simulated sensors -> world model -> both feature extractors.
    _log("2/5 dataset: replaying demonstrations through sensors, world model and feature extractors")
    dcfg = DatasetConfig(seed=cfg.train_seed, sensor_cell=cfg.sensor_cell)
    stages = _Stages(out_dir)
    dataset_path = os.path.join(out_dir, "dataset.parquet")
    dataset_fp = _fingerprint({"shards": [(os.path.basename(f), _file_sha(f)) for f in shards],
                               "config": dataclasses.asdict(dcfg)})
    if stages.finished("dataset", dataset_fp, dataset_path):
        table = read_dataset(dataset_path)
        _log("    (finished before)")
    else:
        table = build_dataset(shards, dcfg)
        write_dataset(dataset_path, table)
        stages.mark("dataset", dataset_fp)
    for ex in cfg.extractors:
        export_arff(os.path.join(out_dir, f"dataset.{ex}.arff"), table, ex)
    _log(f"    {table.num_rows} examples")
    if table.num_rows < 4:
        raise RuntimeError("pipeline: the instructor produced too few examples to learn from; "
                           "raise train_terrains or max_expansions")

    # 3. Train J48 per extractor; choose the training size by task performance.
    _log(f"3/5 J48 per extractor; training size chosen on {cfg.select_episodes} selection terrains")
    select_terrains = [build_terrain(s) for s in select_specs]
    select_backend = make_backend(cfg.backend, select_terrains) if select_terrains else None
    models_dir = os.path.join(out_dir, "models")
    os.makedirs(models_dir, exist_ok=True)
    chosen, selection = {}, {}
    for ex in cfg.extractors:
        curve = []
        for frac in (cfg.select_fractions if select_backend else (1.0,)):
            model, n_train, names, units = _train(table, ex, cfg.footprint, frac, cfg.train_seed)
            pkg = os.path.join(models_dir, f"{ex}-{frac:g}")
            export_controller(model, pkg, extractor=ex, stuck=StuckParams(), stuck_enabled=True, overwrite=True,
                              provenance={"train_seed": cfg.train_seed, "fraction": frac, "examples": n_train})
            rate = None
            if select_backend is not None:
                ctrl = ClonedController(pkg, f"{EXTRACTOR_LABELS[ex]} ({frac:g})")
                r = _evaluate([ctrl], select_backend, select_terrains, cfg, cfg.select_seed, False, stages,
                              "selection")[ctrl.name]
                rate = r.successes / max(r.n, 1)
            curve.append({"fraction": frac, "examples": n_train, "success_rate": rate, "package": pkg,
                          "leaves": int(num_leaves(model.tree))})
        best = max(curve, key=lambda c: (c["success_rate"] or 0.0, c["examples"]))
        chosen[ex] = best
        selection[ex] = curve
        _log(f"    {EXTRACTOR_LABELS[ex]}: " + ", ".join(
            f"{c['examples']} examples -> {c['success_rate']}" for c in curve) + f"; keep {best['examples']}")
    _write_json(os.path.join(out_dir, "selection.json"), selection)

    # 4. Export the chosen trees (Robot Stuck on and off) and read their rules.
    _log("4/5 export: numpy-only controller packages")
    controllers = [AlwaysForward(), DefaultMDP()]
    rules = {}
    for ex, best in chosen.items():
        for stuck in cfg.stuck_variants:
            label = f"Autonomous / {EXTRACTOR_LABELS[ex]} / {'Robot Stuck' if stuck else 'no Robot Stuck'}"
            pkg = os.path.join(models_dir, f"{ex}-{'stuck' if stuck else 'nostuck'}")
            model, n_train, names, units = _train(table, ex, cfg.footprint, best["fraction"], cfg.train_seed)
            export_controller(model, pkg, extractor=ex, stuck=StuckParams(), stuck_enabled=stuck, overwrite=True,
                              provenance={"train_seed": cfg.train_seed, "fraction": best["fraction"],
                                          "examples": n_train})
            controllers.append(ClonedController(pkg, label))
            rules[label] = to_text(model.tree, names, units, None)
    if cfg.human_train_dir:
        from emu_mjx.terrain import TerrainSpec
        from search.traces import read_traces, table_to_episodes

        folder = cfg.human_train_dir
        sub = os.path.join(folder, "train")
        folder = sub if os.path.isdir(sub) else folder
        files = sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.endswith(".parquet"))
        if not files:
            raise ValueError(f"human_train_dir: no demonstration traces (*.parquet) in {folder!r}")
        human_specs = [TerrainSpec.from_json(e.terrain_spec) for f in files for e in table_to_episodes(read_traces(f))]
        check_disjoint(human_specs, eval_specs)
        human_table = build_dataset(files, dcfg)
        write_dataset(os.path.join(out_dir, "dataset.human.parquet"), human_table)
        _log(f"    human demonstrations: {len(files)} runs, {human_table.num_rows} examples")
        for ex in cfg.extractors:
            for stuck in cfg.stuck_variants:
                label = f"Human / {EXTRACTOR_LABELS[ex]} / {'Robot Stuck' if stuck else 'no Robot Stuck'}"
                pkg = os.path.join(models_dir, f"human-{ex}-{'stuck' if stuck else 'nostuck'}")
                model, n_train, names, units = _train(human_table, ex, None, 1.0, cfg.train_seed)
                export_controller(model, pkg, extractor=ex, stuck=StuckParams(), stuck_enabled=stuck,
                                  overwrite=True, provenance={"instructor": "human", "examples": n_train})
                controllers.append(ClonedController(pkg, label))
                rules[label] = to_text(model.tree, names, units, None)
    with open(os.path.join(models_dir, "rules.txt"), "w") as f:
        f.write("\n\n".join(f"== {k}\n{v}" for k, v in rules.items()))

    # 5. Evaluate everything on the held-out terrains and write the report.
    _log(f"5/5 evaluation: {cfg.eval_episodes} held-out episodes per controller (seed {cfg.eval_seed})")
    eval_terrains = [build_terrain(s) for s in eval_specs]
    backend = make_backend(cfg.backend, eval_terrains)
    results = _evaluate(controllers, backend, eval_terrains, cfg, cfg.eval_seed, progress, stages, "evaluation")
    if cfg.oracle_episodes:
        from search.oracle import AStarOracle

        # the first n held-out terrains (indices 0..n-1 of the same backend); cached like the rest
        n = min(cfg.oracle_episodes, len(eval_terrains))
        results.update(_evaluate([AStarOracle(backend)], backend, eval_terrains[:n], cfg, cfg.eval_seed, progress,
                                 stages, "evaluation"))
    if cfg.human_dir:
        from cloning.evaluate.human import load_human_results

        human = load_human_results(cfg.human_dir, step_budget=cfg.step_budget)
        check_disjoint(train_specs, human.specs())
        results[human.results.controller] = human.results
        _log(f"  Human Expert: {human.results.successes}/{human.results.n} recorded runs reached the goal")
    recordings = []
    for name, r in results.items():
        for i in range(min(cfg.recordings, r.n)):
            recordings.append(Recording(f"{name}, terrain {i}", eval_terrains[i], r.poses[i], r.actions[i],
                                        str(r.outcome[i])))
    config["wall_time_s"] = round(time.perf_counter() - t_start, 1)
    config["instructor_summary"] = summary
    config["selection"] = selection
    rep = write_report(results, os.path.join(out_dir, "report"), config, rules, recordings,
                       title="emu pipeline: cloned controllers against the paper's baselines",
                       note=f"Backend {cfg.backend}; {cfg.eval_episodes} held-out episodes per controller.")
    _log(f"report: {os.path.join(out_dir, 'report')} ({time.perf_counter() - t_start:.0f} s)")
    return rep
