"""`emu evaluate PACKAGE...`: exported controller packages on held-out terrains, with the
pipeline's report.

Any package `emu export` or a pipeline run wrote (a run's ``models/<name>``, a user's own
export) is loaded with its own runtime, its code first checked against its export.json
(`cloning.evaluate.cloned.load_runtime`: ``code_sha256``), and driven on one of:

- ``--terrains N --seed S --terrain-kind K``: the first N terrains of a registered kind's
  random set (`emu_mjx.draw_terrain_specs`); by default the pipeline's held-out family
  ("sequence", seed and count of `PipelineConfig`'s ``eval_seed`` and ``eval_episodes``);
- ``--grid FILE`` (repeatable): a user's own height grids (.npy or .csv of block heights in
  m, `emu_mjx.grid_spec_from_file`, cells of ``--grid-cell`` m), ``--grid-episodes``
  episodes on each (physics and sensor noise differ from episode to episode);
- ``--run DIR``: a pipeline run's held-out terrains and episode settings (its config.json:
  ``eval_seed``, ``eval_episodes``, ``step_budget``, the sensor cell, the backend); flags
  given override them. A package of that run then repeats the run's episodes of it.

The episodes run as the pipeline's stage evaluate runs them
(`cloning.app.evaluation.evaluate_controllers`: one episode per terrain, noise and episode
seed S; on MJX every package in one batch of the JAX episode loop), optionally beside
Always Forward and Default MDP (``--baselines``). Into ``--out``: the pipeline's report
(`cloning.evaluate.report.write_report`: summary.md, results.json, success_rate.png,
failures.png, rules/<name>.txt, config.json, recordings/), each controller's episodes
(eval/evaluation/*.npz, `cloning.app.run.save_results`) and stages.json: started again
with the same inputs, finished controllers are read back.

Each package is named in the report by its folder's name (with as many parent folders as
make the names distinct). Every flag is checked, every package loaded and every terrain
built before the output folder is made.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

from cloning.app.config import MAX_SEED, PipelineConfig, load_run_config
from cloning.app.sim_commands import BACKENDS, check_count

__all__ = ["EvaluateSetup", "add_evaluate_arguments", "package_names", "package_rules", "run_evaluate",
           "setup_from_args"]

DEFAULT_KIND = "sequence"  # the pipeline's held-out family (`cloning.app.run.prepare_run`)


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    """`emu evaluate` flags (defaults: `PipelineConfig`'s held-out settings)."""
    from emu_mjx.terrain_specs import draw_names

    d = PipelineConfig()
    p.add_argument("packages", nargs="+", metavar="PACKAGE",
                   help="exported controller package folders (a run's models/<name>, or emu export's --out)")
    p.add_argument("--run", default=None, metavar="DIR",
                   help="a pipeline run folder: its held-out terrains, seed, step budget, sensor cell and backend "
                        "(the flags below override them; default: none)")
    p.add_argument("--terrains", type=int, default=None, metavar="N",
                   help=f"held-out terrains, one episode each (default: {d.eval_episodes}, or the run's)")
    p.add_argument("--seed", type=int, default=None, metavar="S",
                   help=f"seed of the terrains and of the episodes' noise (default: {d.eval_seed}, the pipeline's "
                        f"held-out seed, or the run's)")
    p.add_argument("--terrain-kind", choices=draw_names(), default=None, metavar="K",
                   help=f"a terrain kind's random set, of {', '.join(draw_names())} (default: {DEFAULT_KIND}, "
                        f"the pipeline's held-out family)")
    p.add_argument("--grid", action="append", default=None, metavar="FILE",
                   help="a height grid (.npy or .csv, block heights in m, rows = y) instead of random terrains; "
                        "repeat for several (default: none)")
    p.add_argument("--grid-cell", type=float, default=None, metavar="M",
                   help="side of one --grid cell, m (needed with --grid)")
    p.add_argument("--grid-episodes", type=int, default=None, metavar="N",
                   help="episodes on each --grid terrain, at most 1,000 (default: 1)")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help=f"physics backend: native (CPU) or mjx (GPU) (default: {d.backend}, or the run's)")
    p.add_argument("--step-budget", type=int, default=None, metavar="N",
                   help=f"control cycles per episode (default: {d.step_budget}, or the run's)")
    p.add_argument("--sensor-cell", type=float, default=None, metavar="M",
                   help=f"cell the range imager casts against, m (default: {d.dataset.sensor_cell:g}, or the run's)")
    p.add_argument("--baselines", action="store_true", help="also run Always Forward and Default MDP")
    p.add_argument("--recordings", type=int, default=None, metavar="N",
                   help=f"episodes per controller written as rerun recordings (default: {d.recordings}, "
                        f"or the run's)")
    p.add_argument("--out", default="out/evaluate", metavar="DIR", help="report folder (resumable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


@dataclasses.dataclass(frozen=True)
class EvaluateSetup:
    """What `emu evaluate` runs, every part checked: cfg (a `PipelineConfig` holding the
    episode settings: eval_seed, step_budget, backend, dataset.sensor_cell, recordings),
    packages (absolute folders) and their report names, specs (one `TerrainSpec` per
    episode), where (the terrains in words), config (JSON-able, the report's config.json)."""

    cfg: PipelineConfig
    packages: tuple[str, ...]
    names: tuple[str, ...]
    specs: tuple
    where: str
    config: dict


def _base_config(args: argparse.Namespace) -> PipelineConfig:
    """The episode settings: --run's configuration (or the defaults) with the flags given."""
    if args.run is not None:
        if not os.path.isdir(args.run):
            raise ValueError(f"--run {args.run!r}: no such folder (a pipeline run folder is expected)")
        try:
            cfg = load_run_config(args.run)
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"--run {args.run!r}: {e}") from None
    else:
        cfg = PipelineConfig()
    if args.seed is not None:
        check_count(args.seed, "--seed", 0, MAX_SEED)
    if args.step_budget is not None:
        check_count(args.step_budget, "--step-budget", 1)
    if args.recordings is not None:
        check_count(args.recordings, "--recordings", 0)
    if args.sensor_cell is not None and not (np.isfinite(args.sensor_cell) and 0 < args.sensor_cell <= 1):
        raise ValueError(f"--sensor-cell: expected a cell in (0, 1] m, got {args.sensor_cell}")
    given = {"eval_seed": args.seed, "step_budget": args.step_budget, "backend": args.backend,
             "recordings": args.recordings}
    cfg = dataclasses.replace(cfg, **{k: v for k, v in given.items() if v is not None})
    if args.sensor_cell is not None:
        cfg = dataclasses.replace(cfg, dataset=dataclasses.replace(cfg.dataset, sensor_cell=args.sensor_cell))
    return cfg


def _grid_specs(args: argparse.Namespace) -> tuple[tuple, str, dict]:
    """(specs, the terrains in words, their config entry) of the --grid files."""
    from cloning.app.run import file_sha
    from emu_mjx import grid_spec_from_file

    for flag, value in (("--terrains", args.terrains), ("--terrain-kind", args.terrain_kind)):
        if value is not None:
            raise ValueError(f"{flag}: not with --grid (each grid is one terrain; --grid-episodes N runs N "
                             f"episodes on each)")
    if args.grid_cell is None:
        raise ValueError("--grid-cell: give the side of one grid cell in m with --grid")
    if not (np.isfinite(args.grid_cell) and args.grid_cell > 0):
        raise ValueError(f"--grid-cell: expected the side of one grid cell in m (> 0), got {args.grid_cell}")
    episodes = 1 if args.grid_episodes is None else args.grid_episodes
    check_count(episodes, "--grid-episodes", 1, 1_000)
    specs = []
    for path in args.grid:
        if not os.path.isfile(path):
            raise ValueError(f"--grid {path!r}: no such file")
        try:
            spec = grid_spec_from_file(path, args.grid_cell)
        except ValueError as e:
            raise ValueError(f"--grid {path!r}: {e}") from None
        specs += [spec] * episodes
    where = (f"{len(args.grid)} height grid{'s' if len(args.grid) > 1 else ''} ({args.grid_cell:g} m cells), "
             f"{episodes} episode{'s' if episodes > 1 else ''} each")
    files = [{"file": os.path.abspath(f), "sha256": file_sha(f)} for f in args.grid]
    return tuple(specs), where, {"grids": files, "grid_cell": args.grid_cell, "episodes_per_grid": episodes}


def _terrain_specs(args: argparse.Namespace, cfg: PipelineConfig) -> tuple[tuple, str, dict]:
    """(one spec per episode, the terrains in words, their config entry)."""
    from emu_mjx import draw_terrain_specs
    from emu_mjx.terrain_specs import MAX_SEQUENCES

    if args.grid is not None:
        return _grid_specs(args)
    for flag, value in (("--grid-cell", args.grid_cell), ("--grid-episodes", args.grid_episodes)):
        if value is not None:
            raise ValueError(f"{flag}: only with --grid FILE")
    n = cfg.eval_episodes if args.terrains is None else args.terrains
    check_count(n, "--terrains", 1, MAX_SEQUENCES)
    kind = args.terrain_kind or DEFAULT_KIND
    specs = draw_terrain_specs(kind, n, cfg.eval_seed)
    where = f"{n} {kind} terrain{'s' if n > 1 else ''} of seed {cfg.eval_seed}" + (
        f" (run {args.run}'s held-out settings)" if args.run is not None else "")
    return tuple(specs), where, {"terrain_kind": kind, "terrains": n,
                                 "terrain_seeds": [int(s.seed) for s in specs]}


def package_names(packages) -> tuple[str, ...]:
    """Each package folder's name in the report: its last path part, with as many parent
    folders as make the names distinct ("planes_deviations-stuck", or
    "run1/models/planes_deviations-stuck" beside "run2/models/planes_deviations-stuck")."""
    parts = [os.path.abspath(p).split(os.sep) for p in packages]
    for depth in range(1, max(len(p) for p in parts) + 1):
        names = tuple("/".join(p[-depth:]) for p in parts)
        if len(set(names)) == len(names):
            return names
    return tuple(os.path.abspath(p) for p in packages)


def package_rules(payload: dict) -> str:
    """A package's tree as J48-like text rules (`cloning.core.tree.to_text`) from its model
    payload, leaves with their training counts (a Laplace package's pseudo-counts taken off,
    `cloning.learn.j48.laplace_leaves`), as the pipeline's rules.txt gives them; a network
    package (model kind "mlp") has no rules: one line saying what it is instead."""
    from cloning.core.tree import to_text, tree_from_dict

    if "mlp" in payload:
        net = payload["mlp"]
        return (f"a network ({'-'.join(map(str, net['hidden']))} hidden units, the MLP learner): P(a|s) is its "
                "softmax; it has no rules\n")
    tree = tree_from_dict(payload["tree"])
    if payload.get("leaf_estimate") == "laplace":
        tree = dataclasses.replace(tree, value=np.where(tree.is_leaf[:, None], np.asarray(tree.value) - 1.0,
                                                        tree.value))
    return to_text(tree)


def _load_packages(paths) -> tuple[tuple[str, ...], list[dict], list[dict]]:
    """(absolute folders, model payloads, their config entries) of the PACKAGE arguments,
    each one's code checked against its export.json and its model file read by its own runtime."""
    from cloning.app.run import file_sha
    from cloning.evaluate.cloned import load_runtime

    folders = tuple(os.path.abspath(p) for p in paths)
    if len(set(folders)) != len(folders):
        raise ValueError(f"PACKAGE: {next(p for p in paths if folders.count(os.path.abspath(p)) > 1)!r} given twice")
    payloads, entries = [], []
    for given, folder in zip(paths, folders):
        model = os.path.join(folder, "emu_controller", "model.json")
        if not os.path.isfile(model):
            raise ValueError(f"PACKAGE {given!r}: not an exported controller package (no emu_controller/model.json; "
                             f"a run's packages are its models/<name> folders)")
        try:
            payloads.append(load_runtime(folder).load_model_file(model))
        except ValueError as e:
            raise ValueError(f"PACKAGE {given!r}: {e}") from None
        entries.append({"package": folder, "model_file_sha256": file_sha(model),
                        "code_sha256": _code_sha(folder), "extractor": payloads[-1]["extractor"],
                        "stuck": payloads[-1]["stuck"], "provenance": payloads[-1]["provenance"]})
    return folders, payloads, entries


def _code_sha(folder: str) -> str | None:
    """The package's export.json ``code_sha256`` (None for a package without one)."""
    from emu_mjx.files import read_json

    path = os.path.join(folder, "export.json")
    return read_json(path, dict).get("code_sha256") if os.path.isfile(path) else None


def setup_from_args(args: argparse.Namespace) -> tuple[EvaluateSetup, list[dict]]:
    """The checked `EvaluateSetup` of the flags and the packages' model payloads (nothing
    written: a bad value raises ValueError naming its flag)."""
    cfg = _base_config(args)
    specs, where, terrains = _terrain_specs(args, cfg)
    cfg = dataclasses.replace(cfg, eval_episodes=len(specs))
    folders, payloads, entries = _load_packages(args.packages)
    names = package_names(folders)
    _warn_training_terrains(entries, names, cfg, terrains)
    config = {"evaluate": {"packages": [{"name": n, **e} for n, e in zip(names, entries)],
                           "run": None if args.run is None else os.path.abspath(args.run), **terrains,
                           "seed": cfg.eval_seed, "step_budget": cfg.step_budget, "backend": cfg.backend,
                           "sensor_cell": cfg.dataset.sensor_cell, "baselines": bool(args.baselines)}}
    return EvaluateSetup(cfg, folders, names, specs, where, config), payloads


def _warn_training_terrains(entries, names, cfg: PipelineConfig, terrains: dict) -> None:
    """One line on stderr for a package whose provenance says it was trained on terrains of
    this seed's "sequence" set (the pipeline's training family): these are its training
    terrains, not held-out ones."""
    if terrains.get("terrain_kind") != DEFAULT_KIND:
        return
    for name, e in zip(names, entries):
        if e["provenance"].get("train_seed") == cfg.eval_seed:
            print(f"[emu] warning: {name} was trained on seed {cfg.eval_seed}'s terrains: these episodes are on its "
                  f"training terrains, not held-out ones (give another --seed)", file=sys.stderr, flush=True)


def _check_out(out: str) -> None:
    """Refuse an --out that is a pipeline run folder (its report and episodes are its own)."""
    from emu_mjx.files import read_json

    path = os.path.join(out, "config.json")
    if os.path.isfile(path):
        try:
            doc = read_json(path)
        except ValueError:  # FileError: not JSON
            doc = None
        if not (isinstance(doc, dict) and "evaluate" in doc):
            raise ValueError(f"--out {out!r}: holds a config.json that is not an emu evaluate report's (a pipeline "
                             f"run folder?); give another folder")


def run_evaluate(args: argparse.Namespace) -> int:
    """`emu evaluate`: the checked setup, the episodes (`evaluate_controllers`), the report."""
    from cloning.app.evaluation import evaluate_controllers
    from cloning.app.run import Run, Stages
    from cloning.evaluate.cloned import ClonedController
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from emu_mjx import build_terrain, make_backend

    _check_out(args.out)
    setup, payloads = setup_from_args(args)
    cfg = setup.cfg
    terrains = _build(setup.specs, build_terrain)
    controllers = [ClonedController(p, n) for p, n in zip(setup.packages, setup.names)]
    if args.baselines:
        from cloning.evaluate.controllers import AlwaysForward
        from search.default_mdp import DefaultMDP

        controllers = [AlwaysForward(), DefaultMDP(), *controllers]
    backend = make_backend(cfg.backend, terrains)
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    print(f"[emu] evaluate: {len(controllers)} controller{'s' if len(controllers) > 1 else ''} on {setup.where} "
          f"(backend {cfg.backend}, {cfg.step_budget} control cycles)", flush=True)
    if cfg.backend == "mjx":  # one jitted batch: no per-episode progress bar to show meanwhile
        print("[emu]   on MJX the episodes run in one batch of the JAX episode loop, compiled on first use "
              "(minutes on a CPU); each controller's line follows when the batch is done", flush=True)
    run = Run(cfg, out, not args.no_progress, Stages(out), (), (), setup.specs, setup.config)
    results = evaluate_controllers(run, "evaluation", controllers, backend, terrains, cfg.eval_seed, run.progress,
                                   CompiledEpisodes(backend))
    rules = {n: package_rules(p) for n, p in zip(setup.names, payloads)}
    _report(setup, results, terrains, rules, out)
    print(f"[emu] open {os.path.join(args.out, 'summary.md')}")
    return 0


def _build(specs, build_terrain) -> list:
    """The terrains of `specs`, a spec repeated (--grid-episodes) built once."""
    built: dict = {}
    return [built[id(s)] if id(s) in built else built.setdefault(id(s), build_terrain(s)) for s in specs]


def _report(setup: EvaluateSetup, results: dict, terrains: list, rules: dict, out: str) -> dict:
    """The pipeline's report (`write_report`) into `out`, with `cfg.recordings` rerun
    recordings per controller (`pick_recordings`: a success, then failures)."""
    from cloning.evaluate.harness import EpisodeConfig
    from cloning.evaluate.recordings import pick_recordings
    from cloning.evaluate.report import write_report

    cfg = setup.cfg
    recordings = pick_recordings(results, terrains, np.arange(len(terrains)), cfg.recordings,
                                 episodes=EpisodeConfig(step_budget=cfg.step_budget, seed=cfg.eval_seed),
                                 sensor_cell=cfg.dataset.sensor_cell,
                                 packages=dict(zip(setup.names, setup.packages))) if cfg.recordings else []
    return write_report(results, out, setup.config, rules, recordings,
                        title="emu evaluate: exported controllers on held-out terrains",
                        note=f"Backend {cfg.backend}; {setup.where}; {cfg.step_budget} control cycles per episode.")
