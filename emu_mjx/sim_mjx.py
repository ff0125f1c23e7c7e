"""MJX backend: thousands of teleported atomic-action rollouts in one jitted, vmapped call.

Terrain per rollout is data, not model: each rollout gathers its block grid from the
stacked `TerrainBatch` and, before every physics step, re-places the mocap windows of
boxes under its colliders (see `emu_mjx.scene`). Per-run friction enters through a
batched ``geom_friction`` (vmap over that model field only); motor gains scale the wheel
speed targets.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from emu_mjx.robot import ATOMIC_ACTIONS, RobotParams
from emu_mjx.scene import BLOCK_HALF_HEIGHT, SUNK_Z, PhysicsParams, window_half_width, windowed_scene_xml
from emu_mjx.sim import (
    Outcome,
    RestState,
    StepResult,
    TerrainBatch,
    draw_run_noise,
    finish,
    poses_from_qpos,
    teleport_qpos,
    validate_actions,
)

__all__ = ["MjxBackend", "window_positions"]


def _quat_to_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def window_positions(qpos, blocks, origin, block_width: float, offsets, half_widths):
    """Mocap positions (n_mocap, 3) of every collider's window for one rollout.

    Args:
      qpos: (nq,) state; the chassis pose is qpos[:7].
      blocks: (ny, nx) block-top heights (m); 0 = floor.
      origin: (2,) world (x, y) of block [0, 0]'s corner (m).
      block_width: block side (m), static.
      offsets: (n_coll, 3) collider centres in the chassis frame (m), static numpy.
      half_widths: per collider window half width k (static ints).
    """
    centres = qpos[:3] + offsets @ _quat_to_mat(qpos[3:7]).T  # (n_coll, 3)
    ny, nx = blocks.shape
    out = []
    for c, k in enumerate(half_widths):
        d = jnp.arange(-k, k + 1)
        col0 = jnp.floor((centres[c, 0] - origin[0]) / block_width).astype(jnp.int32)
        row0 = jnp.floor((centres[c, 1] - origin[1]) / block_width).astype(jnp.int32)
        rows = (row0 + d)[:, None] + 0 * d[None, :]
        cols = 0 * d[:, None] + (col0 + d)[None, :]
        inside = (rows >= 0) & (rows < ny) & (cols >= 0) & (cols < nx)
        h = jnp.where(inside, blocks[jnp.clip(rows, 0, ny - 1), jnp.clip(cols, 0, nx - 1)], 0.0)
        x = origin[0] + (cols + 0.5) * block_width
        y = origin[1] + (rows + 0.5) * block_width
        z = jnp.where(h > 0, h - BLOCK_HALF_HEIGHT, SUNK_Z)
        out.append(jnp.stack([x, y, z], -1).reshape(-1, 3))
    return jnp.concatenate(out, 0)


class MjxBackend:
    """Batched rollouts on MJX (GPU or CPU). See `emu_mjx.sim` for the interface.

    Args:
      terrains: the terrains runs may use (a sequence of `Terrain`, or a `TerrainBatch`).
      robot, physics: robot and simulation parameters (static).
    """

    def __init__(self, terrains, robot: RobotParams = RobotParams(), physics: PhysicsParams = PhysicsParams()):
        self.robot = robot
        self.physics = physics
        self.terrains = terrains if isinstance(terrains, TerrainBatch) else TerrainBatch.from_terrains(terrains)
        bw = self.terrains.block_width
        self.mj_model = mujoco.MjModel.from_xml_string(windowed_scene_xml(robot, physics, bw))
        self.model = mjx.put_model(self.mj_model)
        names = [f"wheel_{n}" for n in ("fl", "fr", "rl", "rr")] + [f"belly{b}" for b in range(len(robot.belly_spheres))]
        self._collider_ids = np.array([mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names])
        self._offsets = self._collider_offsets()
        self._half_widths = tuple(window_half_width(r, bw) for r in robot.collider_radii)
        self._blocks = jnp.asarray(self.terrains.blocks)
        self._origins = jnp.asarray(self.terrains.origins, jnp.float32)
        self._rollout = {}

    def _collider_offsets(self) -> np.ndarray:
        m, d = self.mj_model, mujoco.MjData(self.mj_model)
        d.qpos[:] = 0
        d.qpos[3] = 1.0
        mujoco.mj_kinematics(m, d)
        return np.array(d.geom_xpos[self._collider_ids])  # chassis at the origin, identity pose

    def _compiled(self, record_every: int):
        if record_every not in self._rollout:
            self._rollout[record_every] = jax.jit(self._make_rollout(record_every))
        return self._rollout[record_every]

    def _make_rollout(self, record_every: int):
        m = self.model
        physics = self.physics
        bw = self.terrains.block_width
        offsets = jnp.asarray(self._offsets)
        half_widths = self._half_widths
        n_drive, n_steps = physics.drive_steps, physics.action_steps
        collider_ids = jnp.asarray(self._collider_ids)
        base_friction = m.geom_friction

        def one(blocks, origin, qpos0, qvel0, targets, friction_scale):
            friction = base_friction.at[collider_ids, 0].multiply(friction_scale)
            mr = m.replace(geom_friction=friction)
            d = mjx.make_data(mr).replace(qpos=qpos0, qvel=qvel0)
            drive = jnp.array([targets[0], targets[1], targets[0], targets[1]])

            def step(d, t):
                mocap = window_positions(d.qpos, blocks, origin, bw, offsets, half_widths)
                ctrl = jnp.where(t < n_drive, drive, 0.0)
                d = mjx.step(mr, d.replace(mocap_pos=mocap, ctrl=ctrl))
                pose = poses_from_qpos(d.qpos, jnp)[0] if record_every else None
                return d, pose

            d, poses = jax.lax.scan(step, d, jnp.arange(n_steps))
            traj = poses[record_every - 1 :: record_every] if record_every else None
            return d.qpos, d.qvel, traj

        def batched(all_blocks, all_origins, terrain_index, qpos0, qvel0, targets, friction_scale):
            return jax.vmap(one)(all_blocks[terrain_index], all_origins[terrain_index], qpos0, qvel0,
                                 targets, friction_scale)

        return batched

    def _run(self, terrain_index, qpos0, qvel0, targets, friction_scale, record_every):
        fn = self._compiled(int(record_every))
        qpos, qvel, traj = fn(
            self._blocks,
            self._origins,
            jnp.asarray(terrain_index, jnp.int32),
            jnp.asarray(qpos0, jnp.float32),
            jnp.asarray(qvel0, jnp.float32),
            jnp.asarray(targets, jnp.float32),
            jnp.asarray(friction_scale, jnp.float32),
        )
        return np.asarray(qpos), np.asarray(qvel), None if traj is None else np.asarray(traj)

    def teleport(self, terrain_index, poses, keys, *, record_every: int = 0) -> StepResult:
        k = np.asarray(terrain_index, np.int64)
        noise = draw_run_noise(keys, self.physics)
        qpos0 = teleport_qpos(self.terrains, self.robot, k, poses, noise)
        B = qpos0.shape[0]
        qpos, qvel, traj = self._run(k, qpos0, np.zeros((B, 10)), np.zeros((B, 2)), noise.friction, record_every)
        res = finish(qpos0, qpos, qvel, self.terrains.corridors[k], None, traj)
        outcome = np.where(res.outcome == Outcome.STUCK, Outcome.GOING, res.outcome).astype(np.int8)
        return StepResult(res.state, res.pose, res.tilt, outcome, res.at_rest, res.trajectory)

    def run_actions(self, terrain_index, states: RestState, actions, keys, goal_x=None,
                    *, record_every: int = 0) -> StepResult:
        k = np.asarray(terrain_index, np.int64)
        B = len(states)
        a = validate_actions(actions, B)
        if k.shape != (B,):
            raise ValueError(f"terrain_index: expected shape ({B},), got {k.shape}")
        noise = draw_run_noise(keys, self.physics)
        speeds = np.array([(x.left, x.right) for x in ATOMIC_ACTIONS]) * self.robot.max_wheel_speed
        targets = speeds[a] * np.stack([noise.gain_left, noise.gain_right], 1)
        qpos, qvel, traj = self._run(k, states.qpos, states.qvel, targets, noise.friction, record_every)
        return finish(states.qpos, qpos, qvel, self.terrains.corridors[k], goal_x, traj)
