"""The autonomous instructor along a whole stepfield sequence (paper II-C).

The robot is teleported to the terrain's start pose and settles; then successive 1 m
A* searches (`search.astar`) carry it along the corridor: each search's goal line is
``goal_distance`` (1 m) ahead of the rest state where the previous one ended, capped at
the corridor's far end ``x_end``; the graph is rebuilt for every 1 m run, with a fresh
key, so the simulator is stochastic between runs and frozen within one. The sequence is
solved when the robot's centre passes ``x_end`` (4.8 m for the default 3.3 m sequence).

The found paths are then *replayed*: the demonstration's steps are the path nodes' stored
rest states (exactly what the search simulated), the action chosen there, the action's
outcome and the sensing footprint of the search from that node (how far ahead of the
step's pose, along its heading, the search ranged; the paper keeps 0.5-1 m examples, a
filter left to training time). `replay` re-simulates every step from its stored state
with its stored key and reports how far the result lies from the next stored state (0 m,
or at most the revisit tolerance where the search merged the result into an existing
node): the check that a trace reproduces the search.

Keys: the instructor key of a terrain is ``fold_in(PRNGKey(seed), terrain_id)``
(`instructor_key`); the teleport uses ``fold_in(key, 0)`` and the r-th 1 m search
``fold_in(key, r + 1)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from emu_mjx.sim import RestState
from search.astar import Gen, Request, SearchConfig, SearchResult, astar, drive
from search.traces import Episode

__all__ = ["InstructorConfig", "Demonstration", "instruct", "run_instructor", "instructor_key", "fold_key", "replay",
           "footprint_mask"]


@dataclasses.dataclass(frozen=True)
class InstructorConfig:
    """Static settings of the instructor over a sequence.

    Attributes:
      search: the 1 m search's settings (goal_distance = the run length, 1 m).
      max_runs: most 1 m runs per sequence (a safety stop; 3.3 m + flat ends needs 5).
    """

    search: SearchConfig = SearchConfig()
    max_runs: int = 12

    def __post_init__(self):
        if not isinstance(self.search, SearchConfig):
            raise ValueError(f"InstructorConfig.search: expected a SearchConfig, got {type(self.search).__name__}")
        if not (isinstance(self.max_runs, int) and self.max_runs >= 1):
            raise ValueError(f"InstructorConfig.max_runs: expected an integer >= 1, got {self.max_runs!r}")

    def to_dict(self) -> dict:
        return {"search": self.search.to_dict(), "max_runs": self.max_runs}


@dataclasses.dataclass(frozen=True)
class Demonstration:
    """What the instructor did on one terrain; S steps over all 1 m runs.

    Attributes:
      status: "solved", or "failed:budget" / "failed:exhausted" (a 1 m search failed),
        "failed:runs" (max_runs spent).
      qpos (S, 11), qvel (S, 10): rest state before each step.
      pose (S, 3), next_pose (S, 3): x, y (m), yaw (rad) before and after each step.
      action (S,) int32, outcome (S,) int8, footprint (S,) m, run (S,) 1 m run number,
      goal_x (S,) m, key (S, 2) uint32 (the rollout key of each step).
      runs: the `SearchResult` of every 1 m search, failed one included.
      start_pose: (3,) the settled start pose; end_pose: (3,) where the robot ended.
    """

    status: str
    qpos: np.ndarray
    qvel: np.ndarray
    pose: np.ndarray
    next_pose: np.ndarray
    action: np.ndarray
    outcome: np.ndarray
    footprint: np.ndarray
    run: np.ndarray
    goal_x: np.ndarray
    key: np.ndarray
    runs: tuple
    start_pose: np.ndarray
    end_pose: np.ndarray

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    @property
    def steps(self) -> int:
        return int(len(self.action))

    def stats(self) -> dict:
        """Summed search counters (expansions, rollouts, ...) and the run count."""
        tot: dict = {}
        for r in self.runs:
            for k, v in r.stats.to_dict().items():
                tot[k] = max(tot.get(k, 0.0), v) if k == "max_progress" else tot.get(k, 0) + v
        tot["runs"] = len(self.runs)
        tot["end_x"] = float(self.end_pose[0])
        return tot

    def to_episode(self, terrain_id: int, terrain_spec_json: str, terrain_seed: int, seed: int) -> Episode:
        return Episode(int(terrain_id), "autonomous", terrain_spec_json, int(terrain_seed), int(seed), self.status,
                       self.qpos, self.qvel, self.pose, self.next_pose, self.action, self.outcome, self.footprint,
                       self.run, self.goal_x, self.key, self.stats())


def fold_key(key, data: int) -> np.ndarray:
    """(2,) uint32 ``jax.random.fold_in(key, data)`` of a raw (2,) uint32 key."""
    import jax

    return np.asarray(jax.random.fold_in(np.asarray(key, np.uint32), int(data)), np.uint32)


def instructor_key(seed: int, terrain_id: int) -> np.ndarray:
    """(2,) uint32 key of the instructor on terrain ``terrain_id`` for a run seeded ``seed``."""
    import jax

    return fold_key(np.asarray(jax.random.PRNGKey(int(seed)), np.uint32), int(terrain_id))


def instruct(terrain_index: int, terrain, key, config: InstructorConfig = InstructorConfig()) -> Gen:
    """Generator of the instructor over one terrain (see the module docstring).

    Args:
      terrain_index: the terrain's index in the backend.
      terrain: the built `emu_mjx.terrain.Terrain` (start pose, corridor, extent).
      key: (2,) uint32 raw instructor key.
    Yields `Request`s, receives `StepResult`s; returns a `Demonstration`.
    """
    key = np.asarray(key, np.uint32)
    tele = yield Request("teleport", np.array([int(terrain_index)], np.int64), fold_key(key, 0)[None],
                         poses=np.array([terrain.start], np.float64))
    state = tele.state
    start_pose = np.asarray(tele.pose[0], np.float64)
    pose = start_pose
    x0, x1, _, _ = terrain.extent
    x_end = float(terrain.corridor.x_end)
    runs: list[SearchResult] = []
    status = "solved"
    while pose[0] < x_end:
        if len(runs) >= config.max_runs:
            status = "failed:runs"
            break
        goal = min(float(pose[0]) + config.search.goal_distance, x_end)
        res = yield from astar(terrain_index, state, goal, fold_key(key, len(runs) + 1), config.search, (x0, x1))
        runs.append(res)
        if not res.found:
            status = f"failed:{res.status}"
            break
        state = RestState(res.qpos[-1:], res.qvel[-1:])
        pose = res.poses[-1]
    return _demonstration(status, runs, start_pose, pose)


def _demonstration(status: str, runs, start_pose, end_pose) -> Demonstration:
    ok = [r for r in runs if r.found and len(r.actions)]
    cat = lambda f, shape, dtype: (np.concatenate([f(r) for r in ok]).astype(dtype) if ok  # noqa: E731
                                   else np.zeros(shape, dtype))
    return Demonstration(
        status=status,
        qpos=cat(lambda r: r.qpos[:-1], (0, 11), np.float64),
        qvel=cat(lambda r: r.qvel[:-1], (0, 10), np.float64),
        pose=cat(lambda r: r.poses[:-1], (0, 3), np.float64),
        next_pose=cat(lambda r: r.poses[1:], (0, 3), np.float64),
        action=cat(lambda r: r.actions, (0,), np.int32),
        outcome=cat(lambda r: r.outcomes, (0,), np.int8),
        footprint=cat(lambda r: r.footprint, (0,), np.float64),
        run=np.concatenate([np.full(len(r.actions), i, np.int16) for i, r in enumerate(runs)
                            if r.found and len(r.actions)]) if ok else np.zeros(0, np.int16),
        goal_x=cat(lambda r: np.full(len(r.actions), r.goal_x), (0,), np.float64),
        key=cat(lambda r: r.keys, (0, 2), np.uint32),
        runs=tuple(runs),
        start_pose=np.asarray(start_pose, np.float64),
        end_pose=np.asarray(end_pose, np.float64),
    )


def run_instructor(backend, terrain_index: int, terrain, key,
                   config: InstructorConfig = InstructorConfig()) -> Demonstration:
    """The instructor over one terrain on `backend` (one generator driven alone)."""
    return drive(backend, [instruct(terrain_index, terrain, key, config)])[0]


def replay(backend, terrain_index: int, demo: Demonstration) -> np.ndarray:
    """Re-simulate every step of a demonstration from its stored rest state and key.

    Returns (S,) m: distance (x, y) between each re-simulated result and the step's
    stored next pose; 0 unless the search merged that result into an existing node
    (then at most its position tolerance).
    """
    S = demo.steps
    if S == 0:
        return np.zeros(0)
    res = backend.run_actions(np.full(S, int(terrain_index), np.int64), RestState(demo.qpos, demo.qvel),
                              demo.action.astype(np.int32), demo.key, demo.goal_x)
    return np.hypot(res.pose[:, 0] - demo.next_pose[:, 0], res.pose[:, 1] - demo.next_pose[:, 1])


def footprint_mask(footprint, low: float = 0.5, high: float = 1.0) -> np.ndarray:
    """(S,) bool: the paper's training-example filter (footprint in [low, high] m)."""
    f = np.asarray(footprint, np.float64)
    return (f >= low) & (f <= high) & ~np.isnan(f)

