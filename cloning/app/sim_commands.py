"""The ``emu`` commands that need only the simulated robot and its world: their flags.

    emu drive           each atomic action and Always Forward over random stepfield sequences
    emu actions         what each atomic action does on flat ground
    emu terrain show    a PNG of a terrain, its corridor and the robot

Each command is a pair: ``add_<name>_arguments(parser)`` declares its flags on a parser
the ``emu`` tree (`cloning.app.cli`) made, ``run_<name>(args) -> int`` runs it with the
functions of the simulation layer (`emu_mjx.driving`, `emu_mjx.picture`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

from cloning.console.commands import DeprecatedAlias
from emu_mjx.driving import action_effects, drive, effects_table, first_actions
from emu_mjx.files import atomic_write
from emu_mjx.robot import ACTION_NAMES

__all__ = [
    "BACKENDS",
    "add_actions_arguments",
    "add_drive_arguments",
    "add_terrain_show_arguments",
    "check_count",
    "parse_pose",
    "read_spec_file",
    "run_actions",
    "run_drive",
    "run_terrain_show",
]

BACKENDS = ("native", "mjx")  # the --backend choices: `emu_mjx.make_backend`'s names
ALWAYS_FORWARD = ACTION_NAMES.index("forward")
MAX_SPEC_BYTES = 64 << 20  # a --spec file (a grid spec of MAX_BLOCKS numbers fits)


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
    from emu_mjx import TerrainSpec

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
    from emu_mjx import build_terrain, sequence_spec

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


def add_drive_arguments(parser: argparse.ArgumentParser) -> None:
    """`emu drive` flags."""
    parser.add_argument("--out", default="out/drive", metavar="DIR", help="report folder")
    parser.add_argument("--terrains", type=int, default=3, help="random stepfield sequences")
    _add_backend_and_seed(parser)
    parser.add_argument("--step-budget", type=int, default=40, help="control cycles (atomic actions) per drive")
    parser.add_argument("--max-steps", dest="step_budget", type=int, action=DeprecatedAlias, new="--step-budget")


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
    from emu_mjx import build_terrain, make_backend, random_sequence_specs
    from emu_mjx.terrain_specs import MAX_SEQUENCES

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
    first = first_actions(be, terrains, args.seed)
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
