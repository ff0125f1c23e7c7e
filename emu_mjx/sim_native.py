"""Native MuJoCo backend: `mujoco.rollout` over threads, every block a static box.

This is the CPU backend and the reference MJX is checked against. Each terrain becomes
one MjModel (all terrains of a batch padded to one grid, so every model has the same size
signature, as `mujoco.rollout` requires); per-run friction is a per-run copy of its
terrain's model.
"""

from __future__ import annotations

import copy
import os

import mujoco
import numpy as np
from mujoco import rollout

from emu_mjx.robot import ATOMIC_ACTIONS, RobotParams
from emu_mjx.scene import PhysicsParams, native_scene_xml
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

__all__ = ["NativeBackend"]

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


class NativeBackend:
    """Batched rollouts on MuJoCo's C engine with a thread pool. Interface: `emu_mjx.sim`.

    Args:
      terrains: a sequence of `Terrain` or a `TerrainBatch`.
      robot, physics: robot and simulation parameters.
      nthread: worker threads (default: all cores).
    """

    def __init__(self, terrains, robot: RobotParams = RobotParams(), physics: PhysicsParams = PhysicsParams(),
                 nthread: int | None = None):
        self.robot = robot
        self.physics = physics
        self.terrains = terrains if isinstance(terrains, TerrainBatch) else TerrainBatch.from_terrains(terrains)
        self.nthread = int(nthread or os.cpu_count() or 1)
        tb = self.terrains
        self.models = [
            mujoco.MjModel.from_xml_string(
                native_scene_xml(robot, physics, tb.blocks[k], tb.block_width, tuple(tb.origins[k])))
            for k in range(len(tb))
        ]
        names = [f"wheel_{n}" for n in ("fl", "fr", "rl", "rr")] + [f"belly{b}" for b in range(len(robot.belly_spheres))]
        self._collider_ids = np.array([mujoco.mj_name2id(self.models[0], mujoco.mjtObj.mjOBJ_GEOM, n) for n in names])
        self._datas = [mujoco.MjData(self.models[0]) for _ in range(self.nthread)]
        self._nstate = mujoco.mj_stateSize(self.models[0], _STATE)

    def _run(self, terrain_index, qpos0, qvel0, targets, friction_scale, record_every):
        B = qpos0.shape[0]
        models = []
        for b in range(B):
            m = copy.copy(self.models[int(terrain_index[b])])
            m.geom_friction[self._collider_ids, 0] *= friction_scale[b]
            models.append(m)
        d = mujoco.MjData(models[0])
        init = np.empty((B, self._nstate))
        for b in range(B):
            mujoco.mj_resetData(models[b], d)
            d.qpos[:] = qpos0[b]
            d.qvel[:] = qvel0[b]
            mujoco.mj_getState(models[b], d, init[b], _STATE)
        n_steps, n_drive = self.physics.action_steps, self.physics.drive_steps
        ctrl = np.zeros((B, n_steps, 4))
        ctrl[:, :n_drive, 0::2] = targets[:, None, 0:1]
        ctrl[:, :n_drive, 1::2] = targets[:, None, 1:2]
        state, _ = rollout.rollout(models, self._datas, init, ctrl)
        nq, nv = models[0].nq, models[0].nv
        qpos = state[:, :, 1 : 1 + nq]
        qvel = state[:, -1, 1 + nq : 1 + nq + nv]
        traj = poses_from_qpos(qpos[:, record_every - 1 :: record_every])[0] if record_every else None
        return qpos[:, -1], qvel, traj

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
        qpos, qvel, traj = self._run(k, np.asarray(states.qpos), np.asarray(states.qvel), targets,
                                     noise.friction, record_every)
        return finish(states.qpos, qpos, qvel, self.terrains.corridors[k], goal_x, traj)
