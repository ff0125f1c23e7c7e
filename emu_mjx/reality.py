"""A stand-in for reality: a PROXY, not a real robot.

Until logs of a physical Emu exist, `RealityProxy` plays the robot: the native MuJoCo
backend with hidden parameters that differ from the nominal model in ways the user of
the logs cannot see (friction, motor stall torque, chassis mass, wheel radius, and, with
``unmodelled=True``, a finer time step and more solver iterations, which no fitted
parameter can represent), the per-run stochasticity of `PhysicsParams`, and the
sensors' noise on every logged pose (position tracker x, y, z and yaw; attitude unit
roll and pitch; `SensorParams`). Everything it writes carries `PROXY_LABEL` as its
source, so no result made from it can pass for a real robot's.

What it does not perturb: the centre of mass (RobotParams has no field for it; the pole's
mass sets it) and the robot's shape apart from the wheel radius.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from emu_mjx.robot import ATOMIC_ACTIONS, RobotParams
from emu_mjx.robot_logs import RobotLog, pose6_from_qpos
from emu_mjx.scene import PhysicsParams
from emu_mjx.sensors import SensorParams, pose_sigmas, wrap_angle
from emu_mjx.terrain import build_terrain
from emu_mjx.terrain_specs import TerrainSpec

__all__ = ["PROXY_LABEL", "PERTURBABLE", "RealityProxy", "hidden_reality", "drive_logs", "measure_poses",
           "mid_tracker_poses", "mid_record_steps"]

PROXY_LABEL = "reality proxy (a perturbed simulator, NOT a real robot)"
# RobotParams fields the proxy may perturb, with the default relative spread of the draw.
PERTURBABLE = {"friction": 0.25, "motor_torque": 0.25, "chassis_mass": 0.25, "wheel_radius": 0.06}
# How the proxy drives between logged actions: mostly forward, so it crosses the terrain.
DRIVE_PROBABILITIES = (0.16, 0.3, 0.16, 0.08, 0.08, 0.07, 0.08, 0.07)


@dataclasses.dataclass(frozen=True)
class RealityProxy:
    """The hidden truth of the stand-in robot (see module docstring).

    Attributes:
      robot, physics: the hidden parameters its native simulator runs with.
      sensors: noise of the logged poses (tracker x, y, z: ``tracker_sigma_xy``; yaw:
        ``tracker_sigma_yaw_deg``; roll, pitch: ``attitude_sigma_deg``).
      label: `PROXY_LABEL`, written as the source of every log.
    """

    robot: RobotParams
    physics: PhysicsParams
    sensors: SensorParams = SensorParams()
    label: str = PROXY_LABEL

    def backend(self, terrains, **kw):
        """A native backend of the proxy's hidden physics over `terrains` (Terrain list)."""
        from emu_mjx.sim_native import NativeBackend

        return NativeBackend(terrains, self.robot, self.physics, **kw)

    def to_dict(self) -> dict:
        return {"label": self.label, "robot": self.robot.to_dict(), "physics": self.physics.to_dict()}


def hidden_reality(seed: int, robot: RobotParams = RobotParams(), physics: PhysicsParams = PhysicsParams(), *,
                   perturb=tuple(PERTURBABLE), spread: float | None = None, unmodelled: bool = True,
                   sensors: SensorParams = SensorParams()) -> RealityProxy:
    """A proxy whose `perturb` fields of `robot` are scaled by U(1 - s, 1 + s), s the field's
    `PERTURBABLE` spread (or `spread`), drawn from `seed`; ``unmodelled`` also halves the
    time step and doubles the solver iterations."""
    unknown = [p for p in perturb if p not in PERTURBABLE]
    if unknown:
        raise ValueError(f"perturb: cannot perturb {unknown}; expected some of {tuple(PERTURBABLE)}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EA1]))
    changes = {}
    for name in perturb:
        s = PERTURBABLE[name] if spread is None else float(spread)
        changes[name] = float(getattr(robot, name) * rng.uniform(1 - s, 1 + s))
    hidden_physics = physics
    if unmodelled:
        hidden_physics = dataclasses.replace(physics, timestep=physics.timestep / 2, iterations=2 * physics.iterations,
                                             ls_iterations=2 * physics.ls_iterations)
    return RealityProxy(dataclasses.replace(robot, **changes), hidden_physics, sensors)


def measure_poses(rng: np.random.Generator, qpos, sensors: SensorParams) -> np.ndarray:
    """(B, 6) noisy x, y, z (m), roll, pitch, yaw (rad) readings of true states qpos (B, 11)."""
    true = pose6_from_qpos(np.asarray(qpos, np.float64))
    out = true + np.asarray(pose_sigmas(sensors)) * rng.standard_normal(true.shape)
    out[:, 3:] = wrap_angle(out[:, 3:])
    return out


def _restart(backend, rows, rng, key_seed: int, count: int):
    """Teleports of robots `rows` to their terrain's start (a little jittered)."""
    import jax

    k = np.asarray(rows)
    starts = backend.terrains.starts[k] + np.stack([rng.uniform(-0.1, 0.4, len(k)), rng.uniform(-0.1, 0.1, len(k)),
                                                    rng.uniform(-0.3, 0.3, len(k))], 1)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(key_seed), count), len(k))
    return backend.teleport(k, starts, np.asarray(keys))


def drive_logs(proxy: RealityProxy, specs, n_actions: int, seed: int, *, robots_per_terrain: int = 1,
               probabilities=DRIVE_PROBABILITIES, backend=None, mid_interval: float | None = None) -> RobotLog:
    """Drive the proxy over `specs` (TerrainSpecs) and log `n_actions` atomic actions.

    One robot per terrain (times `robots_per_terrain`) drives random atomic actions
    (`probabilities`, mostly forward) from its start; a robot that flips, leaves the
    corridor or passes its far end starts again. Each logged start and end pose is a
    noisy reading (`measure_poses`); one reading serves as an action's end and the next
    action's start, as on a robot. The hidden truth is not in the log.

    mid_interval: also log intermediate poses every this many seconds of each action
    (rounded to the proxy's time steps; before the action's end), as a position tracker
    reads them while the robot drives: x, y and yaw with the tracker's noise, z, roll and
    pitch NaN (`mid_tracker_poses`). None: end poses only. The end poses are the same
    readings either way (the intermediate noise has a stream of its own).
    """
    import jax

    if n_actions < 1:
        raise ValueError(f"n_actions: expected >= 1, got {n_actions}")
    record_every = mid_record_steps(mid_interval, proxy.physics)
    n_mid = (proxy.physics.action_steps - 1) // record_every if record_every else 0  # readings before the end
    specs = tuple(specs)
    if not specs or not all(isinstance(s, TerrainSpec) for s in specs):
        raise ValueError("specs: expected a non-empty sequence of TerrainSpec")
    terrains = [build_terrain(s) for s in specs]
    be = backend or proxy.backend(terrains)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1065]))
    mid_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1066]))
    robots = np.repeat(np.arange(len(specs)), robots_per_terrain)
    B = len(robots)
    state = _restart(be, robots, rng, seed, 0)
    qpos, qvel = np.array(state.state.qpos), np.array(state.state.qvel)
    reading = measure_poses(rng, qpos, proxy.sensors)
    cols = {"terrain_id": [], "action": [], "start": [], "end": [], "mid_pose": []}
    p = np.asarray(probabilities, np.float64)
    from emu_mjx.sim import Outcome, RestState

    step, restarts = 0, 0
    while len(cols["action"]) * B < n_actions:
        a = rng.choice(len(ATOMIC_ACTIONS), size=B, p=p / p.sum()).astype(np.int32)
        keys = np.asarray(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed + 1), step), B))
        res = be.run_actions(robots, RestState(qpos, qvel), a, keys, goal_x=be.terrains.x_end[robots],
                             record_every=record_every)
        end = measure_poses(rng, res.state.qpos, proxy.sensors)
        if record_every:
            cols["mid_pose"].append(mid_tracker_poses(mid_rng, res.trajectory[:, :n_mid], proxy.sensors))
        cols["terrain_id"].append(robots.copy())
        cols["action"].append(a)
        cols["start"].append(reading)
        cols["end"].append(end)
        qpos, qvel, reading = np.array(res.state.qpos), np.array(res.state.qvel), end
        again = np.flatnonzero(res.outcome != Outcome.GOING)
        if len(again):
            restarts += 1
            fresh = _restart(be, robots[again], rng, seed, restarts)
            qpos[again], qvel[again] = fresh.state.qpos, fresh.state.qvel
            reading[again] = measure_poses(rng, fresh.state.qpos, proxy.sensors)
        step += 1
    cat = {k: np.concatenate(v)[:n_actions] for k, v in cols.items() if v}  # time-major: every robot alike
    N = len(cat["action"])
    mid_pose = cat.get("mid_pose", np.zeros((N, 0, 6)))
    mid_t = np.broadcast_to((np.arange(n_mid) + 1) * record_every * proxy.physics.timestep, (N, n_mid)).copy()
    extra = {"seed": int(seed), "robots_per_terrain": int(robots_per_terrain)}
    if record_every:
        extra["mid_interval_s"] = float(record_every * proxy.physics.timestep)
    return RobotLog(specs, cat["terrain_id"].astype(np.int64), cat["action"], cat["start"], cat["end"],
                    np.full(N, np.nan), mid_t, mid_pose, proxy.label, extra)


def mid_record_steps(mid_interval: float | None, physics: PhysicsParams) -> int:
    """Time steps of `physics` between logged intermediate poses every ``mid_interval`` s
    (0: None, none logged); refuses an interval outside one action's duration."""
    if mid_interval is None:
        return 0
    if not (np.isfinite(mid_interval) and 0 < mid_interval < physics.action_steps * physics.timestep):
        raise ValueError(f"mid_interval: expected seconds in (0, {physics.action_steps * physics.timestep:g}) "
                         f"(one action's duration), got {mid_interval!r}")
    return max(1, int(round(mid_interval / physics.timestep)))


def mid_tracker_poses(rng: np.random.Generator, trajectory, sensors: SensorParams) -> np.ndarray:
    """(B, K, 6) noisy tracker readings of a recorded trajectory (B, K, 3) of x, y (m) and
    yaw (rad) (`Backend.run_actions`'s ``record_every``): x, y with ``tracker_sigma_xy``,
    yaw with ``tracker_sigma_yaw_deg``; z, roll and pitch NaN, which a planar tracker does
    not read."""
    traj = np.asarray(trajectory, np.float64)
    sig = pose_sigmas(sensors)
    out = np.full(traj.shape[:2] + (6,), np.nan)
    out[..., :2] = traj[..., :2] + sig[0] * rng.standard_normal(traj[..., :2].shape)
    out[..., 5] = wrap_angle(traj[..., 2] + sig[5] * rng.standard_normal(traj.shape[:2]))
    return out
