"""The simulation interface shared by the two backends (MJX and native MuJoCo).

A *rest state* is the robot's full simulator state (qpos, qvel) after an atomic action
or a teleport has settled; setting it again reproduces the robot exactly, which is what
the A* instructor's node expansion needs. Every call takes a batch:

* ``teleport(terrain_index (B,), poses (B, 3), keys (B, 2))``: place the robot at
  (x, y, yaw) just above the terrain under its colliders, with a small pose jitter, and let it drop
  and settle with the wheels braked for one action's duration;
* ``run_actions(terrain_index (B,), states, actions (B,), keys (B, 2), goal_x (B,))``:
  from each rest state drive the wheels at the action's preset speeds for
  ``PhysicsParams.drive_time`` then brake for ``settle_time``.

Both return a `StepResult` with the new rest states, poses and an `Outcome` per run.
Per-run stochasticity (friction and per-side motor gains for every run, pose jitter for
teleports) is drawn with `jax.random` from the run's key in both backends, so the same
key gives the same draw, and the same result, on either backend.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Sequence

import numpy as np

from emu_mjx.robot import ATOMIC_ACTIONS, RobotParams
from emu_mjx.scene import PhysicsParams, collider_positions

__all__ = [
    "Outcome",
    "RestState",
    "StepResult",
    "TerrainBatch",
    "Backend",
    "RunNoise",
    "draw_run_noise",
    "padded_batch",
    "run_noise_uniforms",
    "scale_run_noise",
    "classify_outcomes",
    "poses_from_qpos",
    "teleport_qpos",
    "validate_actions",
]

FLIP_TILT = np.radians(70.0)  # chassis tilt beyond which the robot has flipped over
STUCK_DISTANCE = 0.01  # m: an action that moves the robot less than this ...
STUCK_TURN = np.radians(2.0)  # ... and turns it less than this did not move it
REST_SPEED = 0.02  # m/s: chassis speed under which the robot counts as at rest


class Outcome(enum.IntEnum):
    """What became of one run (ordered by precedence when several hold)."""

    GOING = 0
    GOAL = 1
    FLIPPED = 2
    STUCK = 3
    LEFT_CORRIDOR = 4


@dataclasses.dataclass(frozen=True)
class RestState:
    """A batch of simulator states. qpos (B, 11): chassis x, y, z (m), quaternion w, x, y, z,
    four wheel angles (rad); qvel (B, 10): chassis linear (m/s) and angular (rad/s)
    velocity, four wheel speeds (rad/s)."""

    qpos: np.ndarray
    qvel: np.ndarray

    def __len__(self) -> int:
        return int(self.qpos.shape[0])

    def __getitem__(self, idx) -> "RestState":
        return RestState(np.asarray(self.qpos)[idx], np.asarray(self.qvel)[idx])

    @staticmethod
    def concatenate(states: Sequence["RestState"]) -> "RestState":
        return RestState(np.concatenate([s.qpos for s in states]), np.concatenate([s.qvel for s in states]))


@dataclasses.dataclass(frozen=True)
class StepResult:
    """Result of a batch of teleports or atomic actions.

    Attributes:
      state: the rest states reached (B runs).
      pose: (B, 3) x, y (m), yaw (rad) at the end.
      tilt: (B,) angle between the chassis z axis and the world z axis (rad).
      outcome: (B,) int8 `Outcome` codes.
      at_rest: (B,) bool, chassis speed below REST_SPEED at the end.
      trajectory: (B, T, 3) poses every `record_every` steps, or None.
    """

    state: RestState
    pose: np.ndarray
    tilt: np.ndarray
    outcome: np.ndarray
    at_rest: np.ndarray
    trajectory: np.ndarray | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class TerrainBatch:
    """Terrains stacked for one backend. All grids are padded with floor (0 m) to one shape.

    Attributes:
      blocks: (T, ny, nx) float32 block-top heights (m).
      block_width: side of a block (m), shared by the batch.
      origins: (T, 2) world (x, y) of block [0, 0]'s corner (m).
      corridors: (T, 2) corridor y_min, y_max (m).
      starts: (T, 3) start pose x, y (m), yaw (rad) of each terrain.
      x_end: (T,) far end of each corridor (m): the stepfield dash's finish line.
    """

    blocks: np.ndarray
    block_width: float
    origins: np.ndarray
    corridors: np.ndarray
    starts: np.ndarray
    x_end: np.ndarray

    @staticmethod
    def from_terrains(terrains: Sequence) -> "TerrainBatch":
        if len(terrains) == 0:
            raise ValueError("terrains: expected at least one Terrain")
        widths = {float(t.block_width) for t in terrains}
        if len(widths) != 1:
            raise ValueError(f"terrains: all terrains of one backend need one block_width, got {sorted(widths)}")
        ny = max(t.blocks.shape[0] for t in terrains)
        nx = max(t.blocks.shape[1] for t in terrains)
        blocks = np.zeros((len(terrains), ny, nx), np.float32)
        for k, t in enumerate(terrains):
            b = np.asarray(t.blocks, np.float32)
            if b.ndim != 2 or not np.all(np.isfinite(b)) or np.any(b < 0):
                raise ValueError(f"terrains[{k}].blocks: expected a 2-D grid of finite heights >= 0 m")
            blocks[k, : b.shape[0], : b.shape[1]] = b
        origins = np.array([t.origin for t in terrains], np.float64)
        corridors = np.array([(t.corridor.y_min, t.corridor.y_max) for t in terrains], np.float64)
        starts = np.array([t.start for t in terrains], np.float64)
        x_end = np.array([t.corridor.x_end for t in terrains], np.float64)
        return TerrainBatch(blocks, widths.pop(), origins, corridors, starts, x_end)

    def __len__(self) -> int:
        return int(self.blocks.shape[0])

    def extent(self, k: int) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of terrain k's block grid (m)."""
        ny, nx = self.blocks.shape[1:]
        x0, y0 = self.origins[k]
        return x0, x0 + nx * self.block_width, y0, y0 + ny * self.block_width

    def sphere_clearance(self, k: np.ndarray, xy: np.ndarray, radius: float) -> np.ndarray:
        """(B,) the lowest height of the centre of a sphere of ``radius`` (m) over each
        (x, y) in xy (B, 2) on terrains k (B,) that touches no block top (a cell as a
        flat-topped column) and not the floor (0 m): max over the cells nearer than the
        radius of top + sqrt(radius^2 - d^2), d the horizontal distance to the cell."""
        bw, r = self.block_width, float(radius)
        ny, nx = self.blocks.shape[1:]
        n = int(np.ceil(r / bw)) + 1
        rel = np.asarray(xy, np.float64) - self.origins[k]
        d = np.arange(-n, n + 1)
        cols = np.floor(rel[:, 0:1] / bw).astype(np.int64) + d[None, :]  # (B, m)
        rows = np.floor(rel[:, 1:2] / bw).astype(np.int64) + d[None, :]
        gap_x = np.maximum(np.maximum(cols * bw - rel[:, 0:1], rel[:, 0:1] - (cols + 1) * bw), 0.0)
        gap_y = np.maximum(np.maximum(rows * bw - rel[:, 1:2], rel[:, 1:2] - (rows + 1) * bw), 0.0)
        d2 = gap_y[:, :, None] ** 2 + gap_x[:, None, :] ** 2
        inside = (rows[:, :, None] >= 0) & (rows[:, :, None] < ny) & (cols[:, None, :] >= 0) & (cols[:, None, :] < nx)
        h = self.blocks[k[:, None, None], np.clip(rows, 0, ny - 1)[:, :, None], np.clip(cols, 0, nx - 1)[:, None, :]]
        top = np.where(inside & (d2 < r * r), h + np.sqrt(np.maximum(r * r - d2, 0.0)), r)
        return top.reshape(len(k), -1).max(axis=1)


class Backend:
    """What both simulation backends provide; a backend implements `_rollout`.

    Attributes:
      robot, physics: the robot and simulation parameters (static).
      terrains: the `TerrainBatch` that `terrain_index` arguments index into.
    """

    robot: RobotParams
    physics: PhysicsParams
    terrains: TerrainBatch

    def _rollout(self, terrain_index, qpos0, qvel0, targets, friction_scale, record_every: int):
        """Run one action's duration per run: wheels at targets (B, 2) rad/s (left, right)
        for drive_time, then braked. Returns final qpos (B, 11), qvel (B, 10) and the
        trajectory (B, T, 3) or None."""
        raise NotImplementedError

    def with_terrains(self, terrains) -> "Backend":
        """This backend over other terrains of the same stacked shape and block width,
        reusing what it has built (compiled programs); backends that can do so override it
        (`emu_mjx.sim_mjx.MjxBackend.with_terrains`). Others: build a new backend."""
        raise NotImplementedError(f"{type(self).__name__} has no with_terrains; build a new backend on the terrains")

    def teleport(self, terrain_index, poses, keys, *, record_every: int = 0) -> StepResult:
        """Drop the robot at poses (B, 3) x, y (m), yaw (rad), jittered, and let it settle."""
        k = _terrain_index(terrain_index, len(np.asarray(poses)), len(self.terrains))
        noise = draw_run_noise(keys, self.physics)
        qpos0 = teleport_qpos(self.terrains, self.robot, k, poses, noise)
        B = qpos0.shape[0]
        qpos, qvel, traj = self._rollout(k, qpos0, np.zeros((B, 10)), np.zeros((B, 2)), noise.friction, record_every)
        res = finish(qpos0, qpos, qvel, self.terrains.corridors[k], None, traj)
        outcome = np.where(res.outcome == Outcome.STUCK, Outcome.GOING, res.outcome).astype(np.int8)
        return dataclasses.replace(res, outcome=outcome)

    def run_actions(self, terrain_index, states: RestState, actions, keys, goal_x=None,
                    *, record_every: int = 0) -> StepResult:
        """Run atomic actions (B,) from rest states; goal_x (B,) is each run's goal line (m)."""
        B = len(states)
        k = _terrain_index(terrain_index, B, len(self.terrains))
        a = validate_actions(actions, B)
        noise = draw_run_noise(keys, self.physics)
        if noise.friction.shape != (B,):
            raise ValueError(f"keys: expected {B} keys, got {noise.friction.shape[0]}")
        speeds = np.array([(x.left, x.right) for x in ATOMIC_ACTIONS]) * self.robot.max_wheel_speed
        targets = speeds[a] * np.stack([noise.gain_left, noise.gain_right], 1)
        qpos, qvel, traj = self._rollout(k, np.asarray(states.qpos, np.float64), np.asarray(states.qvel, np.float64),
                                         targets, noise.friction, record_every)
        return finish(states.qpos, qpos, qvel, self.terrains.corridors[k], goal_x, traj)


def _terrain_index(terrain_index, batch: int, n_terrains: int) -> np.ndarray:
    k = np.asarray(terrain_index)
    if k.shape != (batch,) or not np.issubdtype(k.dtype, np.integer):
        raise ValueError(f"terrain_index: expected ({batch},) integer indices, got shape {k.shape} dtype {k.dtype}")
    if np.any(k < 0) or np.any(k >= n_terrains):
        raise ValueError(f"terrain_index: expected indices in 0..{n_terrains - 1}, got {int(k.min())}..{int(k.max())}")
    return k.astype(np.int64)


@dataclasses.dataclass(frozen=True)
class RunNoise:
    """Per-run draws (all (B,)): friction scale, left/right motor gains, pose jitter."""

    friction: np.ndarray
    gain_left: np.ndarray
    gain_right: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    dyaw: np.ndarray


def draw_run_noise(keys, physics: PhysicsParams) -> RunNoise:
    """Draw each run's stochasticity from its key (keys: (B, 2) uint32 raw keys or typed keys)."""
    import jax
    import jax.numpy as jnp

    keys = jnp.asarray(keys)
    if keys.ndim != 2 or keys.shape[1] != 2:
        raise ValueError(f"keys: expected (B, 2) uint32 PRNG keys (jax.random.split(key, B)), got shape {keys.shape}")

    # Pad the batch (in numpy) to a power of two (>= 8) so that JAX builds its per-shape
    # kernels for few batch sizes: each new size cost about 0.3 s, and the native A* sends
    # many. The draws are per key, so padding changes none of them.
    keys = np.asarray(keys).astype(np.uint32)
    B = keys.shape[0]
    P = padded_batch(B)
    if 0 < B < P:
        keys = np.concatenate([keys, np.broadcast_to(keys[:1], (P - B, 2))])
    u = np.asarray(jax.vmap(run_noise_uniforms)(jnp.asarray(keys)), np.float64)[:B]
    return RunNoise(*scale_run_noise(u, physics, np).T)


def padded_batch(n: int, minimum: int = 8) -> int:
    """The batch size a call of ``n`` runs is padded to: the smallest power of two >= n and
    >= ``minimum`` (so jitted functions compile for few shapes)."""
    return max(int(minimum), 1 << max(0, int(n) - 1).bit_length())


def run_noise_uniforms(key):
    """One run's six U(-1, 1) draws from its key (JAX, traceable)."""
    import jax

    return jax.random.uniform(key, (6,), minval=-1.0, maxval=1.0)


def scale_run_noise(u, physics: PhysicsParams, xp=np):
    """(..., 6) draws -> friction scale, left and right motor gains, x and y jitter (m), yaw
    jitter (rad). Shared by `draw_run_noise` and the JAX evaluation loop."""
    fj, gj = physics.friction_jitter, physics.motor_gain_jitter
    pj, yj = physics.pose_jitter
    scale = xp.asarray([fj, gj, gj, pj, pj, yj], dtype=u.dtype)
    return xp.asarray([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=u.dtype) + scale * u


def validate_actions(actions, batch: int) -> np.ndarray:
    """(B,) int32 action indices, or a clear error for unknown actions."""
    a = np.asarray(actions)
    if a.shape != (batch,):
        raise ValueError(f"actions: expected shape ({batch},), got {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"actions: expected integer action indices 0..{len(ATOMIC_ACTIONS) - 1}, got dtype {a.dtype}")
    bad = (a < 0) | (a >= len(ATOMIC_ACTIONS))
    if bad.any():
        raise ValueError(f"actions: unknown atomic action {int(a[bad][0])}; expected 0..{len(ATOMIC_ACTIONS) - 1}")
    return a.astype(np.int32)


def _quat_yaw(yaw):
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=-1)


def teleport_qpos(terrains: TerrainBatch, robot: RobotParams, terrain_index, poses, noise: RunNoise) -> np.ndarray:
    """(B, 11) drop poses: jittered (x, y, yaw), level, the chassis 5 mm above the lowest
    height at which none of its terrain colliders (`collider_positions`) touches the
    terrain (`TerrainBatch.sphere_clearance`), so the robot drops by no more than the
    terrain under its own colliders asks (from the highest cell within reach, as before,
    a boulder's top on rubble dropped it from a height that threw it)."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim == 1 and poses.shape == (3,):
        poses = poses[None]
    k = np.asarray(terrain_index, np.int64)
    if poses.ndim != 2 or poses.shape[1] != 3 or not np.all(np.isfinite(poses)):
        raise ValueError(f"poses: expected finite (B, 3) x, y (m), yaw (rad), got shape {poses.shape}")
    B = poses.shape[0]
    for b in range(B):
        x0, x1, y0, y1 = terrains.extent(int(k[b]))
        cy0, cy1 = terrains.corridors[k[b]]
        x, y = poses[b, :2]
        if not (x0 <= x <= x1 and min(y0, cy0) <= y <= max(y1, cy1)):
            raise ValueError(
                f"poses[{b}]: ({x:.3f}, {y:.3f}) m is off terrain {int(k[b])} "
                f"(x in [{x0:.3f}, {x1:.3f}], y in [{min(y0, cy0):.3f}, {max(y1, cy1):.3f}])"
            )
    x = poses[:, 0] + noise.dx
    y = poses[:, 1] + noise.dy
    yaw = poses[:, 2] + noise.dyaw
    c, s = np.cos(yaw), np.sin(yaw)
    z = np.full(B, -np.inf)
    for (ox, oy, oz), r in zip(collider_positions(robot), robot.collider_radii):
        xy = np.stack([x + c * ox - s * oy, y + s * ox + c * oy], 1)
        z = np.maximum(z, terrains.sphere_clearance(k, xy, r) - oz)
    qpos = np.zeros((B, 11))
    qpos[:, 0], qpos[:, 1] = x, y
    qpos[:, 2] = z + 0.005
    qpos[:, 3:7] = _quat_yaw(yaw)
    return qpos


def poses_from_qpos(qpos, xp=np):
    """(..., 3) x, y, yaw and (...,) tilt (rad) from (..., >=7) free-joint qpos."""
    w, qx, qy, qz = qpos[..., 3], qpos[..., 4], qpos[..., 5], qpos[..., 6]
    yaw = xp.arctan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    up_z = 1 - 2 * (qx * qx + qy * qy)  # world z component of the body z axis
    tilt = xp.arccos(xp.clip(up_z / (w * w + qx * qx + qy * qy + qz * qz), -1.0, 1.0))
    return xp.stack([qpos[..., 0], qpos[..., 1], yaw], axis=-1), tilt


def classify_outcomes(start_qpos, end_qpos, end_qvel, corridor_y, goal_x=None, xp=np):
    """(B,) int8 outcome codes of runs from start to end states.

    Precedence: flipped (tilt > 70 deg), left the corridor (chassis centre outside
    [y_min, y_max]), reached the goal line (chassis centre x >= goal_x), stuck (moved
    < 1 cm and turned < 2 deg), else still going. corridor_y: (B, 2); goal_x: (B,) or None.
    """
    p0, _ = poses_from_qpos(start_qpos, xp)
    p1, tilt = poses_from_qpos(end_qpos, xp)
    moved = xp.hypot(p1[:, 0] - p0[:, 0], p1[:, 1] - p0[:, 1])
    dyaw = xp.abs(xp.arctan2(xp.sin(p1[:, 2] - p0[:, 2]), xp.cos(p1[:, 2] - p0[:, 2])))
    out = xp.full(p1.shape[:1], int(Outcome.GOING), dtype=xp.int8)
    out = xp.where((moved < STUCK_DISTANCE) & (dyaw < STUCK_TURN), int(Outcome.STUCK), out)
    if goal_x is not None:
        out = xp.where(p1[:, 0] >= goal_x, int(Outcome.GOAL), out)
    outside = (p1[:, 1] < corridor_y[:, 0]) | (p1[:, 1] > corridor_y[:, 1])
    out = xp.where(outside, int(Outcome.LEFT_CORRIDOR), out)
    out = xp.where(tilt > FLIP_TILT, int(Outcome.FLIPPED), out)
    return out.astype(xp.int8)


def finish(start_qpos, qpos, qvel, corridor_y, goal_x, trajectory) -> StepResult:
    """Shared tail of both backends: poses, tilt, rest check and outcomes (numpy)."""
    qpos = np.asarray(qpos, np.float64)
    qvel = np.asarray(qvel, np.float64)
    pose, tilt = poses_from_qpos(qpos)
    outcome = classify_outcomes(np.asarray(start_qpos), qpos, qvel, np.asarray(corridor_y),
                                None if goal_x is None else np.asarray(goal_x, np.float64))
    at_rest = np.linalg.norm(qvel[:, :3], axis=1) < REST_SPEED
    return StepResult(RestState(qpos, qvel), pose, tilt, outcome, at_rest, trajectory)
