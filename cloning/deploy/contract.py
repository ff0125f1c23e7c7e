"""The exported package's contract, written into it: README.md and MODEL.md.

``package_readme(info, payload, package)`` is the package's README.md and its wheel's
long description (METADATA, so ``importlib.metadata.metadata(name).get_payload()`` reads
it on the robot): identity and install line, a short example that runs with numpy alone,
the frame (range image shape, dtype, units, frames of reference; attitude; tracker pose;
reflectance) and the goal (corridor y-min, y-max, heading), the `Decision` fields, the
action table and the Robot Stuck rule's settings. ``model_card(info, payload)`` is
emu_controller/MODEL.md: the training data's sha256 and sizes, the feature set, the
learner's settings, the rule, and the held-out success with its Wilson interval and the
report it came from (``info["evaluation"]``; "not evaluated" without one).

Every number comes from what is shipped: the model file's payload (sensor, feature,
robot and rule settings, the tree or the network), the written package's own code (``package``: the
imported ``emu_controller`` of the export's self-check, for the `Decision` fields and the
frame limits) and the simulator's action definitions (`emu_mjx.robot.ATOMIC_ACTIONS`,
`emu_mjx.scene.PhysicsParams`), so a change of any of them changes the text.
"""

from __future__ import annotations

import dataclasses
import json

from cloning.core.policy_net import net_from_dict
from cloning.core.tree import num_leaves, tree_from_dict

__all__ = ["EXAMPLE", "action_rows", "model_card", "package_readme", "terrain_count"]

# The README's example: one control cycle of a level robot at rest on flat floor, the range
# image made from the package's own camera geometry (as an imager would measure it).
EXAMPLE = """\
import numpy as np
from emu_controller import Controller, sensors

ctl = Controller.load()                                # the model shipped in this package
sp, base = ctl.sensor_params, ctl.feature_params.world.base_height
rays = sensors.pixel_rays_body(sp)                     # (H, W, 3) unit pixel rays, body frame
down = np.maximum(-rays[..., 2], 1e-9)                 # level robot: each ray's downward part
rng = (sp.mount[2] + base) / down                      # radial range to flat floor, m
rng = np.where(rng <= sp.max_range, rng, np.nan).astype(np.float32)  # NaN: no return
frame = {"range": rng, "attitude": np.zeros(3), "pose": np.zeros(3), "goal": np.array([-0.5, 0.5, 0.0])}
d = ctl.act(frame)                                     # one control cycle
print(d.action, d.action_name)
"""


def terrain_count(table) -> int | None:
    """The number of terrains a dataset table's rows come from (distinct ``terrain_id``);
    None for a table without that column. For the model card's training sizes."""
    if "terrain_id" not in table.column_names:
        return None
    return len(set(table.column("terrain_id").to_pylist()))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return str(v)


def action_rows(payload: dict) -> list[dict]:
    """One dict per atomic action in class order: index, name, left and right wheel command
    (fraction of full speed), their targets (rad/s, the model's ``robot_params``), the travel
    at the wheels' mean rim speed over one drive (m, no slip), what it does, and the drive
    and braked settle times (s) of `emu_mjx.scene.PhysicsParams`."""
    from emu_mjx.robot import ATOMIC_ACTIONS
    from emu_mjx.scene import PhysicsParams

    names = [a.name for a in ATOMIC_ACTIONS]
    if list(payload["class_names"]) != names:
        raise ValueError(f"export: the model's class names {payload['class_names']} are not the robot's actions {names}")
    rp, ph = payload["robot_params"], PhysicsParams()
    rows = []
    for i, a in enumerate(ATOMIC_ACTIONS):
        mean, turn = (a.left + a.right) / 2, a.right - a.left
        move = "forward" if mean > 0 else "backward" if mean < 0 else "in place"
        heading = ("heading turns left (yaw increases, counter-clockwise seen from above)" if turn > 0 else
                   "heading turns right (yaw decreases, clockwise seen from above)" if turn < 0 else "straight")
        rows.append({"index": i, "name": a.name, "left": a.left, "right": a.right,
                     "left_rad_s": a.left * rp["max_wheel_speed"], "right_rad_s": a.right * rp["max_wheel_speed"],
                     "travel_m": mean * rp["max_wheel_speed"] * rp["wheel_radius"] * ph.drive_time,
                     "does": f"drives {move}, {heading}", "drive_s": ph.drive_time, "settle_s": ph.settle_time})
    return rows


def _frame_lines(payload: dict, package) -> list[str]:
    sp, world = payload["sensor_params"], payload["feature_spec"]["settings"]["world"]
    rt = package.runtime
    return [
        "## The frame: what `Controller.act(frame)` reads", "",
        "A mapping (dict), NamedTuple or object with the fields below. Each is real numbers: a floating-point "
        "array of any width, or (nested) lists of Python numbers (bool, integer arrays, strings are refused, "
        "`FrameError` naming the field); it is used as float32. Other fields are ignored.", "",
        "Frames of reference: **world** x = the corridor's direction of travel, y to its left, z up (the "
        "position tracker's frame); **body** x forward, y left, z up, origin at the chassis centre, "
        f"{_fmt(world['base_height'])} m above the ground under the wheels. Metres and radians.", "",
        "| field | shape | unit | meaning |", "|---|---|---|---|",
        f"| `range` | ({sp['height']}, {sp['width']}) | m | the range imager's image: the radial distance along "
        f"each pixel's ray from the imager (not the depth along its optical axis); row 0 is the top of the "
        f"image, column 0 its left (+y) edge; NaN = no return; each value NaN or in [0, {_fmt(sp['max_range'])}] "
        f"(a pixel beyond, negative or inf raises `FrameError`). Imager: at {_fmt(sp['mount'])} m in the "
        f"body frame, optical axis {_fmt(sp['tilt_deg'])} deg below body x, field of view "
        f"{_fmt(sp['hfov_deg'])} x {_fmt(sp['vfov_deg'])} deg (pinhole; `sensors.pixel_rays_body(ctl.sensor_params)` "
        "gives every pixel's ray) |",
        "| `attitude` | (3,) | rad | roll, pitch, yaw of the body in the world frame, as the heading-attitude "
        "unit measures them: body to world is Rz(yaw) Ry(pitch) Rx(roll); positive pitch is nose down, positive "
        f"roll left side up; roll and pitch within +-pi, yaw within +-{_fmt(rt.ANGLE_LIMIT_RAD)} |",
        "| `pose` | (3,) | m, m, rad | the position tracker's x, y and yaw of the chassis centre in the world "
        f"frame; x, y within +-{_fmt(rt.POSITION_LIMIT_M)} m, yaw within +-{_fmt(rt.ANGLE_LIMIT_RAD)}. A move of more than {_fmt(world['max_jump_xy'])} m "
        f"or {_fmt(world['max_jump_yaw_deg'])} deg since the last accepted frame restarts the map (flag 4) |",
        "| `goal` | (3,) | m, m, rad | the corridor: y_min and y_max, the world y of its right and left edges "
        f"(y_min <= y_max, within +-{_fmt(rt.POSITION_LIMIT_M)} m), and the desired heading (world yaw; 0 = "
        f"along world x; within +-{_fmt(rt.ANGLE_LIMIT_RAD)}) |",
        "| `reflectance` | - | - | not read by this controller (the simulator's `Frame` carries a (H, W) "
        "reflectance in [0, 1]; pass it or leave it out) |", "",
        f"Each frame is fused into a height map around the robot (the world model; cells of "
        f"{_fmt(world['grid_cell'])} m over x {_fmt(world['grid_x'])} m, y {_fmt(world['grid_y'])} m of the "
        f"body), its features are computed, {_model_phrase(payload)} gives P(a|s) and the Robot Stuck rule picks "
        "the action. "
        "`ctl.reset()` starts the map and the rule's memory afresh (a new run).", ""]


def _model_phrase(payload: dict) -> str:
    """What gives P(a|s) in this package, for the README: "the tree" or "the network"."""
    return "the network" if "mlp" in payload else "the tree"


def _model_lines(payload: dict) -> list[str]:
    """The model card's lines on the learner and the model itself: the tree's size, or the network's."""
    learner = payload["learner"]
    head = f"- learner: `{learner['kind']}`, settings `{json.dumps(learner['options'], sort_keys=True)}`; "
    if "mlp" not in payload:
        tree = tree_from_dict(payload["tree"])
        return [head + f"leaves give P(a|s) as {payload['leaf_estimate']} estimates; unknown feature values: "
                f"{payload['missing']}",
                f"- tree: {tree.n_nodes} nodes, {num_leaves(tree)} leaves, depth {tree.max_depth}"]
    d = len(payload["feature_spec"]["features"])
    net = net_from_dict(payload["mlp"], d, payload["n_classes"])
    sizes = "-".join(map(str, (2 * d, *net.hidden, net.n_classes)))
    return [head + "the network's softmax gives P(a|s); unknown feature values: the training mean, with a "
            "missing indicator per feature as a second input (`policy_net.net_inputs`)",
            f"- network: {sizes} units (ReLU between), {net.n_params:,} weights (float32); its decisions have no "
            "rules (`Decision.rules_fired` is [])"]


def _decision_lines(package, payload: dict) -> list[str]:
    d = len(payload["feature_spec"]["features"])
    out = ["## `Decision`: what `act` returns", "", "| field | type | meaning |", "|---|---|---|"]
    for f in dataclasses.fields(package.Decision):
        doc = f.metadata.get("doc", "").replace("(d,)", f"({d},)").replace("|", "\\|")  # a table cell
        out.append(f"| `{f.name}` | `{f.type if isinstance(f.type, str) else f.type.__name__}` | {doc} |")
    return out + ["", "`ctl.decide(features, pose=None)` decides from a feature vector instead of a frame "
                  "(the rule applies with a pose); `ctl.proba(X)` gives P(a|s) of feature rows (n, d).", ""]


def _action_lines(payload: dict) -> list[str]:
    rows = action_rows(payload)
    out = ["## Actions", "",
           f"The robot's eight stop-and-go atomic actions, in the order of `Decision.action` and `proba`. Each "
           f"drives the left and right wheels at the commanded fraction of full speed for {_fmt(rows[0]['drive_s'])} "
           f"s, then brakes them for {_fmt(rows[0]['settle_s'])} s; then the next frame is taken. Travel: at the "
           "wheels' mean rim speed over one drive, without slip (skid-steer scrub shortens turns; `emu actions` "
           "measures each action on flat ground).", "",
           "| # | name | left, right (x full speed) | left, right (rad/s) | travel (m) | what it does |",
           "|---:|---|---|---|---:|---|"]
    for r in rows:
        out.append(f"| {r['index']} | `{r['name']}` | {r['left']:+g}, {r['right']:+g} | {r['left_rad_s']:+g}, "
                   f"{r['right_rad_s']:+g} | {r['travel_m']:+.3f} | {r['does']} |")
    return out + [""]


def _stuck_lines(stuck: dict) -> list[str]:
    state = "**on**" if stuck["enabled"] else "**off** (action = argmax P(a|s))"
    return ["## The Robot Stuck rule", "",
            f"In this package: {state}. Settings (model.json `payload.stuck`):", "",
            "| setting | value | meaning |", "|---|---|---|",
            f"| `pf` | {_fmt(stuck['pf'])} | penalty factor: an action tried n times at this pose has penalty "
            "pf^n (1 = the rule has no effect) |",
            f"| `radius` | {_fmt(stuck['radius'])} m | a remembered pose is this pose when within this distance "
            "in x, y ... |",
            f"| `heading_tol_deg` | {_fmt(stuck['heading_tol_deg'])} deg | ... and this far in yaw |",
            f"| `capacity` | {stuck['capacity']} | poses remembered (the oldest is forgotten first) |", "",
            "With the rule on, `act` takes argmax_a P(a|s) * pf^n_a (first on ties) and counts the action at the "
            "frame's pose.", ""]


def package_readme(info: dict, payload: dict, package) -> str:
    """README.md of the package (also the wheel's long description); ``info`` as export.json,
    ``payload`` the model file's, ``package`` the written package, imported."""
    none = lambda v, why: f"`{v}`" if v else f"not recorded ({why})"
    lines = [
        f"# {info['name']} {info['version']}", "",
        "The onboard behavioural-cloning controller of the Emu robot, exported by emu. It needs numpy alone.", "",
        f"- import package: `{info['package']}`; model card: `emu_controller/MODEL.md` (training data, "
        "learner, held-out success)",
        f"- model file sha256: `{info['model_file_sha256']}`",
        f"- shipped code sha256: `{info['code_sha256']}`",
        f"- learner: {info['learner']['kind']}, extractor: {info['extractor']} "
        f"({len(payload['feature_spec']['features'])} features), "
        f"Robot Stuck rule: {'on' if info['stuck']['enabled'] else 'off'}",
        f"- dataset sha256: {none(info['dataset_sha256'], 'no dataset file given to the export')}",
        f"- emu version: {none(info['emu_version'], 'emu not installed and no pyproject.toml')}",
        f"- git commit: {none(info['git_commit'], 'not exported from a git checkout')}", "",
        "## Install (offline; numpy >= 1.24 must be present)", "",
        f"    pip install --no-index --no-deps {info['wheel']}", "",
        f"Installed where another version of `{info['name']}` is, pip uninstalls that one and installs this",
        "one. A package of another distribution name (`emu export --name`) ships the same `emu_controller`",
        "files, and pip does not notice: `pip uninstall` the installed one before installing it (uninstalled",
        "afterwards, the old one would take the new one's files with it).", "",
        "## Example", "",
        "A level robot at rest on flat floor, in the middle of a 1 m wide corridor along world x:", "",
        "```python", EXAMPLE.rstrip("\n"), "```", ""]
    lines += _frame_lines(payload, package)
    lines += _decision_lines(package, payload)
    lines += _action_lines(payload)
    lines += _stuck_lines(info["stuck"])
    lines += ["`ModelFileError` is raised for a model file that is truncated, corrupt or of another feature "
              "version; `FrameError` for a bad frame, naming the field.", ""]
    return "\n".join(lines)


def _evaluation_lines(evaluation) -> list[str]:
    if not evaluation:
        return ["## Held-out evaluation", "",
                "Not evaluated: `emu export` runs no episodes. The pipeline (`emu pipeline`) writes this card "
                "again with the held-out success after its evaluation.", ""]
    out = ["## Held-out evaluation", "",
           "| controller | Robot Stuck as run | episodes | successes | success rate | 95 % Wilson interval | "
           "held-out terrains | report |", "|---|---|---:|---:|---:|---|---|---|"]
    for e in evaluation:
        out.append(f"| {e['controller']} | {e['rule']} | {e['n']} | {e['successes']} | "
                   f"{100 * e['successes'] / max(e['n'], 1):.1f} % | {100 * e['ci_low']:.1f} % - "
                   f"{100 * e['ci_high']:.1f} % | {e['terrains']} | `{e['report']}` |")
    return out + [""]


def model_card(info: dict, payload: dict) -> str:
    """MODEL.md of the package: ``info`` as export.json (its ``evaluation``: entries with
    controller, rule, n, successes, ci_low, ci_high, terrains, report; absent: not
    evaluated), ``payload`` the model file's."""
    prov, spec = payload["provenance"], payload["feature_spec"]
    rest = {k: v for k, v in prov.items() if k not in ("dataset", "dataset_sha256", "examples", "terrains")}
    say = lambda k, why: _fmt(prov[k]) if prov.get(k) is not None else f"not recorded ({why})"
    stuck = info["stuck"]
    lines = [
        f"# Model card: {info['name']} {info['version']}", "",
        "## Model", "",
        *_model_lines(payload),
        f"- model file sha256: `{info['model_file_sha256']}`",
        f"- Robot Stuck rule: {'on' if stuck['enabled'] else 'off'} (pf {_fmt(stuck['pf'])}, radius "
        f"{_fmt(stuck['radius'])} m, heading {_fmt(stuck['heading_tol_deg'])} deg)", "",
        "## Training data", "",
        f"- dataset sha256: {'`' + prov['dataset_sha256'] + '`' if prov.get('dataset_sha256') else 'not recorded'}"
        + (f" (`{prov['dataset']}`)" if prov.get("dataset") else ""),
        f"- examples the {'network' if 'mlp' in payload else 'tree'} was fitted on: "
        f"{say('examples', 'not given to the export')}",
        f"- terrains they come from: {say('terrains', 'not given to the export')}",
        f"- other provenance: `{json.dumps(rest, sort_keys=True, default=str)}`", "",
        "## Feature set", "",
        f"- extractor `{spec['extractor']}` version `{spec['version']}`: {len(spec['features'])} features "
        "(names, units and meanings in model.json `payload.feature_spec`)", ""]
    lines += _evaluation_lines(info.get("evaluation"))
    return "\n".join(lines)

