"""A readable tree distilled from a learned policy, VIPER-style (issue 38, item 4).

    .venv/bin/python benchmarks/viper_distill.py out/run24 --iterations 3 --terrains 20 --max-leaves 300

RUN is a finished pipeline run folder (its settings read with
`cloning.app.config.load_run_config`). Its demonstrations are taken with the teacher's and the
student's extractors: the run's dataset.parquet where it holds both, else its traces replayed
with the run's dataset settings and noise seed (`benchmarks.feature_accuracy.replayed_dataset`),
the rows filtered to the run's sensing footprint (as the pipeline trains). Then:

1. per-step accuracy, folds of whole terrains (`benchmarks.feature_accuracy.score`): the
   teacher (an MLP, `cloning.learn.neural`, on ``--teacher-extractor``, default height_patch)
   and a plain J48 on ``--student-extractor`` (default the run's first), against the majority rate;
2. the teacher: the MLP on every row, saved as a teacher file (`cloning.learn.teacher`,
   ``OUT/teacher-<extractor>.npz``);
3. the distillation: DAgger with the labeller "policy" (`cloning.app.policy_labels`) from the
   plain J48 on every row (iteration 0, Robot Stuck rule on), ``--iterations`` of
   ``--terrains`` fresh training-family terrains each (`cloning.app.dagger.run_dagger`, its
   terrains checked disjoint from the run's selection and held-out ones), each tree of at most
   ``--max-leaves`` leaves (`cloning.learn.tree_size`), weighted by the teacher's margin with
   ``--weighting viper``, in the folder OUT (default RUN/viper; a new run folder of its own);
4. crossings on the run's held-out terrains (the first ``--episodes``; its evaluation seed)
   on the native backend, with the Robot Stuck rule (the run's): the teacher
   (`LearnerController`), the plain tree and every distilled iteration (the exported packages),
   each with its Wilson interval; "kept" is the distilled tree's crossings over the teacher's;
5. agreement of each tree with the teacher: its first most probable action against the
   teacher's on the states the last distilled tree visits on fresh training-family terrains
   (one more DAgger collection: on-policy for the student, terrains no tree was trained on).

The last iteration is the distilled tree reported (no choice on the held-out terrains).
Prints a table and a line "JSON {...}". Results: docs/results.md, "Distilling a tree from a policy".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def demonstrations(run_dir: str, cfg, extractors: tuple[str, ...]):
    """The run's demonstration rows with every extractor's columns, footprint-filtered as the pipeline trains."""
    from benchmarks.feature_accuracy import replayed_dataset
    from cloning.learn.dataset import dataset_specs, filter_footprint, read_dataset

    path = os.path.join(run_dir, "dataset.parquet")
    table = read_dataset(path) if os.path.exists(path) else None
    if table is None or not set(extractors) <= set(dataset_specs(table)):
        table = replayed_dataset(run_dir, extractors, cfg.dataset.seed)[0]
    return filter_footprint(table, *cfg.footprint, keep_unknown=True) if cfg.footprint else table


def crossings(run, cfg, controllers, episodes: int) -> dict:
    """name -> {"crossed", "episodes", "rate", "wilson"} on the run's first `episodes` held-out terrains, native."""
    from cloning.app.evaluation import episodes_of
    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.harness import EpisodeConfig
    from cloning.evaluate.stats import wilson_interval
    from emu_mjx import build_terrain, make_backend

    terrains = [build_terrain(s) for s in run.eval_specs[:episodes]]
    sense = make_sensor(terrains, cell=cfg.dataset.sensor_cell, seed=cfg.eval_seed)
    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=cfg.eval_seed)
    results = episodes_of(controllers, make_backend("native", terrains), terrains, ec, sense, cfg, True, None)
    out = {}
    for c, r in zip(controllers, results):
        lo, hi = wilson_interval(r.successes, r.n)
        out[c.name] = {"crossed": int(r.successes), "episodes": int(r.n), "rate": round(r.successes / max(r.n, 1), 3),
                       "wilson": [round(lo, 3), round(hi, 3)], "outcomes": r.breakdown()}
    return out


def agreement(run, dc, curve, student: str) -> dict:
    """Each tree's agreement with the teacher on the states the last tree visits on fresh terrains."""
    from cloning.app.dagger import collect_iteration, dagger_specs, label_search_config
    from cloning.learn.dataset import examples

    cfg, i = run.cfg, dc.iterations + 1
    specs = dagger_specs(cfg.train_terrains, cfg.train_seed, dataclasses.replace(dc, iterations=i))[-dc.terrains:]
    ids = np.arange(cfg.train_terrains + (i - 1) * dc.terrains, cfg.train_terrains + i * dc.terrains)
    it = collect_iteration(run, curve[-1]["clone"].controller.package_dir, specs, ids, i, dc, label_search_config(run))
    X, teacher, _ = examples(it.table, student)
    return {"states": int(len(teacher)), "terrains": len(specs),
            **{f"DAgger {c['iteration']}": round(float(np.mean(c["clone"].fit.model.predict(X) == teacher)), 3)
               for c in curve}}


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", metavar="RUN", help="a finished pipeline run folder")
    ap.add_argument("--out", default=None, metavar="DIR", help="the distillation's run folder (default: RUN/viper)")
    ap.add_argument("--teacher-extractor", default="height_patch", help="the MLP's features (default: height_patch)")
    ap.add_argument("--student-extractor", default=None, help="the tree's features (default: the run's first extractor)")
    ap.add_argument("--iterations", type=int, default=3, help="DAgger iterations labelled by the teacher (default: 3)")
    ap.add_argument("--terrains", type=int, default=10, help="fresh terrains per iteration (default: 10)")
    ap.add_argument("--beta", type=float, default=0.0, help="P(a cycle executes the teacher's action) at iteration 1")
    ap.add_argument("--max-leaves", type=int, default=300, help="the distilled trees' leaf budget (default: 300)")
    ap.add_argument("--weighting", choices=("none", "viper"), default="viper", help="weigh rows by the teacher's margin")
    ap.add_argument("--episodes", type=int, default=None, help="held-out episodes (default: all of the run's)")
    ap.add_argument("--folds", type=int, default=5, help="accuracy folds, each of whole terrains (default: 5)")
    ap.add_argument("--repeats", type=int, default=1, help="fold assignments averaged (default: 1)")
    ap.add_argument("--epochs", type=int, default=None, help="the MLP's epochs (default: MLPConfig's)")
    args = ap.parse_args(argv)
    from cloning.core.features import EXTRACTORS

    for flag, name in (("--teacher-extractor", args.teacher_extractor), ("--student-extractor", args.student_extractor)):
        if name is not None and name not in EXTRACTORS:
            ap.error(f"{flag}: expected one of {', '.join(EXTRACTORS)}, got {name!r}")
    if min(args.iterations, args.terrains, args.max_leaves, args.repeats, args.episodes or 1, args.epochs or 1) < 1 \
            or args.folds < 2 or not 0.0 <= args.beta <= 1.0:
        ap.error("--iterations, --terrains, --max-leaves, --episodes, --repeats, --epochs: expected >= 1; --folds: >= 2; "
                 "--beta: in [0, 1]")
    return ap, args


def main(argv=None) -> int:
    from benchmarks.feature_accuracy import score
    from cloning.app.config import load_run_config
    from cloning.app.dagger import DaggerConfig, run_dagger, teacher_of
    from cloning.app.run import prepare_run
    from cloning.app.training import TrainingSet, fit_table
    from cloning.evaluate.learner_controller import LearnerController
    from cloning.learn.dataset import examples
    from cloning.learn.learners import fit_learner
    from cloning.learn.teacher import save_teacher
    from emu_mjx.files import FileError

    ap, args = parse(argv)
    try:
        cfg = load_run_config(args.run_dir)
    except (FileNotFoundError, FileError) as e:
        ap.error(f"RUN: {e}")
    student, tex = args.student_extractor or cfg.extractors[0], args.teacher_extractor
    mlp = {} if args.epochs is None else {"epochs": args.epochs}
    t0 = time.perf_counter()
    table = demonstrations(args.run_dir, cfg, tuple(dict.fromkeys((tex, student))))
    acc = {"teacher": score(table, tex, args.folds, args.repeats, "mlp", **mlp),
           "plain tree": score(table, student, args.folds, args.repeats)}
    out = os.path.abspath(args.out or os.path.join(args.run_dir, "viper"))
    X, y, _ = examples(table, tex)
    path = save_teacher(os.path.join(out, f"teacher-{tex}.npz"), fit_learner("mlp", X, y, seed=0, **mlp), tex,
                        cfg.dataset.features)
    dc = DaggerConfig(iterations=args.iterations, terrains=args.terrains, beta=(args.beta,), weighting=args.weighting,
                      seed=cfg.dagger.seed, labeller="policy", teacher=path, max_leaves=args.max_leaves)
    try:
        dcfg = dataclasses.replace(cfg, backend="native", dagger=dc, extractors=(student,), dagger_more_data=False)
    except ValueError as e:
        ap.error(f"--iterations/--terrains: {e}")
    run = prepare_run(dcfg, out, progress=True)
    training = TrainingSet("Autonomous", "", None, {student: 1.0}, {student: {"viper_distill": args.run_dir}}, {})
    base = fit_table(table, student, cfg.laplace)
    curve = run_dagger(run, dc, training, student, base)
    teacher = LearnerController(teacher_of(run, dc).model, f"teacher (MLP / {tex})", tex,
                                stuck=cfg.stuck, feature_params=cfg.dataset.features, sensor_params=cfg.dataset.sensors)
    episodes = min(args.episodes or len(run.eval_specs), len(run.eval_specs))
    cross = crossings(run, dcfg, [teacher] + [c["clone"].controller for c in curve], episodes)
    agree = agreement(run, dc, curve, student)
    rows = [{"controller": teacher.name, **cross[teacher.name], "leaves": None, "agreement": 1.0}]
    for c in curve:
        name = c["clone"].controller.name
        rows.append({"controller": name, **cross[name], "leaves": c["leaves"], "examples": c["examples"],
                     "agreement": agree[f"DAgger {c['iteration']}"]})
    kept = rows[-1]["crossed"] / rows[0]["crossed"] if rows[0]["crossed"] else None  # None: the teacher crossed none
    print(f"per-step accuracy ({args.folds} folds by terrain): teacher {acc['teacher']['cv_acc']:.3f}, plain tree "
          f"{acc['plain tree']['cv_acc']:.3f}, majority {acc['plain tree']['majority_rate']:.3f}")
    print("| controller | crossed | Wilson 95 % | leaves | agreement with the teacher |")
    print("|---|---:|---|---:|---:|")
    for r in rows:
        print(f"| {r['controller']} | {r['crossed']}/{r['episodes']} | {r['wilson'][0]:.3f}-{r['wilson'][1]:.3f} | "
              f"{r['leaves'] if r['leaves'] is not None else '-'} | {r['agreement']:.3f} |")
    print(f"the distilled tree keeps {'-' if kept is None else f'{kept:.0%}'} of the teacher's crossings at "
          f"{rows[-1]['leaves']} leaves")
    print("JSON " + json.dumps({"benchmark": "viper_distill", "run": os.path.abspath(args.run_dir), "out": out,
                                "teacher_extractor": tex, "student_extractor": student, "dagger": dc.to_dict(),
                                "accuracy": acc, "rows": rows, "agreement_states": agree["states"],
                                "kept": None if kept is None else round(kept, 3), "seconds": round(time.perf_counter() - t0, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
