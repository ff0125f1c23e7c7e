"""The `emu` command.

    emu pipeline [--out DIR] [--full]   the main job on a small built-in default (or the paper's size)
    emu drive                           each atomic action and Always Forward over stepfields
    emu terrain show [--seed S] ...     a PNG of a terrain, corridor, robot and trajectory
    emu actions                         what each atomic action does on flat ground
    emu instruct --terrains N ...       the autonomous instructor over many terrains
    emu console [--port P]              the human instructor console (a local web page)
    emu export --dataset D --out DIR    J48 on a dataset -> the numpy-only controller package

The CLI sits at the end of the data flow (DESIGN.md), so it may import every package.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

__all__ = ["main"]


def _keys(n: int, seed: int):
    import jax

    return jax.random.split(jax.random.PRNGKey(seed), n)


def _atomic_write_text(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def action_effects(backend_name: str = "native", seed: int = 0, runs: int = 8) -> list[dict]:
    """Mean and spread of each atomic action's effect on flat ground over `runs` stochastic runs.

    Returns one dict per action: name, dx, dy (m, robot frame at the start), dyaw (deg),
    each as mean and standard deviation.
    """
    from emu_mjx import ACTION_NAMES, build_terrain, flat_spec, make_backend

    be = make_backend(backend_name, [build_terrain(flat_spec())])
    n = 8 * runs
    k = np.zeros(n, int)
    start = be.teleport(k, np.tile([1.5, 0.55, 0.0], (n, 1)), _keys(n, seed))
    end = be.run_actions(k, start.state, np.repeat(np.arange(8), runs), _keys(n, seed + 1))
    d = end.pose - start.pose
    c, s = np.cos(start.pose[:, 2]), np.sin(start.pose[:, 2])
    fwd, left = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    dyaw = np.degrees(np.angle(np.exp(1j * d[:, 2])))
    rows = []
    for a, name in enumerate(ACTION_NAMES):
        sl = slice(a * runs, (a + 1) * runs)
        rows.append({
            "action": name,
            "forward_m": [round(float(fwd[sl].mean()), 4), round(float(fwd[sl].std()), 4)],
            "left_m": [round(float(left[sl].mean()), 4), round(float(left[sl].std()), 4)],
            "turn_deg": [round(float(dyaw[sl].mean()), 2), round(float(dyaw[sl].std()), 2)],
        })
    return rows


def _effects_table(rows: list[dict]) -> str:
    lines = ["| # | action | forward (m) | left (m) | turn (deg) |", "|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        lines.append(
            f"| {i} | {r['action']} | {r['forward_m'][0]:+.3f} ± {r['forward_m'][1]:.3f} | "
            f"{r['left_m'][0]:+.3f} ± {r['left_m'][1]:.3f} | {r['turn_deg'][0]:+.1f} ± {r['turn_deg'][1]:.1f} |"
        )
    return "\n".join(lines)


def cmd_actions(args) -> int:
    rows = action_effects(args.backend, args.seed, args.runs)
    print(_effects_table(rows))
    print("JSON " + json.dumps({"action_effects": rows, "backend": args.backend}))
    return 0


def _terrain_from_args(args):
    from emu_mjx import TerrainSpec, build_terrain, sequence_spec

    if getattr(args, "spec", None):
        with open(args.spec) as f:
            return build_terrain(TerrainSpec.from_json(f.read()))
    return build_terrain(sequence_spec(seed=args.seed))


def cmd_terrain_show(args) -> int:
    from emu_mjx.picture import draw_terrain

    terrain = _terrain_from_args(args)
    pose = tuple(float(v) for v in args.pose.split(",")) if args.pose else terrain.start
    if len(pose) != 3:
        raise SystemExit("--pose: expected x,y,yaw (m, m, rad)")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    draw_terrain(terrain, args.out, robot_pose=pose, title=f"{terrain.spec.kind} (seed {terrain.spec.seed})")
    print(args.out)
    return 0


def drive(backend, terrain_index: int, start_pose, actions_fn, max_steps: int, seed: int, goal_x: float):
    """Drive one robot step by step; actions_fn(step, pose) -> action index.

    Returns (poses (T+1, 3), trajectory (N, 3) at 0.1 s, actions, final outcome).
    """
    from emu_mjx import Outcome

    k = np.array([terrain_index])
    res = backend.teleport(k, np.asarray([start_pose]), _keys(1, seed))
    poses, traj, acts = [res.pose[0]], [res.pose[0][None]], []
    outcome = Outcome.GOING
    for step in range(max_steps):
        a = int(actions_fn(step, res.pose[0]))
        res = backend.run_actions(k, res.state, np.array([a]), _keys(1, seed * 1000 + step + 1),
                                  goal_x=np.array([goal_x]), record_every=10)
        acts.append(a)
        poses.append(res.pose[0])
        traj.append(res.trajectory[0])
        outcome = Outcome(int(res.outcome[0]))
        if outcome != Outcome.GOING:
            break
    return np.array(poses), np.concatenate(traj), acts, outcome


def cmd_pipeline(args) -> int:
    """The main job: terrains -> instructor -> dataset -> J48 -> export -> evaluation -> report."""
    import dataclasses

    from cloning.app.pipeline import PipelineConfig, run_pipeline

    cfg = PipelineConfig.full() if args.full else PipelineConfig()
    overrides = {k: v for k, v in {
        "train_terrains": args.train_terrains, "eval_episodes": args.episodes, "backend": args.backend,
        "select_episodes": args.select_episodes, "step_budget": args.step_budget,
        "oracle_episodes": args.oracle_episodes, "human_dir": args.human,
        "heuristic_weight": args.heuristic_weight, "batch_nodes": args.batch_nodes, "instruct_pool": args.pool,
        "human_train_dir": args.human_demos}.items() if v is not None}
    cfg = dataclasses.replace(cfg, **overrides)
    run_pipeline(cfg, args.out, progress=not args.no_progress)
    print(f"[emu] open {os.path.join(args.out, 'report', 'summary.md')}")
    return 0


def cmd_drive(args) -> int:
    """Stepfields -> each atomic action -> Always Forward drives -> pictures + summary."""
    from emu_mjx import ACTION_NAMES, build_terrain, make_backend, random_sequence_specs
    from emu_mjx.picture import draw_terrain

    t0 = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    specs = random_sequence_specs(args.terrains, seed=args.seed)
    terrains = [build_terrain(s) for s in specs]
    be = make_backend(args.backend, terrains)
    print(f"[emu] {len(terrains)} random Irregular stepfield sequences (seed {args.seed}), backend {args.backend}")

    effects = action_effects(args.backend, args.seed)
    print("[emu] flat-ground effect of each atomic action:\n" + _effects_table(effects))

    # Each action once from every terrain's start, then Always Forward over the sequence.
    n = len(terrains)
    k = np.repeat(np.arange(n), 8)
    starts = np.array([t.start for t in terrains])
    first = np.tile(np.arange(8), n)
    start = be.teleport(k, starts[k], _keys(8 * n, args.seed))
    once = be.run_actions(k, start.state, first, _keys(8 * n, args.seed + 1))

    drives = []
    for i, t in enumerate(terrains):
        poses, traj, acts, outcome = drive(be, i, t.start, lambda s, p: 1, args.max_steps, args.seed + i,
                                           t.corridor.x_end)
        png = os.path.join(args.out, f"terrain_{i:02d}.png")
        draw_terrain(t, png, poses=traj, robot_pose=tuple(poses[-1]), goal_x=t.corridor.x_end,
                     title=f"terrain {i}: Always Forward -> {outcome.name.lower()} after {len(acts)} actions")
        drives.append({"terrain": i, "outcome": outcome.name.lower(), "actions": len(acts),
                       "final_pose": [round(float(v), 4) for v in poses[-1]], "picture": os.path.basename(png)})
        with open(os.path.join(args.out, f"terrain_{i:02d}.json"), "w") as f:
            f.write(t.spec.to_json(indent=1))
        print(f"[emu] terrain {i}: Always Forward {outcome.name.lower()} after {len(acts)} actions, "
              f"x = {poses[-1][0]:.2f} m -> {png}")

    summary = {
        "backend": args.backend,
        "seed": args.seed,
        "terrains": n,
        "action_effects_flat": effects,
        "first_action_from_start": {
            name: {"mean_forward_m": round(float((once.pose[first == a, 0] - start.pose[first == a, 0]).mean()), 4),
                   "outcomes": [int(o) for o in once.outcome[first == a]]}
            for a, name in enumerate(ACTION_NAMES)
        },
        "always_forward": drives,
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }
    _atomic_write_text(os.path.join(args.out, "summary.json"), json.dumps(summary, indent=1))
    md = ["# emu drive report", "",
          f"Backend `{args.backend}`, {n} random Irregular stepfield sequences from seed {args.seed}.", "",
          "## Flat-ground effect of each atomic action (8 stochastic runs each)", "", _effects_table(effects), "",
          "## Always Forward over each sequence", "", "| terrain | outcome | actions | final x (m) | picture |",
          "|---|---|---|---|---|"]
    md += [f"| {d['terrain']} | {d['outcome']} | {d['actions']} | {d['final_pose'][0]:.2f} | ![]({d['picture']}) |"
           for d in drives]
    md += ["", f"Wall time {summary['wall_time_s']} s."]
    _atomic_write_text(os.path.join(args.out, "report.md"), "\n".join(md) + "\n")
    print(f"[emu] report: {os.path.join(args.out, 'report.md')} ({summary['wall_time_s']} s)")
    return 0


def cmd_export(args) -> int:
    """Train a tree on a dataset and export the numpy-only controller package."""
    from cloning.core.tree import to_text
    from cloning.deploy.export import export_controller
    from cloning.learn.dataset import examples, filter_footprint, read_dataset
    from cloning.learn.learners import fit_learner
    from emu_mjx.robot import ACTION_NAMES

    table = read_dataset(args.dataset)
    if args.footprint:
        table = filter_footprint(table, *args.footprint)
    X, y, spec = examples(table, args.extractor)
    if len(y) == 0:
        raise ValueError(f"dataset: no examples in {args.dataset!r} (after the footprint filter)")
    names = [f["name"] for f in spec["features"]]
    units = [f.get("unit", "") for f in spec["features"]]
    model = fit_learner(args.learner, X, y, feature_names=names, units=units, class_names=ACTION_NAMES)
    out = export_controller(model, args.out, extractor=args.extractor, stuck_enabled=not args.no_stuck,
                            overwrite=args.overwrite,
                            provenance={"dataset": os.path.abspath(args.dataset), "examples": int(len(y))})
    print(to_text(model.tree, names, units, ACTION_NAMES))
    print(f"[emu] exported {args.learner} on {len(y)} examples -> {out} (pip install {out})")
    return 0


def cmd_instruct(args_rest: list[str]) -> int:
    from search.batch import instruct_main

    return int(instruct_main(args_rest) or 0)


def cmd_console(args_rest: list[str]) -> int:
    from cloning.console import console_main

    return int(console_main(args_rest) or 0)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="emu", description="Behavioural cloning for driving Emu over stepfields.")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("pipeline", help="the main job: instructor, dataset, J48, export, evaluation, report")
    p.add_argument("--out", default="out/pipeline", help="output folder (default: out/pipeline)")
    p.add_argument("--full", action="store_true", help="the paper's sizes (500 episodes per controller; GPU)")
    p.add_argument("--backend", choices=("native", "mjx"), default=None)
    p.add_argument("--train-terrains", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None, help="held-out evaluation episodes per controller")
    p.add_argument("--select-episodes", type=int, default=None, help="episodes per candidate in size selection")
    p.add_argument("--step-budget", type=int, default=None)
    p.add_argument("--oracle-episodes", type=int, default=None, help="held-out episodes of the A* oracle")
    p.add_argument("--heuristic-weight", type=float, default=None,
                   help="the instructor's weighted A* w (1 = optimal; default 1, --full 2)")
    p.add_argument("--batch-nodes", type=int, default=None,
                   help="K, frontier nodes per search per backend call (default 16; --full 2)")
    p.add_argument("--pool", type=int, default=None,
                   help="training sequences searched together (default: native 4, MJX 256; --full 1024)")
    p.add_argument("--human", default=None, help="the human console's evaluation folder (Human Expert)")
    p.add_argument("--human-demos", default=None,
                   help="the human console's demonstrations folder: clone human-instructor controllers too")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=cmd_pipeline)

    d = sub.add_parser("drive", help="drive each atomic action and Always Forward over stepfields; pictures")
    d.add_argument("--out", default="out/drive", help="report folder (default: out/drive)")
    d.add_argument("--terrains", type=int, default=3, help="random stepfield sequences (default: 3)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--backend", choices=("native", "mjx"), default="native")
    d.add_argument("--max-steps", type=int, default=40, help="action budget per drive")
    d.set_defaults(fn=cmd_drive)

    t = sub.add_parser("terrain", help="terrain tools")
    tsub = t.add_subparsers(dest="terrain_command", required=True)
    s = tsub.add_parser("show", help="write a PNG of a terrain")
    s.add_argument("--spec", help="a TerrainSpec JSON file (default: a random sequence from --seed)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--pose", help="robot pose x,y,yaw (default: the start pose)")
    s.add_argument("--out", default="out/terrain.png")
    s.set_defaults(fn=cmd_terrain_show)

    a = sub.add_parser("actions", help="measure each atomic action on flat ground")
    a.add_argument("--backend", choices=("native", "mjx"), default="native")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--runs", type=int, default=8)
    a.set_defaults(fn=cmd_actions)

    e = sub.add_parser("export", help="train a tree on a dataset and write the numpy-only controller package")
    e.add_argument("--dataset", required=True, help="a dataset Parquet file (cloning.learn.dataset)")
    e.add_argument("--out", required=True, help="package folder to write")
    e.add_argument("--extractor", choices=("planes_deviations", "block_patterns"), default="planes_deviations")
    e.add_argument("--learner", choices=("j48", "cart"), default="j48", help="a tree learner (exportable)")
    e.add_argument("--footprint", type=float, nargs=2, metavar=("LO", "HI"), default=(0.5, 1.0),
                   help="sensing-footprint filter in m (the paper: 0.5 1.0)")
    e.add_argument("--no-stuck", action="store_true", help="export with the Robot Stuck rule off")
    e.add_argument("--overwrite", action="store_true")
    e.set_defaults(fn=cmd_export)

    sub.add_parser("instruct", help="run the autonomous instructor over many terrains (see emu instruct -h)",
                   add_help=False)
    sub.add_parser("console", help="serve the human instructor console on 127.0.0.1 (see emu console -h)",
                   add_help=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "instruct":
        return cmd_instruct(argv[1:])
    if argv and argv[0] == "console":
        return cmd_console(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except ValueError as e:  # bad input from the user: a clear message, not a traceback
        print(f"emu: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
