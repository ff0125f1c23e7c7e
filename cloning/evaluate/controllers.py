"""Controllers behind one interface, batched over episodes.

A controller sees an `Observation` of B robots each control cycle and returns one atomic
action per robot. Baselines from the paper (Section III):

* `AlwaysForward`: the naive controller, always action 1 (straight forward).
* `search.DefaultMDP` (the blind planner) fits this interface by duck typing; it sits
  with the other planners in `search/`.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

__all__ = ["Observation", "Controller", "AlwaysForward"]


@dataclasses.dataclass(frozen=True)
class Observation:
    """What the controllers may use at one control cycle, for B robots.

    Attributes:
      pose: (B, 3) tracked x, y (m), yaw (rad).
      corridor: (B, 2) corridor y_min, y_max (m); the desired direction is +x.
      frames: sensor frames (`emu_mjx.sensors.Frame`, batched) or None when no controller
        asked for them.
      step: control cycle index.
      states: the simulator's rest states (`emu_mjx.RestState`, B) — only an oracle that
        plans in the simulator may look at them.
      terrain_index: (B,) index of each robot's terrain in the backend (for the oracle).
    """

    pose: np.ndarray
    corridor: np.ndarray
    frames: object = None
    step: int = 0
    states: object = None
    terrain_index: np.ndarray | None = None


class Controller(Protocol):
    """A batched controller: ``reset(B)`` gives its state for B robots, ``act(state, obs)``
    returns (B,) int actions and the new state.

    A controller with a Robot Stuck rule may also offer ``plain_actions(state) -> (B,)
    int``: the actions of its last ``act`` as they would have been without the rule
    (argmax P(a|s)); the harness records them (`EpisodeResults.plain_actions`) so the
    report can say how often the rule changed an action.
    """

    name: str
    needs_frames: bool

    def reset(self, batch: int) -> object: ...

    def act(self, state: object, obs: Observation) -> tuple[np.ndarray, object]: ...


@dataclasses.dataclass(frozen=True)
class AlwaysForward:
    name: str = "Always Forward"
    needs_frames: bool = False

    def reset(self, batch: int):
        return None

    def act(self, state, obs: Observation):
        return np.ones(len(obs.pose), np.int32), state
