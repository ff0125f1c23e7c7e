"""The Default MDP baseline (paper, Section III): the "blind" short-range planner.

It knows only the flat-ground effect of each atomic action (`FLAT_GROUND_EFFECTS`, the
table `./emu actions` measures), the tracked pose and the corridor, never the terrain.
Each cycle it solves a short-horizon deterministic MDP by exhaustive lookahead over all
8^H action sequences (H = 3 by default): reward = progress along the corridor, minus a
large penalty for any predicted pose outside the corridor (with a margin for the robot's
half width), minus a small penalty for heading away from the desired direction; it
replans every step and takes the first action of the best sequence.

The decision is written once, `plan_actions`, against an array namespace: `DefaultMDP.act`
calls it with numpy (float64), the JAX episode loop (`cloning.evaluate.episodes_jax`) with
jax.numpy inside its jitted scan (JAX's default float).

`DefaultMDP` fits the batched controller interface of `cloning.evaluate.controllers`
(``reset``, ``act``, ``needs_frames``, ``name``) by duck typing; this module does not
import `cloning`.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np

from emu_mjx.sensors import wrap_angle

__all__ = ["DefaultMDP", "FLAT_GROUND_EFFECTS", "flat_ground_prediction", "plan_actions"]

# Mean flat-ground effect of each atomic action in the robot frame at its start:
# (forward m, left m, turn rad). Measured with `./emu actions` (docs/decisions.md).
FLAT_GROUND_EFFECTS = np.array([
    (0.138, 0.017, np.radians(12.0)),
    (0.225, 0.001, np.radians(0.2)),
    (0.138, -0.016, np.radians(-11.5)),
    (-0.003, 0.005, np.radians(33.7)),
    (-0.004, -0.006, np.radians(-33.8)),
    (-0.138, 0.013, np.radians(-11.3)),
    (-0.224, 0.001, np.radians(-0.3)),
    (-0.140, -0.013, np.radians(12.0)),
])


def flat_ground_prediction(pose, action, xp=np):
    """Flat-ground pose after `action` from `pose`: pose (..., 3) x, y (m), yaw (rad);
    action: int array broadcasting with pose[..., 0]; returns (..., 3). `xp`: numpy or
    jax.numpy (the effects table is taken in xp's default float)."""
    e = xp.asarray(FLAT_GROUND_EFFECTS)[action]
    fwd, left, turn = e[..., 0], e[..., 1], e[..., 2]
    c, s = xp.cos(pose[..., 2]), xp.sin(pose[..., 2])
    return xp.stack([pose[..., 0] + c * fwd - s * left, pose[..., 1] + s * fwd + c * left, pose[..., 2] + turn], -1)


@functools.lru_cache(maxsize=None)
def _action_sequences(horizon: int) -> np.ndarray:
    """(8^horizon, horizon) int64, read-only: every action sequence in lexicographic order
    (horizon >= 1)."""
    seqs = np.array(list(itertools.product(range(8), repeat=horizon)), np.int64)
    seqs.flags.writeable = False
    return seqs


def plan_actions(pose, corridor, planner, xp=np):
    """The Default MDP's decision for B robots: the first action of the best sequence.

    Args:
      pose: (B, 3) tracked x, y (m), yaw (rad).
      corridor: (B, 2) corridor y_min, y_max (m); the desired direction is +x.
      planner: its ``horizon`` (a Python int: it sets the 8^H sequences' shape), ``margin``
        and ``heading_weight`` (a `DefaultMDP`; the JAX episode loop passes these two as
        traced () arrays, so one compiled program serves every setting of one horizon).
      xp: numpy or jax.numpy; the same operations in the same order in both (numpy
        computes in float64, JAX in its default float).
    Returns (B,) int32 actions; ties go to the first maximum (sequences in lexicographic order),
    as np.argmax and jnp.argmax both pick.
    """
    seqs = _action_sequences(planner.horizon)  # (S, H)
    B, S = pose.shape[0], len(seqs)
    p = xp.broadcast_to(pose[:, None, :], (B, S, 3))
    value = xp.zeros((B, S))
    lo = corridor[:, 0, None] + planner.margin
    hi = corridor[:, 1, None] - planner.margin
    for h in range(planner.horizon):
        nxt = flat_ground_prediction(p, seqs[None, :, h], xp)
        value = value + (nxt[..., 0] - p[..., 0])  # progress along +x
        outside = xp.maximum(lo - nxt[..., 1], 0) + xp.maximum(nxt[..., 1] - hi, 0)
        value = value - 100.0 * outside
        value = value - planner.heading_weight * xp.abs(wrap_angle(nxt[..., 2], xp))
        p = nxt
    best = xp.argmax(value, axis=1)
    return xp.asarray(seqs[:, 0].astype(np.int32))[best]


@dataclasses.dataclass(frozen=True)
class DefaultMDP:
    """Blind short-range planner assuming a flat floor (see module docstring).

    Attributes:
      horizon: lookahead depth H (8^H sequences evaluated per robot per cycle).
      margin: required distance of the chassis centre from the corridor edges (m).
      heading_weight: penalty per radian of heading error at each predicted step (m/rad).
    """

    horizon: int = 3
    margin: float = 0.22
    heading_weight: float = 0.05
    name: str = "Default MDP"
    needs_frames: bool = False

    def reset(self, batch: int):
        return None

    def act(self, state, obs):
        """((B,) int32 actions of `plan_actions` on obs.pose and obs.corridor, state)."""
        return plan_actions(np.asarray(obs.pose), np.asarray(obs.corridor), self, np), state
