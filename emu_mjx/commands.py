"""The ``emu`` commands that need only the simulated robot and its world.

    emu drive           each atomic action and Always Forward over random stepfield sequences
    emu actions         what each atomic action does on flat ground
    emu terrain show    a PNG of a terrain, its corridor and the robot

Each command is a pair: ``add_<name>_arguments(parser)`` declares its flags on a parser
the ``emu`` tree (`cloning.app.cli`) made, ``run_<name>(args) -> int`` runs it. The
tree's help formatter sits here too, in the lowest package, so that every package's
commands (``python -m search.batch`` as well) show their help the same way.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from emu_mjx.files import atomic_write
from emu_mjx.robot import ACTION_NAMES
from emu_mjx.sensors import wrap_angle
from emu_mjx.sim import Outcome

__all__ = [
    "BACKENDS",
    "HelpFormatter",
    "action_effects",
    "add_actions_arguments",
    "add_drive_arguments",
    "add_terrain_show_arguments",
    "check_count",
    "drive",
    "effects_table",
    "parse_pose",
    "read_spec_file",
    "run_actions",
    "run_drive",
    "run_terrain_show",
]

BACKENDS = ("native", "mjx")
ALWAYS_FORWARD = ACTION_NAMES.index("forward")
MAX_SPEC_BYTES = 64 << 20  # a --spec file (a grid spec of MAX_BLOCKS numbers fits)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every flag's default in its help, except a default of None: such a flag (an
    override of a config, a setting that depends on another flag) says in its own help
    what it falls back to."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def _keys(n: int, seed: int):
    import jax

    return jax.random.split(jax.random.PRNGKey(seed), n)


def action_effects(backend_name: str = "native", seed: int = 0, runs: int = 8) -> list[dict]:
    """Mean and spread of each atomic action's effect on flat ground over `runs` stochastic runs.

    Returns one dict per action: name, forward_m and left_m (m, robot frame at the start),
    turn_deg (deg), each as [mean, standard deviation].
    """
    from emu_mjx import make_backend
    from emu_mjx.terrain import build_terrain, flat_spec

    be = make_backend(backend_name, [build_terrain(flat_spec())])
    n = 8 * runs
    k = np.zeros(n, int)
    start = be.teleport(k, np.tile([1.5, 0.55, 0.0], (n, 1)), _keys(n, seed))
    end = be.run_actions(k, start.state, np.repeat(np.arange(8), runs), _keys(n, seed + 1))
    d = end.pose - start.pose
    c, s = np.cos(start.pose[:, 2]), np.sin(start.pose[:, 2])
    fwd, left = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    dyaw = np.degrees(wrap_angle(d[:, 2]))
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


def effects_table(rows: list[dict]) -> str:
    """`action_effects` rows as a Markdown table (mean ± standard deviation)."""
    lines = ["| # | action | forward (m) | left (m) | turn (deg) |", "|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        lines.append(
            f"| {i} | {r['action']} | {r['forward_m'][0]:+.3f} ± {r['forward_m'][1]:.3f} | "
            f"{r['left_m'][0]:+.3f} ± {r['left_m'][1]:.3f} | {r['turn_deg'][0]:+.1f} ± {r['turn_deg'][1]:.1f} |"
        )
    return "\n".join(lines)


def _add_backend_and_seed(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=BACKENDS, default="native",
                        help="physics backend: native (MuJoCo C, CPU) or mjx (JAX, GPU)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the terrains and the stochastic runs")


def add_actions_arguments(parser: argparse.ArgumentParser) -> None:
    """`emu actions` flags."""
    _add_backend_and_seed(parser)
    parser.add_argument("--runs", type=int, default=8, help="stochastic runs of each atomic action")


def check_count(value: int, flag: str, minimum: int = 1, maximum: int | None = None) -> None:
    """ValueError naming ``flag`` unless ``minimum <= value`` (``<= maximum``)."""
    if value < minimum or (maximum is not None and value > maximum):
        want = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ValueError(f"{flag}: expected an integer {want}, got {value}")


def run_actions(args: argparse.Namespace) -> int:
    """`emu actions`: the flat-ground effect table, then the same as one JSON line."""
    check_count(args.runs, "--runs")
    check_count(args.seed, "--seed", 0)
    rows = action_effects(args.backend, args.seed, args.runs)
    print(effects_table(rows))
    print("JSON " + json.dumps({"action_effects": rows, "backend": args.backend}))
    return 0


def add_terrain_show_arguments(parser: argparse.ArgumentParser) -> None:
    """`emu terrain show` flags."""
    parser.add_argument("--spec", default=None, metavar="FILE",
                        help="a TerrainSpec JSON file (default: a random stepfield sequence from --seed)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random stepfield sequence")
    parser.add_argument("--pose", default=None, metavar="X,Y,YAW", help="robot pose x,y,yaw in m, m, rad (default: the start pose)")
    parser.add_argument("--png", default="out/terrain.png", metavar="FILE", help="the picture file to write")


def read_spec_file(path: str):
    """The TerrainSpec in the JSON file ``path`` (a --spec flag); ValueError naming the flag,
    the file and what is wrong (unreadable, a folder, not UTF-8 text, not a valid spec)."""
    from emu_mjx.terrain import TerrainSpec

    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_SPEC_BYTES + 1)
    except OSError as e:
        raise ValueError(f"--spec {path!r}: cannot be read ({e.strerror or e})") from None
    if len(raw) > MAX_SPEC_BYTES:
        raise ValueError(f"--spec {path!r}: larger than {MAX_SPEC_BYTES} bytes; a terrain spec is a small JSON file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"--spec {path!r}: not UTF-8 text (byte {e.start}: {e.reason}); expected a TerrainSpec "
                         "JSON file") from None
    try:
        return TerrainSpec.from_json(text)
    except ValueError as e:
        raise ValueError(f"--spec {path!r}: {e}") from None


def parse_pose(text: str) -> tuple[float, float, float]:
    """``x,y,yaw`` (m, m, rad) of a --pose flag: three finite numbers, else ValueError."""
    try:
        pose = tuple(float(v) for v in text.split(","))
    except ValueError:
        pose = ()
    if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
        raise ValueError(f"--pose: expected x,y,yaw (three finite numbers: m, m, rad), got {text!r}")
    return pose


def _terrain_from_args(args: argparse.Namespace):
    from emu_mjx.terrain import build_terrain, sequence_spec

    if args.spec:
        return build_terrain(read_spec_file(args.spec))
    check_count(args.seed, "--seed", 0)
    return build_terrain(sequence_spec(seed=args.seed))


def run_terrain_show(args: argparse.Namespace) -> int:
    """`emu terrain show`: one picture of a terrain, its corridor and the robot; prints its path."""
    from emu_mjx.picture import draw_terrain

    pose = parse_pose(args.pose) if args.pose else None
    if os.path.isdir(args.png):
        raise ValueError(f"--png {args.png!r}: is a folder; expected the name of the picture file to write")
    terrain = _terrain_from_args(args)
    pose = pose or terrain.start
    os.makedirs(os.path.dirname(os.path.abspath(args.png)), exist_ok=True)
    draw_terrain(terrain, args.png, robot_pose=pose, title=f"{terrain.spec.kind} (seed {terrain.spec.seed})")
    print(args.png)
    return 0


def drive(backend, terrain_index: int, start_pose, actions_fn, step_budget: int, seed: int, goal_x: float):
    """Drive one robot step by step; actions_fn(step, pose) -> action index.

    start_pose: (3,) x m, y m, yaw rad; step_budget: most control cycles (atomic actions).
    Returns (poses (T+1, 3), trajectory (N, 3) at 0.1 s, actions (T,), final Outcome).
    """
    k = np.array([terrain_index])
    res = backend.teleport(k, np.asarray([start_pose]), _keys(1, seed))
    poses, traj, acts = [res.pose[0]], [res.pose[0][None]], []
    outcome = Outcome.GOING
    for step in range(step_budget):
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


def add_drive_arguments(parser: argparse.ArgumentParser) -> None:
    """`emu drive` flags."""
    parser.add_argument("--out", default="out/drive", metavar="DIR", help="report folder")
    parser.add_argument("--terrains", type=int, default=3, help="random stepfield sequences")
    _add_backend_and_seed(parser)
    parser.add_argument("--step-budget", type=int, default=40, help="control cycles (atomic actions) per drive")
    parser.add_argument("--max-steps", dest="step_budget", type=int, default=argparse.SUPPRESS,
                        help=argparse.SUPPRESS)  # the old spelling of --step-budget


def _first_actions(be, terrains, seed: int) -> dict:
    """Each atomic action once from every terrain's start: its mean forward progress (m) and outcomes."""
    n = len(terrains)
    k = np.repeat(np.arange(n), 8)
    starts = np.array([t.start for t in terrains])
    first = np.tile(np.arange(8), n)
    start = be.teleport(k, starts[k], _keys(8 * n, seed))
    once = be.run_actions(k, start.state, first, _keys(8 * n, seed + 1))
    return {name: {"mean_forward_m": round(float((once.pose[first == a, 0] - start.pose[first == a, 0]).mean()), 4),
                   "outcomes": [int(o) for o in once.outcome[first == a]]}
            for a, name in enumerate(ACTION_NAMES)}


def _always_forward(be, terrains, args: argparse.Namespace) -> list[dict]:
    """Always Forward over each terrain: a picture and the spec per terrain; one summary row each."""
    from emu_mjx.picture import draw_terrain

    drives = []
    for i, t in enumerate(terrains):
        poses, traj, acts, outcome = drive(be, i, t.start, lambda s, p: ALWAYS_FORWARD, args.step_budget,
                                           args.seed + i, t.corridor.x_end)
        png = os.path.join(args.out, f"terrain_{i:02d}.png")
        draw_terrain(t, png, poses=traj, robot_pose=tuple(poses[-1]), goal_x=t.corridor.x_end,
                     title=f"terrain {i}: Always Forward -> {outcome.name.lower()} after {len(acts)} actions")
        drives.append({"terrain": i, "outcome": outcome.name.lower(), "actions": len(acts),
                       "final_pose": [round(float(v), 4) for v in poses[-1]], "picture": os.path.basename(png)})
        atomic_write(os.path.join(args.out, f"terrain_{i:02d}.json"), t.spec.to_json(indent=1))
        print(f"[emu] terrain {i}: Always Forward {outcome.name.lower()} after {len(acts)} actions, "
              f"x = {poses[-1][0]:.2f} m -> {png}")
    return drives


def _drive_report(summary: dict) -> str:
    """The Markdown report of `emu drive` from its summary."""
    md = ["# emu drive report", "",
          f"Backend `{summary['backend']}`, {summary['terrains']} random Irregular stepfield sequences "
          f"from seed {summary['seed']}.", "",
          "## Flat-ground effect of each atomic action (8 stochastic runs each)", "",
          effects_table(summary["action_effects_flat"]), "",
          "## Always Forward over each sequence", "", "| terrain | outcome | actions | final x (m) | picture |",
          "|---|---|---|---|---|"]
    md += [f"| {d['terrain']} | {d['outcome']} | {d['actions']} | {d['final_pose'][0]:.2f} | ![]({d['picture']}) |"
           for d in summary["always_forward"]]
    md += ["", f"Wall time {summary['wall_time_s']} s."]
    return "\n".join(md) + "\n"


def run_drive(args: argparse.Namespace) -> int:
    """`emu drive`: stepfields -> each atomic action -> Always Forward drives -> pictures + summary."""
    from emu_mjx import make_backend
    from emu_mjx.terrain import MAX_SEQUENCES, build_terrain, random_sequence_specs

    t0 = time.perf_counter()
    check_count(args.terrains, "--terrains", 1, MAX_SEQUENCES)
    check_count(args.step_budget, "--step-budget")
    check_count(args.seed, "--seed", 0)
    os.makedirs(args.out, exist_ok=True)
    terrains = [build_terrain(s) for s in random_sequence_specs(args.terrains, seed=args.seed)]
    be = make_backend(args.backend, terrains)
    print(f"[emu] {len(terrains)} random Irregular stepfield sequences (seed {args.seed}), backend {args.backend}")

    effects = action_effects(args.backend, args.seed)
    print("[emu] flat-ground effect of each atomic action:\n" + effects_table(effects))
    first = _first_actions(be, terrains, args.seed)
    drives = _always_forward(be, terrains, args)
    summary = {
        "backend": args.backend,
        "seed": args.seed,
        "terrains": len(terrains),
        "action_effects_flat": effects,
        "first_action_from_start": first,
        "always_forward": drives,
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }
    atomic_write(os.path.join(args.out, "summary.json"), json.dumps(summary, indent=1))
    atomic_write(os.path.join(args.out, "report.md"), _drive_report(summary))
    print(f"[emu] report: {os.path.join(args.out, 'report.md')} ({summary['wall_time_s']} s)")
    return 0
