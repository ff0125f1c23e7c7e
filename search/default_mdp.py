"""The Default MDP baseline (paper, Section III): the "blind" short-range planner.

It knows only the flat-ground effect of each atomic action (`FLAT_GROUND_EFFECTS`, the
table `./emu actions` measures), the tracked pose and the corridor, never the terrain.
Each cycle it solves a short-horizon deterministic MDP by exhaustive lookahead over all
8^H action sequences (H = 3 by default): reward = progress along the corridor, minus a
large penalty for any predicted pose outside the corridor (with a margin for the robot's
half width), minus a small penalty for heading away from the desired direction; it
replans every step and takes the first action of the best sequence.

It fits the batched controller interface of `cloning.evaluate.controllers` (``reset``,
``act``, ``needs_frames``, ``name``) by duck typing; this module does not import `cloning`.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from emu_mjx.sensors import wrap_angle

__all__ = ["DefaultMDP", "FLAT_GROUND_EFFECTS", "flat_ground_prediction"]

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


def flat_ground_prediction(pose: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Flat-ground pose after `action` from `pose` (..., 3)."""
    e = FLAT_GROUND_EFFECTS[action]
    fwd, left, turn = e[..., 0], e[..., 1], e[..., 2]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return np.stack([pose[..., 0] + c * fwd - s * left, pose[..., 1] + s * fwd + c * left, pose[..., 2] + turn], -1)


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
        seqs = np.array(list(itertools.product(range(8), repeat=self.horizon)))  # (S, H)
        B = len(obs.pose)
        pose = np.broadcast_to(obs.pose[:, None, :], (B, len(seqs), 3)).copy()
        value = np.zeros((B, len(seqs)))
        lo = obs.corridor[:, 0, None] + self.margin
        hi = obs.corridor[:, 1, None] - self.margin
        for h in range(self.horizon):
            nxt = flat_ground_prediction(pose, seqs[None, :, h])
            value += nxt[..., 0] - pose[..., 0]
            outside = np.maximum(lo - nxt[..., 1], 0) + np.maximum(nxt[..., 1] - hi, 0)
            value -= 100.0 * outside
            value -= self.heading_weight * np.abs(wrap_angle(nxt[..., 2]))
            pose = nxt
        best = np.argmax(value, axis=1)
        return seqs[best, 0].astype(np.int32), state
