"""The `emu` command: one argparse tree over every package's commands.

    emu pipeline [--out DIR] [--full]   the main job on a small built-in default (or the paper's size)
    emu dagger [--dagger N]             the main job with DAgger iterations (the pipeline's --dagger N)
    emu drive [--out DIR]               each atomic action and Always Forward over stepfields
    emu terrain show [--png FILE]       a PNG of a terrain, corridor, robot and trajectory
    emu actions                         what each atomic action does on flat ground
    emu instruct --terrains N ...       the autonomous instructor over many terrains
    emu console [--port P]              the human instructor console (a local web page)
    emu export --dataset D --out DIR    J48 on a dataset -> the numpy-only controller package
    emu sysid --logs DIR                fit robot parameters to robot logs (optax through MJX)
    emu simreal [--out DIR]             Fig. 5: sim vs a reality proxy, before and after calibration
    emu compare --run DIR [--episodes N]  every learner and planner on a run's held-out episodes
    emu stuck-pf --run DIR [--pf PF,...]  the Robot Stuck rule's settings swept on validation terrains
    emu evaluate PACKAGE... [--run DIR]  exported packages on held-out terrains or grids: the report
    emu view DATASET|TRACES [--rrd FILE]  a rerun recording of demonstrations (cloning.app.view_commands)
    emu --version

Each subcommand offers ``add_<name>_arguments(parser)`` and ``run_<name>(args) -> int``:
`cloning.app.sim_commands` (drive, actions, terrain show), `cloning.app.instruct_commands`
(instruct), `cloning.console.commands` (console); pipeline and export, which need all of
cloning, are here. This module builds the tree and dispatches. One
spelling per idea: ``--out`` is always a folder, ``--terrains`` a count of terrains,
``--step-budget`` the control cycles of one run, ``--run`` a pipeline run folder,
``--package`` a package folder, ``--fit-steps`` / ``--fit-batch`` a fit's steps and
batch, ``--seed``, ``--backend``, ``--no-progress`` on every command with progress bars;
an old spelling stays as a hidden alias that says which to use (`DeprecatedAlias`). A bad
value is one line naming its flag (`flag_named`), exit status 2, before any output folder
is made. The CLI sits at the end of the data flow (docs/design.md), so it may
import every package.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

from cloning.app.compare import add_compare_arguments, run_compare
from cloning.app.config import PipelineConfig, get_setting, with_settings
from cloning.app.dagger import LABELLERS
from cloning.app.evaluate_command import add_evaluate_arguments, run_evaluate
from cloning.app.instruct_commands import add_instruct_arguments, run_instruct
from cloning.app.sim_commands import (
    BACKENDS,
    add_actions_arguments,
    add_drive_arguments,
    add_terrain_show_arguments,
    run_actions,
    run_drive,
    run_terrain_show,
)
from cloning.app.simreal import add_simreal_arguments, add_sysid_arguments, run_simreal, run_sysid
from cloning.app.view_commands import add_view_arguments, run_view
from cloning.console.commands import DeprecatedAlias, HelpFormatter, add_console_arguments, flag_named, run_console
from cloning.core.features import EXTRACTORS
from cloning.deploy.export import DISTRIBUTION
from cloning.learn.learners import exportable_learners

__all__ = ["build_parser", "main", "package_version"]



def package_version() -> str:
    """The installed ``emu-stepfield`` distribution's version, else pyproject.toml's (a source tree)."""
    from cloning.deploy.export import emu_version

    v = emu_version()
    if v is None:
        raise RuntimeError("emu: no installed metadata and no pyproject.toml beside the sources: cannot tell the version")
    return v


def _config_default(field: str, none: str = "none", base: PipelineConfig | None = None) -> str:
    """'(default: ...)' of a pipeline flag that overrides `PipelineConfig.<field>` (a field name
    or "part.field", `with_settings`; None: keep it); base: the small configuration the command starts from (default `PipelineConfig()`)."""
    small, full = get_setting(base or PipelineConfig(), field), get_setting(PipelineConfig.full(), field)
    if small is None and full is None:
        return f"(default: {none})"
    show = lambda v: none if v is None or v == () else ",".join(map(str, v)) if isinstance(v, tuple) else str(v)
    return f"(default: the config's {show(small)}" + ("" if small == full else f", or {show(full)} with --full") + ")"


def add_pipeline_arguments(p: argparse.ArgumentParser, dagger_command: bool = False) -> None:
    """`emu pipeline` flags: the output folder, the size, and overrides of `PipelineConfig`
    fields; `emu dagger` (``dagger_command``) starts from `PipelineConfig.small_dagger()`."""
    full = PipelineConfig.full()
    base = PipelineConfig.small_dagger() if dagger_command else PipelineConfig()
    d = lambda field, none="none": _config_default(field, none, base)
    p.add_argument("--out", default="out/dagger" if dagger_command else "out/pipeline", metavar="DIR",
                   help="output folder (resumable)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="start from a written configuration (a run's config.json, or a JSON object of "
                        "PipelineConfig settings); the other flags override it (default: none)")
    p.add_argument("--full", action="store_true",
                   help=f"the paper's sizes ({full.eval_episodes} episodes per controller; GPU, backend mjx)")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="physics backend of instructor and evaluation " + d("backend"))
    p.add_argument("--train-terrains", type=int, default=None,
                   help="training terrains the instructor demonstrates on " + d("train_terrains"))
    p.add_argument("--episodes", type=int, default=None,
                   help="held-out evaluation episodes per controller " + d("eval_episodes"))
    p.add_argument("--select-episodes", type=int, default=None,
                   help="episodes per candidate in size selection " + d("select_episodes"))
    p.add_argument("--seed", type=int, default=None, metavar="S",
                   help="every seed of the run from one (training S, held-out S+1, selection S+2, DAgger S+3; "
                        "default: the configuration's own, 11, 22, 33, 44)")
    p.add_argument("--step-budget", type=int, default=None,
                   help="control cycles per evaluation episode " + d("step_budget"))
    p.add_argument("--oracle-episodes", type=int, default=None,
                   help="held-out episodes of the A* oracle " + d("oracle_episodes"))
    p.add_argument("--heuristic-weight", type=float, default=None,
                   help="the instructor's weighted A* w, 1 = optimal " + d("search.heuristic_weight"))
    p.add_argument("--batch-nodes", type=int, default=None,
                   help="K, frontier nodes per search per backend call " + d("search.batch_nodes"))
    p.add_argument("--pool", type=int, default=None, help="training sequences searched together "
                   + d("instruct_pool", none="native 4, mjx 256"))
    p.add_argument("--leaf-estimate", choices=("laplace", "frequency"), default=None,
                   help="how J48's leaves estimate P(a|s): Weka's Laplace correction (-A) or relative "
                        "frequencies (default: laplace)")
    p.add_argument("--stuck-pf", type=_penalty_factors, default=None, metavar="PF[,PF...]",
                   help="the Robot Stuck rule's penalty factor pf (the paper: 0.8), or several: each shipped "
                        "tree's pf is then chosen among them on --stuck-pf-terrains validation terrains "
                        + d("stuck.pf")[:-1] + "; --full chooses among "
                        + ",".join(f"{v:g}" for v in full.stuck_sweep.pfs) + ")")
    p.add_argument("--stuck-pf-terrains", type=int, default=None, metavar="N",
                   help="validation terrains (training family) for choosing among several --stuck-pf "
                        + d("stuck_sweep.terrains"))
    p.add_argument("--human", default=None, metavar="DIR",
                   help="the human console's evaluation folder (Human Expert) " + d("human_dir"))
    p.add_argument("--human-demos", default=None, metavar="DIR",
                   help="the human console's demonstrations folder: clone human-instructor controllers too "
                        + d("human_train_dir"))
    p.add_argument("--extractors", type=_extractors, default=None, metavar="NAME,...",
                   help=f"feature extractors to clone with, of {', '.join(EXTRACTORS)} "
                   + f"(default: {','.join(base.extractors)})")
    _add_dagger_arguments(p, d, dagger_command)
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run the instructor's shards, the evaluation episodes (native backend) and the DAgger "
                        "labels on this many local worker processes, or Ray workers with "
                        "--ray; the same results (default: all in this process)")
    p.add_argument("--ray", metavar="auto|ADDRESS", default=None,
                   help="hand that work to Ray workers: auto (the cluster this machine is in, else a local one) or "
                        "a cluster address; needs the ray extra (default: none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _penalty_factors(text: str) -> tuple[float, ...]:
    """--stuck-pf: one penalty factor or a comma list of candidates."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or a comma list of numbers, got {text!r}") from None


def _extractors(text: str) -> tuple[str, ...]:
    """argparse type: comma-separated feature extractor names."""
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [n for n in names if n not in EXTRACTORS]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"expected names of {', '.join(EXTRACTORS)}, got {text!r}")
    return names


def _numbers(text: str) -> tuple[float, ...]:
    """argparse type: comma-separated numbers, e.g. '0.5,0.25' (their range is checked by
    the config they go into)."""
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _add_dagger_arguments(p: argparse.ArgumentParser, d, dagger_command: bool) -> None:
    """The DAgger flags of `emu pipeline` (--dagger N, off by default) and `emu dagger`
    (the same flags, on by default); d: field -> its '(default: ...)' text."""
    p.add_argument("--dagger", type=int, default=None, metavar="N",
                   help="DAgger iterations after the plain clone of each autonomous tree " + d("dagger.iterations"))
    p.add_argument("--dagger-terrains", type=int, default=None,
                   help="fresh training-family terrains the clone drives per DAgger iteration "
                   + d("dagger.terrains"))
    p.add_argument("--dagger-beta", type=_numbers, default=None, metavar="B1,B2,...",
                   help="P(execute the instructor's action) at DAgger iterations 1, 2, ... (0 after) "
                   + d("dagger.beta"))
    p.add_argument("--dagger-more-data", choices=("on", "off"), default=None,
                   help="also clone with as many more instructor demonstrations as DAgger added examples "
                   "(the 'more data alone' comparison) " + d("dagger_more_data").replace("True", "on")
                   .replace("False", "off"))
    p.add_argument("--dagger-weighting", choices=("none", "viper"), default=None,
                   help="weight DAgger examples by how much the choice matters (VIPER) "
                   + d("dagger.weighting"))
    p.add_argument("--dagger-labeller", choices=LABELLERS, default=None,
                   help="who labels the states the clone visits: the ground-truth instructor, the A* on "
                   "the robot's own map fed the frames the clone saw, or a teacher policy (--dagger-teacher: "
                   "a tree distilled from it, VIPER-style) " + d("dagger.labeller"))
    p.add_argument("--dagger-teacher", default=None, metavar="FILE",
                   help="the teacher file of --dagger-labeller policy (cloning.learn.teacher.save_teacher; "
                   "benchmarks/viper_distill.py writes one) " + d("dagger.teacher"))
    p.add_argument("--dagger-max-leaves", type=int, default=None, metavar="N",
                   help="the DAgger trees have at most N leaves (J48's minimum leaf size raised until they fit) "
                   + d("dagger.max_leaves"))
    p.add_argument("--dagger-label-searches", type=int, default=None, metavar="N",
                   help="instructor searches per visited state under independent keys, their majority the label "
                   "(ties: no label) " + d("dagger.label_searches"))


def read_pipeline_config(path: str) -> PipelineConfig:
    """--config FILE: a run's config.json (its "pipeline" entry) or a bare settings object."""
    from emu_mjx.files import FileError, read_json

    try:
        doc = read_json(path)
    except FileError as e:
        raise ValueError(f"--config: {e}") from None
    try:
        return PipelineConfig.from_dict(doc["pipeline"] if isinstance(doc, dict) and "pipeline" in doc else doc)
    except (TypeError, ValueError) as e:
        raise ValueError(f"--config: {path!r}: {e}") from None


def cmd_pipeline(args: argparse.Namespace) -> int:
    """The main job: terrains -> instructor -> dataset -> J48 -> export -> evaluation -> report."""
    from cloning.app.pipeline import run_pipeline

    if args.config is not None and args.full:
        raise ValueError("--config and --full: give one starting configuration")
    cfg = read_pipeline_config(args.config) if args.config is not None else PipelineConfig.full() if args.full else (
        PipelineConfig.small_dagger() if args.command == "dagger" else PipelineConfig())
    for flag, settings in _pipeline_settings(args):
        if flag == "--stuck-pf-terrains" and cfg.stuck_sweep is None:
            raise ValueError("--stuck-pf-terrains: no pf is chosen on validation terrains here; give several "
                             "--stuck-pf candidates")
        try:
            cfg = with_settings(cfg, settings)
        except ValueError as e:
            raise ValueError(f"{flag}: {e}") from None
    if args.seed is not None:
        try:
            cfg = cfg.with_seed(args.seed)
        except ValueError as e:
            raise ValueError(f"--seed: {e}") from None
    if cfg.dagger.labeller == "policy" and cfg.dagger.iterations:  # a bad teacher file: refused before any stage
        from cloning.app.policy_labels import load_checked_teacher

        try:
            load_checked_teacher(cfg.dagger.teacher, cfg.dataset_config())
        except ValueError as e:
            raise ValueError(f"--dagger-teacher: {e}") from None
    scale, failures = None, ()
    if args.ray is not None or args.workers is not None:
        from search.distributed import Scale, WorkerFailed

        scale, failures = Scale(ray=args.ray, workers=args.workers), (WorkerFailed,)
    try:
        run_pipeline(cfg, args.out, progress=not args.no_progress, scale=scale)
    except failures as e:  # one line; the finished stages stay, and the same command resumes from them
        print(f"emu {args.command}: error: {e}", file=sys.stderr)
        return 1
    print(f"[emu] open {os.path.join(args.out, 'report', 'summary.md')}")
    return 0


def _pipeline_settings(args: argparse.Namespace) -> list[tuple[str, dict]]:
    """The pipeline flags given, each with the `PipelineConfig` settings it changes
    (`with_settings` keys: a field or "part.field"), in the order they are applied."""
    on = lambda v: None if v is None else v == "on"
    flags = [("--train-terrains", "train_terrains", args.train_terrains), ("--episodes", "eval_episodes", args.episodes),
             ("--backend", "backend", args.backend), ("--select-episodes", "select_episodes", args.select_episodes),
             ("--step-budget", "step_budget", args.step_budget), ("--oracle-episodes", "oracle_episodes",
                                                                    args.oracle_episodes),
             ("--human", "human_dir", args.human), ("--human-demos", "human_train_dir", args.human_demos),
             ("--heuristic-weight", "search.heuristic_weight", args.heuristic_weight),
             ("--batch-nodes", "search.batch_nodes", args.batch_nodes), ("--pool", "instruct_pool", args.pool),
             ("--leaf-estimate", "laplace", None if args.leaf_estimate is None else args.leaf_estimate == "laplace"),
             ("--extractors", "extractors", args.extractors), ("--dagger", "dagger.iterations", args.dagger),
             ("--dagger-terrains", "dagger.terrains", args.dagger_terrains),
             ("--dagger-beta", "dagger.beta", args.dagger_beta),
             ("--dagger-weighting", "dagger.weighting", args.dagger_weighting),
             ("--dagger-label-searches", "dagger.label_searches", args.dagger_label_searches),
             ("--dagger-max-leaves", "dagger.max_leaves", args.dagger_max_leaves),
             ("--dagger-more-data", "dagger_more_data", on(args.dagger_more_data))]
    out = [(flag, {key: value}) for flag, key, value in flags if value is not None]
    # the labeller and its teacher change together (the labeller "policy" needs one, only it takes one), last
    teacher = None if args.dagger_teacher is None else os.path.abspath(args.dagger_teacher)
    labeller = {k: v for k, v in (("dagger.labeller", args.dagger_labeller), ("dagger.teacher", teacher)) if v is not None}
    if labeller:
        out.append(("--dagger-labeller" if args.dagger_labeller is not None else "--dagger-teacher", labeller))
    if args.stuck_pf is not None:  # one pf for every tree, or the candidates each shipped tree's pf is chosen among
        out.append(("--stuck-pf", {"stuck.pf": args.stuck_pf[0], "stuck_sweep": None} if len(args.stuck_pf) == 1
                    else {"stuck_sweep.pfs": args.stuck_pf}))
    if args.stuck_pf_terrains is not None:
        out.append(("--stuck-pf-terrains", {"stuck_sweep.terrains": args.stuck_pf_terrains}))
    return out


def add_dagger_command_arguments(p: argparse.ArgumentParser) -> None:
    """`emu dagger`: the pipeline's flags, starting from `PipelineConfig.small_dagger()`."""
    add_pipeline_arguments(p, dagger_command=True)


def cmd_dagger(args: argparse.Namespace) -> int:
    """DAgger with the A* instructor: the pipeline with `--dagger N` (N >= 1)."""
    if args.dagger is not None and args.dagger < 1:
        raise ValueError(f"--dagger: expected an integer >= 1 for emu dagger, got {args.dagger!r}")
    return cmd_pipeline(args)


def add_stuck_pf_arguments(p: argparse.ArgumentParser) -> None:
    """`emu stuck-pf` flags."""
    from cloning.app.stuck_pf import StuckSweepConfig

    d = StuckSweepConfig()
    p.add_argument("--run", default=None, metavar="DIR", help="a finished pipeline run folder (its config.json and "
                   "models/); required")
    p.add_argument("run", nargs="?", metavar="RUN_DIR", action=DeprecatedAlias, new="--run DIR")  # the old spelling
    p.add_argument("--pf", type=_numbers, default=d.pfs, metavar="PF,...",
                   help="penalty factors to try (1 = the rule off)")
    p.add_argument("--radius", type=_numbers, default=d.radii, metavar="M,...",
                   help="the rule's 'same position' radii to try, m (default: each package's own, 0.05)")
    p.add_argument("--heading-tol", type=_numbers, default=d.heading_tols, metavar="DEG,...",
                   help="the rule's 'same position' heading tolerances to try, deg (default: each package's own, 10)")
    p.add_argument("--terrains", type=int, default=d.terrains, help="validation terrains of the training family")
    p.add_argument("--first", type=int, default=d.first, help="id of the first validation terrain")
    p.add_argument("--extractors", type=_extractors, default=None, metavar="NAME,...",
                   help="trees to sweep (default: the run's extractors)")
    p.add_argument("--model", default=d.package, metavar="NAME",
                   help="the package folder under the run's models/ to drive, {extractor} for each tree's extractor "
                        "(dagger-{extractor}-2: its DAgger iteration 2)")
    p.add_argument("--package", dest="model", action=DeprecatedAlias, new="--model")  # the old spelling
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run the episodes (native backend) on this many local worker processes; the same "
                        "episodes (default: all in this process)")
    p.add_argument("--json", default=None, metavar="FILE", help="the sweep's JSON (default: <run>/stuck_pf.json)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def cmd_stuck_pf(args: argparse.Namespace) -> int:
    """The Robot Stuck rule's pf and memory settings swept on validation terrains (`cloning.app.stuck_pf`)."""
    import json

    from cloning.app.config import load_run_config
    from cloning.app.stuck_pf import StuckSweepConfig, stuck_pf_markdown, sweep_stuck_pf

    try:
        sc = StuckSweepConfig(pfs=tuple(args.pf), radii=tuple(args.radius), heading_tols=tuple(args.heading_tol),
                              terrains=args.terrains, first=args.first, extractors=args.extractors,
                              package=args.model)
    except ValueError as e:  # StuckSweepConfig's fields -> the flags that set them
        raise ValueError(flag_named(str(e), (), {"pfs": "--pf", "radii": "--radius", "heading_tols": "--heading-tol",
                                                 "terrains": "--terrains", "first": "--first", "package": "--model",
                                                 "extractors": "--extractors"})) from None
    scale = None
    if args.workers is not None:
        from search.distributed import Scale

        scale = Scale(workers=args.workers)
    if args.run is None:  # after the numbers: every bad value is named before any file is looked at
        raise ValueError("--run: required: the finished pipeline run folder to sweep")
    result = sweep_stuck_pf(args.run, load_run_config(args.run), sc, progress=not args.no_progress,
                            out=args.json, scale=scale)
    print("\n".join(stuck_pf_markdown(result)))
    print("JSON " + json.dumps({"chosen": result["chosen"], "rows": result["rows"]}))
    return 0


def add_export_arguments(e: argparse.ArgumentParser) -> None:
    """`emu export` flags."""
    e.add_argument("--dataset", required=True, metavar="FILE", help="a dataset Parquet file (cloning.learn.dataset)")
    e.add_argument("--out", required=True, metavar="DIR", help="package folder to write")
    e.add_argument("--extractor", choices=tuple(EXTRACTORS), default="planes_deviations",
                   help="the feature extractor the controller senses with")
    e.add_argument("--learner", choices=exportable_learners(), default="j48",
                   help="an exportable learner: a tree (j48, cart) or the MLP (mlp: a small network, its "
                        "defaults those of emu compare; the package holds its weights, its decisions no rules)")
    e.add_argument("--footprint", type=float, nargs=2, metavar=("LO", "HI"), default=(0.5, 1.0),
                   help="the sensing-footprint filter in m, the paper's")
    e.add_argument("--leaf-estimate", choices=("laplace", "frequency"), default=None,
                   help="how J48's leaves estimate P(a|s): Weka's Laplace correction (-A), as the pipeline ships "
                        "them, with which the Robot Stuck rule can rank every action, or relative frequencies "
                        "(default: laplace for j48; cart has frequency leaves; the mlp has none)")
    e.add_argument("--stuck-pf", type=float, default=None, metavar="PF",
                   help="the Robot Stuck rule's penalty factor pf, e.g. the one `emu stuck-pf` chose "
                        "(default: the pipeline's, 0.3)")
    e.add_argument("--no-stuck", action="store_true", help="export with the Robot Stuck rule off")
    e.add_argument("--overwrite", action="store_true", help="replace an existing package folder")
    e.add_argument("--name", default="emu_controller",
                   help="the package's distribution name (the import package is emu_controller whatever it is)")
    e.add_argument("--version", default=None,
                   help="its PEP 440 version, canonical form (default: 1.0.0+m<model sha256>.c<code sha256>, 12 "
                        "and 8 hex digits: one version per model, so pip replaces an installed one)")


def cmd_export(args: argparse.Namespace) -> int:
    """Train an exportable learner (a tree, or the MLP) on a dataset and export the numpy-only
    controller package."""
    import math

    from cloning.core.stuck import StuckParams
    from cloning.core.tree import to_text
    from cloning.deploy.contract import terrain_count
    from cloning.deploy.export import check_name, check_version, export_controller
    from cloning.learn.dataset import examples, filter_footprint, read_dataset
    from cloning.learn.learners import fit_learner, learner_spec, with_laplace
    from emu_mjx.files import read_json
    from emu_mjx.robot import ACTION_NAMES

    check_name(args.name)  # before training: a bad --name / --version / --stuck-pf costs nothing
    if args.version is not None:
        check_version(args.version)
    lo, hi = args.footprint
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
        raise ValueError(f"--footprint: expected LO HI in m with 0 <= LO <= HI, got {lo:g} {hi:g}")
    try:
        stuck = PipelineConfig().stuck if args.stuck_pf is None else StuckParams(pf=args.stuck_pf)
    except ValueError as e:
        raise ValueError(f"--stuck-pf: {e}") from None
    if args.learner == "mlp" and args.leaf_estimate is not None:
        raise ValueError("--leaf-estimate: the mlp learner has no leaves (its P(a|s) is the network's softmax); "
                         "leave the flag out")
    leaf_estimate = args.leaf_estimate or ("laplace" if args.learner == "j48" else "frequency")
    if leaf_estimate == "laplace" and args.learner != "j48":
        raise ValueError(f"--leaf-estimate laplace: Weka's Laplace leaves are J48's option, not {args.learner!r}'s; "
                         f"pass --leaf-estimate frequency")
    table = read_dataset(args.dataset)
    if args.footprint:
        table = filter_footprint(table, *args.footprint)
    X, y, spec = examples(table, args.extractor)
    if len(y) == 0:
        raise ValueError(f"dataset: no examples in {args.dataset!r} (after the footprint filter)")
    names = [f["name"] for f in spec["features"]]
    units = [f.get("unit", "") for f in spec["features"]]
    model = fit_learner(args.learner, X, y, feature_names=names, units=units, class_names=ACTION_NAMES)
    plain = model
    if leaf_estimate == "laplace":
        model = with_laplace(model)
    out = export_controller(model, args.out, extractor=args.extractor, stuck_enabled=not args.no_stuck, stuck=stuck,
                            overwrite=args.overwrite, name=args.name, version=args.version,
                            dataset=args.dataset, provenance={"examples": int(len(y)), "terrains": terrain_count(table),
                                                              "footprint": list(args.footprint or ())})
    info = read_json(os.path.join(out, "export.json"), dict, ("name", "version", "wheel"))
    if getattr(plain, "tree", None) is not None:
        print(to_text(plain.tree, names, units, ACTION_NAMES))
    else:
        print(f"[emu] {learner_spec(args.learner).label}: {learner_spec(args.learner).size_of(plain, len(y))}")
    print(f"[emu] exported {args.learner} on {len(y)} examples -> {out}: {info['name']} {info['version']}")
    print(f"[emu] install it offline (numpy present; replaces an installed {info['name']} of another version): "
          f"pip install --no-index --no-deps {os.path.join(out, info['wheel'])}")
    return 0


def _add_command(sub, name: str, summary: str, add_arguments, run) -> argparse.ArgumentParser:
    """One subcommand: its parser (the summary as description, defaults shown), flags and runner."""
    p = sub.add_parser(name, help=summary, description=summary[0].upper() + summary[1:] + ".",
                       formatter_class=HelpFormatter)
    add_arguments(p)
    p.set_defaults(fn=run, flags=tuple(a.dest for a in p._actions if a.option_strings))
    return p


def add_test_arguments(p: argparse.ArgumentParser) -> None:
    """`emu test` flags: everything after it goes to pytest."""
    p.add_argument("pytest_args", nargs=argparse.REMAINDER, help="arguments passed on to pytest (e.g. -q -x)")


MAX_TEST_WORKERS = 8
GB_PER_TEST_WORKER = 3.0  # a worker's JAX programs and MJX models: 2.5 GB peak measured (docs/decisions.md, issue 37)
_ONE_PROCESS_FLAGS = ("-n", "--numprocesses", "--pdb", "--trace", "no:xdist")


def _memory_gb() -> float:
    """Physical memory in GB; where the OS does not say, enough for every worker."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        return MAX_TEST_WORKERS * GB_PER_TEST_WORKER


def pytest_worker_flags(pytest_args, cpu_count: int | None = None, have_xdist: bool | None = None,
                        memory_gb: float | None = None) -> list[str]:
    """pytest-xdist flags `emu test` adds: one worker process per core (at most
    ``MAX_TEST_WORKERS``, and one per ``GB_PER_TEST_WORKER`` of memory), whole test files per
    worker (``--dist loadgroup``, which tests/xdist_groups.py schedules by file, the files of
    one shared session group together: a file's module-scoped fixtures, e.g. a compiled MJX
    backend, and a group's session-scoped ones are built once). None when the caller chose
    (``-n``, ``-p no:xdist``), debugs (``--pdb``, ``--trace``), fewer than two workers fit, or
    pytest-xdist is not installed."""
    import importlib.util

    cpu_count = os.cpu_count() if cpu_count is None else cpu_count
    have_xdist = importlib.util.find_spec("xdist") is not None if have_xdist is None else have_xdist
    memory_gb = _memory_gb() if memory_gb is None else memory_gb
    chose = any(a == f or a.startswith(f + "=") or (f == "-n" and a.startswith("-n") and a[2:].isdigit())
                for a in pytest_args for f in _ONE_PROCESS_FLAGS)
    workers = min(cpu_count or 1, MAX_TEST_WORKERS, int(memory_gb // GB_PER_TEST_WORKER))
    if chose or not have_xdist or workers < 2:
        return []
    return ["-n", str(workers), "--dist", "loadgroup"]


def cmd_test(args: argparse.Namespace) -> int:
    """The repository's test suite (what `./emu test` runs), for a source checkout: pytest
    with its flags passed through, on every core (:func:`pytest_worker_flags`)."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if not os.path.isfile(os.path.join(root, "tests", "conftest.py")):
        raise ValueError(f"emu test runs the repository's tests, and {root!r} has none: install the project "
                         "from its checkout (pip install -e '.[dev]') to test it")
    extra = pytest_worker_flags(args.pytest_args)
    return subprocess.call([sys.executable, "-m", "pytest", *extra, *args.pytest_args], cwd=root)


def build_parser() -> argparse.ArgumentParser:
    """The one tree of every `emu` subcommand."""
    ap = argparse.ArgumentParser(prog="emu", description="Behavioural cloning for driving Emu over stepfields.",
                                 formatter_class=HelpFormatter)
    ap.add_argument("--version", action="version", version=f"%(prog)s {package_version()} ({DISTRIBUTION})")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_command(sub, "pipeline", "the main job: instructor, dataset, J48, export, evaluation, report",
                 add_pipeline_arguments, cmd_pipeline)
    _add_command(sub, "dagger", "DAgger: the clone drives, the A* instructor labels the states it visits, "
                 "J48 retrained; the pipeline with --dagger N", add_dagger_command_arguments, cmd_dagger)
    _add_command(sub, "drive", "drive each atomic action and Always Forward over stepfields; pictures",
                 add_drive_arguments, run_drive)
    terrain = sub.add_parser("terrain", help="terrain tools", description="Terrain tools.",
                             formatter_class=HelpFormatter)
    tsub = terrain.add_subparsers(dest="terrain_command", required=True)
    _add_command(tsub, "show", "write a PNG of a terrain, its corridor and the robot",
                 add_terrain_show_arguments, run_terrain_show)
    _add_command(sub, "actions", "measure each atomic action on flat ground", add_actions_arguments, run_actions)
    _add_command(sub, "instruct", "run the autonomous instructor over many terrains into demonstration traces "
                 "(resumable)", add_instruct_arguments, run_instruct)
    _add_command(sub, "console", "serve the human instructor console on 127.0.0.1 and record its runs",
                 add_console_arguments, run_console)
    _add_command(sub, "stuck-pf", "sweep the Robot Stuck rule's pf and 'same position' settings on validation terrains of a run",
                 add_stuck_pf_arguments, cmd_stuck_pf)
    _add_command(sub, "export", "train a tree (or the MLP) on a dataset and write the numpy-only controller package",
                 add_export_arguments, cmd_export)
    _add_command(sub, "compare", "every learner and planner on the same held-out episodes of a run: one table, "
                 "one figure (resumable)", add_compare_arguments, run_compare)
    _add_command(sub, "evaluate", "exported controller packages on held-out terrains of any seed or kind, or on "
                 "height grids: the pipeline's report", add_evaluate_arguments, run_evaluate)
    _add_command(sub, "sysid", "fit robot parameters to robot logs by gradients through MJX (optax)",
                 add_sysid_arguments, run_sysid)
    _add_command(sub, "simreal", "Fig. 5: controllers in nominal sim, a reality PROXY and calibrated sim",
                 add_simreal_arguments, run_simreal)
    _add_command(sub, "view", "write a rerun recording of the demonstrations of a dataset or of traces",
                 add_view_arguments, run_view)
    _add_command(sub, "test", "run the repository's test suite with pytest (a source checkout)",
                 add_test_arguments, cmd_test)
    return ap


def _one_line_usage_errors(parser: argparse.ArgumentParser) -> None:
    """Every parser of the tree reports a usage error (a missing or malformed flag) as one
    line on stderr, naming the flag and pointing at -h, with exit status 2."""
    def error(p: argparse.ArgumentParser, message: str):
        p.exit(2, f"{p.prog}: error: {message} (see {p.prog} -h)\n")

    todo = [parser]
    while todo:
        p = todo.pop()
        p.error = functools.partial(error, p)
        todo += [c for a in p._actions if isinstance(a, argparse._SubParsersAction) for c in a.choices.values()]


def _check_paths(args: argparse.Namespace) -> None:
    """Flags that name folders, checked before any work (ValueError naming the flag)."""
    out = getattr(args, "out", None)
    if out is not None and os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r}: is a file; expected a folder (made if missing)")
    if args.command == "export" and os.path.lexists(args.out):
        if not args.overwrite:
            raise ValueError(f"--out {args.out!r}: exists; pass --overwrite to replace it")
        from cloning.deploy.export import check_replaceable

        try:
            check_replaceable(args.out)
        except FileExistsError as e:
            raise ValueError(f"--out: {e}") from None
    for flag, folder in (("--human", getattr(args, "human", None)), ("--human-demos", getattr(args, "human_demos", None))):
        if folder is not None and not os.path.isdir(folder):
            raise ValueError(f"{flag} {folder!r}: no such folder (the human console's output folder)")
    port = getattr(args, "port", None)
    if args.command == "console" and isinstance(port, int) and not 0 <= port <= 65535:
        raise ValueError(f"--port: expected a TCP port in 0..65535, got {port}")


def _os_error_line(e: OSError) -> str:
    """'<file>: <what went wrong>' of an OSError (no traceback)."""
    names = " -> ".join(repr(os.fspath(f)) for f in (e.filename, e.filename2) if f is not None)
    return f"{names}: {e.strerror or e}" if names else str(e)


def main(argv: list[str] | None = None) -> int:
    """Run one `emu` command. Bad input (a flag, a file or folder it names) gets one line on
    stderr naming the flag or file and exit status 2, never a traceback."""
    parser = build_parser()
    _one_line_usage_errors(parser)
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["test"] and argv[1:] not in (["-h"], ["--help"]):  # pytest's flags pass through as given
        args = parser.parse_args(["test"])
        args.pytest_args = argv[1:]
    else:
        args = parser.parse_args(argv)
    out = getattr(args, "out", None)
    made = out is not None and not os.path.lexists(out)  # an --out this command would make
    try:
        _check_paths(args)
        return int(args.fn(args) or 0)
    except ValueError as e:  # bad input from the user: a clear message naming its flag, not a traceback
        message = flag_named(" ".join(str(e).splitlines()), getattr(args, "flags", ()))
    except OSError as e:  # a file or folder named on the command line cannot be read or written
        message = _os_error_line(e)
    print(f"emu: error: {message}", file=sys.stderr)
    if made:  # refused: no empty output folder is left behind
        remove_empty_folders(out)
    return 2


def remove_empty_folders(path: str) -> None:
    """Remove ``path`` if it is a folder holding nothing but empty folders (what a command
    refused on bad input leaves of the --out it made; never a file, never a folder with one)."""
    if not os.path.isdir(path) or os.path.islink(path):
        return
    for sub in os.listdir(path):
        remove_empty_folders(os.path.join(path, sub))
    try:
        os.rmdir(path)
    except OSError:  # not empty: something was written, and stays
        pass


if __name__ == "__main__":
    sys.exit(main())
