"""The pipeline's stages after the demonstrations, each a function of the `Run` and of
what the stages before it returned (`cloning.app.pipeline.run_pipeline` chains them):

    select_training_size   the autonomous instructor's training size, chosen by task
                           performance on the selection terrains (paper II-D)
    TRAINING_SETS          the instructors, in the report's order: each a function of the
                           run -> `TrainingSet` or None (`autonomous_instructor`,
                           `human_instructor`); another instructor is another entry
    train_and_export       J48 per instructor x extractor x Robot Stuck variant, exported
    dagger_stage           DAgger iterations per autonomous tree, one shipped
    choose_stuck_pf        each shipped Robot Stuck tree's pf chosen on validation terrains
    evaluate_held_out      the held-out episodes of every controller and baseline
    write_run_report       `cloning.evaluate.report` over all of them
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable

import numpy as np

from cloning.app import runlog
from cloning.app.demonstrations import instruct, replay_dataset
from cloning.app.evaluation import evaluate_controllers, without_rule
from cloning.app.run import Run, file_sha
from cloning.app.training import Clone, Examples, TrainingSet, dataset_provenance, export_clone, fit_all, training_arff
from cloning.core import features as F
from emu_mjx.files import atomic_write, atomic_write_json, read_json

__all__ = ["TRAINING_SETS", "autonomous_instructor", "choose_stuck_pf", "dagger_stage", "evaluate_held_out",
           "human_instructor", "select_training_size", "train_and_export", "write_run_report"]


def select_training_size(run: Run, examples: Examples) -> tuple[dict, dict]:
    """Stage select (paper II-D): per extractor, one tree per fraction of `examples`, each
    exported (models/<extractor>-<fraction>) and run on the selection terrains; the
    fraction with the highest success rate (then the most examples) is kept. Without
    selection terrains, all examples. The candidates are fitted together (`fit_all`) and
    run in one batch. Writes selection.json. Returns (extractor -> fraction kept,
    extractor -> the curve of candidates, extractor -> the kept candidate's `Fit`)."""
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from emu_mjx import build_terrain, make_backend

    cfg = run.cfg
    runlog.log(run, f"3/5 J48 per extractor; training size chosen on {runlog.count(cfg.select_episodes)} selection terrains")
    terrains = [build_terrain(s) for s in run.select_specs]
    backend = make_backend(cfg.backend, terrains) if terrains else None
    compiled = CompiledEpisodes(backend) if backend is not None else None
    fractions, selection = {}, {}
    jobs = [(ex, frac) for ex in cfg.extractors for frac in (cfg.select_fractions if backend is not None else (1.0,))]
    fits = fit_all([(examples, ex, frac, cfg.laplace) for ex, frac in jobs])
    candidates = {(ex, frac): export_clone(fit, ex, True, os.path.join(run.models_dir, f"{ex}-{frac:g}"),
                                     f"{F.EXTRACTORS[ex].label} ({frac:g})",
                                     {"train_seed": cfg.train_seed, "fraction": frac, **examples.dataset}, cfg)
                  for (ex, frac), fit in zip(jobs, fits)}
    results = evaluate_controllers(run, "selection", [c.controller for c in candidates.values()], backend, terrains,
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
        runlog.log(run, f"    {F.EXTRACTORS[ex].label}: " + ", ".join(shown) + f"; keep {runlog.count(best['examples'])}")
    atomic_write_json(os.path.join(run.out_dir, "selection.json"), selection)
    return fractions, selection, {ex: candidates[(ex, f)].fit for ex, f in fractions.items()}


def autonomous_instructor(run: Run) -> TrainingSet:
    """The autonomous instructor: its demonstrations (instruct), their examples (dataset,
    with the sensing-footprint filter) and the training size kept (select)."""
    cfg = run.cfg
    summary, shards = instruct(run)
    examples = Examples(replay_dataset(run, shards), cfg.footprint, cfg.train_seed,
                        dataset_provenance(os.path.join(run.out_dir, "dataset.parquet"), run.out_dir))
    fractions, selection, fits = select_training_size(run, examples)
    return TrainingSet("Autonomous", "", examples, fractions,
                        {ex: {"train_seed": cfg.train_seed, "fraction": f, **examples.dataset}
                         for ex, f in fractions.items()},
                        {"instructor_summary": summary, "selection": selection}, fits)


def human_instructor(run: Run) -> TrainingSet | None:
    """The human console's demonstrations (`PipelineConfig.human_train_dir`, its train/
    folder of solved runs; their terrains must be disjoint from the held-out ones): all
    examples (human steps have no sensing footprint), written as dataset.human.parquet."""
    from cloning.evaluate.harness import check_disjoint
    from cloning.learn.dataset import build_dataset, write_dataset
    from emu_mjx import TerrainSpec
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
    table = build_dataset(files, run.cfg.dataset_config(), functions=run.replay, progress=run.progress, scale=run.scale)
    path = write_dataset(os.path.join(run.out_dir, "dataset.human.parquet"), table)
    runlog.log(run, f"    human demonstrations: {runlog.count(len(files))} runs, {runlog.count(table.num_rows)} examples")
    examples = Examples(table, None, cfg.train_seed, dataset_provenance(path, run.out_dir))
    return TrainingSet("Human", "human-", examples, {ex: 1.0 for ex in cfg.extractors},
                        {ex: {"instructor": "human", **examples.dataset} for ex in cfg.extractors}, {})


# The instructors, in the report's order: each a function of the run -> TrainingSet or None.
TRAINING_SETS: tuple[Callable[[Run], TrainingSet | None], ...] = (autonomous_instructor, human_instructor)


def train_and_export(run: Run, training: list[TrainingSet]) -> tuple[list[Clone], dict]:
    """Stage train+export, per controller: every instructor x extractor x Robot Stuck
    variant (models/<prefix><extractor>-<stuck|nostuck>); every tree's rules in
    models/rules.txt. Returns (the clones, (package prefix, extractor) -> its `Fit`)."""
    runlog.log(run, "4/5 export: numpy-only controller packages")
    clones, fits = [], {}
    todo = [(i, ex) for i, t in enumerate(training) for ex in run.cfg.extractors if ex not in t.fits]
    made = dict(zip(todo, fit_all([(training[i].examples, ex, training[i].fractions[ex], run.cfg.laplace)
                                    for i, ex in todo])))
    for i, t in enumerate(training):
        for ex in run.cfg.extractors:
            fit = fits[(t.package_prefix, ex)] = t.fits.get(ex) or made[(i, ex)]  # one tree
            for stuck in run.cfg.stuck_variants:
                label = f"{t.instructor} / {F.EXTRACTORS[ex].label} / {'Robot Stuck' if stuck else 'no Robot Stuck'}"
                package = os.path.join(run.models_dir, f"{t.package_prefix}{ex}-{'stuck' if stuck else 'nostuck'}")
                clones.append(export_clone(fit, ex, stuck, package, label, t.provenance[ex], run.cfg))
            training_arff(run, t, ex, fit.table)
    atomic_write(os.path.join(run.models_dir, "rules.txt"),
                 "\n\n".join(f"== {c.controller.name}\n{c.rules}" for c in clones))
    return clones, fits


def dagger_stage(run: Run, training: list[TrainingSet], fits: dict, clones: list[Clone]) -> tuple[list[Clone], dict]:
    """Stage dagger (`cloning.app.dagger`), per extractor of the autonomous instructor's
    trees: N iterations from the plain clone, the one to ship chosen on the selection
    terrains. Returns (the clones of iterations 1..N, tree label -> its curve for the
    report, iteration 0 being the plain clone with the Robot Stuck rule)."""
    from cloning.app.dagger import run_dagger, select_iteration
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from emu_mjx import build_terrain, make_backend

    cfg = run.cfg
    auto = next((t for t in training if t.instructor == "Autonomous"), None)
    if not cfg.dagger.iterations or auto is None:
        return [], {}
    dc = cfg.dagger
    runlog.log(run, f"4b DAgger: {dc.iterations} iteration{'s' if dc.iterations > 1 else ''} x {runlog.count(dc.terrains)} "
         f"fresh terrains per tree (beta "
         f"{', '.join(f'{b:g}' for b in dc.beta) or '0'}, weighting {dc.weighting})")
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
            out.append(dataclasses.replace(ship, controller=without_rule(ship.controller)))
        targets[ex] = curve[-1]["examples"] - fits[(auto.package_prefix, ex)].examples
        runlog.log(run, f"    {F.EXTRACTORS[ex].label}: ship DAgger iteration {shipped} (selection success "
             + ", ".join(f"{c['iteration']}: {_selection_rate(c.get('selection_rate'), len(terrains))}"
                         for c in curve) + ")")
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


def choose_stuck_pf(run: Run, clones: list[Clone], dagger_clones: list[Clone], curves: dict
                     ) -> tuple[list[Clone], list[Clone], dict]:
    """Stage 4c (``stuck_pf_choices``): each shipped Robot Stuck tree (models/<prefix><extractor>-stuck
    and DAgger's shipped iteration) driven with every candidate pf on the validation
    terrains (`cloning.app.stuck_pf.drive_settings`), its pf chosen (`choose_setting`) and
    its package exported again with it; the sweep in stuck_pf.json. Returns (clones, DAgger
    clones) with those packages, and package name -> its chosen pf."""
    from cloning.app.stuck_pf import choose_setting, drive_settings, stuck_pf_markdown, validation_terrains

    cfg = run.cfg
    if cfg.stuck_sweep is None:
        return clones, dagger_clones, {}
    sc = cfg.stuck_sweep
    shipped = {e["package"] for curve in curves.values() for e in curve if e["shipped"] and e["iteration"]}
    targets = [c for c in clones if c.stuck]
    targets += [c for c in dagger_clones if c.controller.package_dir in shipped and not c.controller.stuck_override]
    packages = {os.path.basename(c.controller.package_dir): c.controller.package_dir for c in targets}
    if not packages:  # no tree ships with the rule (stuck_variants without True, no DAgger)
        return clones, dagger_clones, {}
    specs = validation_terrains(cfg, sc, run.out_dir)
    runlog.log(run, f"4c Robot Stuck pf: {len(packages)} tree{'s' if len(packages) != 1 else ''} x pf "
         f"{', '.join(f'{pf:g}' for pf in sc.pfs)} on {runlog.count(len(specs))} validation terrains")
    inputs = {"packages": {k: file_sha(os.path.join(v, "emu_controller", "model.json")) for k, v in packages.items()},
              "sweep": dataclasses.asdict(sc), "terrains": [t.to_json() for t in specs], "backend": cfg.backend,
              "step_budget": cfg.step_budget, "sensor_cell": cfg.dataset.sensor_cell}
    path = os.path.join(run.out_dir, "stuck_pf.json")

    def sweep():
        rows = drive_settings(packages, specs, cfg, sc, run.progress, run.scale)
        return {"config": {**dataclasses.asdict(sc), "train_seed": cfg.train_seed, "backend": cfg.backend},
                "packages": packages, "rows": rows, "chosen": choose_setting(rows)}

    result, reused = run.stages.reuse("stuck_pf", inputs, path, sweep, atomic_write_json,
                                      lambda p: read_json(p, dict, ("config", "packages", "rows", "chosen")))
    for line in stuck_pf_markdown(result):
        runlog.log(run, "    " + line)
    chosen = {k: float(result["chosen"][k]["pf"]) for k in packages}
    again = {}
    for c in targets:
        key = os.path.basename(c.controller.package_dir)
        choice = {"candidates": list(sc.pfs), "validation_terrains": len(specs),
                  "successes": {f"{r['pf']:g}": r["successes"] for r in result["rows"] if r["tree"] == key}}
        again[c.controller.name] = export_clone(c.fit, c.extractor, True, c.controller.package_dir, c.controller.name,
                                       {**c.provenance, "stuck_pf_choice": choice}, cfg, pf=chosen[key])
        runlog.log(run, f"    {c.controller.name}: pf {chosen[key]:g}" + (" (finished before)" if reused else ""))
    return ([again.get(c.controller.name, c) for c in clones], [again.get(c.controller.name, c) for c in dagger_clones],
            chosen)



def _selection_rate(rate: float | None, n: int) -> str:
    """A DAgger iteration's success rate on the `n` selection terrains (successes / n, as
    `select_iteration` computes it) as ``3/6 (50 %)``; "not evaluated" without one."""
    return "not evaluated" if rate is None else runlog.rate(int(round(rate * n)), n)



def evaluate_held_out(run: Run, cloned: list) -> tuple[dict, list]:
    """Stage evaluate on the held-out terrains: Always Forward, Default MDP and the cloned
    controllers; the A* oracle on the first `oracle_episodes` terrains; the human console's
    recorded runs (Human Expert). Returns (name -> EpisodeResults, the held-out terrains)."""
    from cloning.evaluate.controllers import AlwaysForward
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from cloning.evaluate.harness import check_disjoint
    from emu_mjx import build_terrain, make_backend
    from search.default_mdp import DefaultMDP

    cfg = run.cfg
    runlog.log(run, f"5/5 evaluation: {runlog.count(cfg.eval_episodes)} held-out episodes per controller (seed {cfg.eval_seed})")
    terrains = [build_terrain(s) for s in run.eval_specs]
    backend = make_backend(cfg.backend, terrains)
    compiled = CompiledEpisodes(backend)
    results = evaluate_controllers(run, "evaluation", [AlwaysForward(), DefaultMDP(), *cloned], backend, terrains,
                        cfg.eval_seed, run.progress, compiled)
    if cfg.oracle_episodes:
        from search.oracle import AStarOracle

        # the first n held-out terrains (indices 0..n-1 of the same backend); cached like the rest
        n = min(cfg.oracle_episodes, len(terrains))
        results.update(evaluate_controllers(run, "evaluation", [AStarOracle(backend)], backend, terrains[:n], cfg.eval_seed,
                                 run.progress, compiled))
    if cfg.human_dir:
        from cloning.evaluate.human import load_human_results

        human = load_human_results(cfg.human_dir, step_budget=cfg.step_budget)
        check_disjoint(run.train_specs, human.specs())
        results[human.results.controller] = human.results
        runlog.log(run, f"  Human Expert: {runlog.rate(human.results.successes, human.results.n)} recorded runs reached the goal")
    return results, terrains


def write_run_report(run: Run, training: list[TrainingSet], clones: list[Clone], results: dict, terrains: list,
            t_start: float, dagger: dict | None = None, stuck_pf: dict | None = None) -> dict:
    """Stage report: `cloning.evaluate.report` into report/, with `recordings` held-out
    episodes of every controller (a success, then failures: `pick_recordings`) as rerun
    recordings and the size selection's learning curve. Returns its summary dict."""
    from cloning.app.packages import ship_packages
    from cloning.evaluate.harness import EpisodeConfig
    from cloning.evaluate.human import HUMAN_NAME
    from cloning.evaluate.recordings import pick_recordings
    from cloning.evaluate.report import write_report
    from cloning.evaluate.tables import selection_curves

    cfg = run.cfg
    # every controller but the Human Expert ran episode i on held-out terrain i (the oracle on the first ones)
    recordings = pick_recordings(results, terrains, {n: np.arange(r.n) for n, r in results.items() if n != HUMAN_NAME},
                                 cfg.recordings, episodes=EpisodeConfig(step_budget=cfg.step_budget, seed=cfg.eval_seed),
                                 sensor_cell=cfg.dataset.sensor_cell, packages={c.controller.name: c.controller.package_dir
                                                                        for c in clones})
    selection = next((t.notes["selection"] for t in training if t.notes.get("selection")), {})
    config = {**run.config, "wall_time_s": round(time.perf_counter() - t_start, 1)}
    for t in training:
        config.update(t.notes)
    if stuck_pf:
        config["stuck_pf_chosen"] = stuck_pf
    folder = os.path.join(run.out_dir, "report")
    packages = ship_packages(run, clones, results, folder)  # model cards with the held-out success, one wheel a model
    rep = write_report(results, folder, config, {c.controller.name: c.rules for c in clones}, recordings,
                       title="emu pipeline: cloned controllers against the paper's baselines",
                       note=f"Backend {cfg.backend}; {cfg.eval_episodes} held-out episodes per controller.",
                       dagger=dagger, learning_curve=selection_curves(selection, cfg.select_episodes),
                       packages=packages)
    runlog.log(run, f"report: {folder} ({runlog.seconds(time.perf_counter() - t_start)})")
    return rep
