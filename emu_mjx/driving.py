"""The simulated robot driven action by action: what each atomic action does on flat
ground (`action_effects`, `effects_table`), one robot step by step (`drive`), and each
action once from a terrain's start (`first_actions`). The work of ``emu actions`` and
``emu drive`` (their flags: `cloning.app.sim_commands`).
"""

from __future__ import annotations

import numpy as np

from emu_mjx.robot import ACTION_NAMES
from emu_mjx.sensors import wrap_angle
from emu_mjx.sim import Outcome

__all__ = ["action_effects", "drive", "effects_table", "first_actions"]


def _keys(n: int, seed: int):
    import jax

    return jax.random.split(jax.random.PRNGKey(seed), n)


def action_effects(backend_name: str = "native", seed: int = 0, runs: int = 8) -> list[dict]:
    """Mean and spread of each atomic action's effect on flat ground over `runs` stochastic runs.

    Returns one dict per action: name, forward_m and left_m (m, robot frame at the start),
    turn_deg (deg), each as [mean, standard deviation].
    """
    from emu_mjx import make_backend
    from emu_mjx.stepfields import flat_spec
    from emu_mjx.terrain import build_terrain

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


def first_actions(be, terrains, seed: int) -> dict:
    """Each atomic action once from every terrain's start (be: a backend holding `terrains`,
    the runs' keys from `seed`): action name -> its mean forward progress (m) and outcomes."""
    n = len(terrains)
    k = np.repeat(np.arange(n), 8)
    starts = np.array([t.start for t in terrains])
    first = np.tile(np.arange(8), n)
    start = be.teleport(k, starts[k], _keys(8 * n, seed))
    once = be.run_actions(k, start.state, first, _keys(8 * n, seed + 1))
    return {name: {"mean_forward_m": round(float((once.pose[first == a, 0] - start.pose[first == a, 0]).mean()), 4),
                   "outcomes": [int(o) for o in once.outcome[first == a]]}
            for a, name in enumerate(ACTION_NAMES)}

