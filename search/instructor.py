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

The result is a `search.traces.Episode` (instructor "autonomous"): the steps above, the
searches' summed counters in ``stats`` and, in memory only, every 1 m search's
`SearchResult` in ``runs``. `AutonomousInstructor` is the instructor behind the
`search.instructors.Instructor` protocol (registered as "autonomous").

Keys: the instructor key of a terrain is ``fold_in(PRNGKey(seed), terrain_id)``
(`instructor_key`); the teleport uses ``fold_in(key, 0)`` and the r-th 1 m search
``fold_in(key, r + 1)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from emu_mjx.sim import RestState
from emu_mjx.terrain import build_terrain
from search.astar import Gen, Request, SearchConfig, SearchResult, astar
from search.instructors import register_instructor
from search.multiplexer import drive
from search.traces import Episode

__all__ = ["InstructorConfig", "AutonomousInstructor", "instruct", "run_instructor", "instructor_key", "fold_key",
           "replay", "footprint_mask"]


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


def fold_key(key, data: int) -> np.ndarray:
    """(2,) uint32 ``jax.random.fold_in(key, data)`` of a raw (2,) uint32 key."""
    import jax

    return np.asarray(jax.random.fold_in(np.asarray(key, np.uint32), int(data)), np.uint32)


def instructor_key(seed: int, terrain_id: int) -> np.ndarray:
    """(2,) uint32 key of the instructor on terrain ``terrain_id`` for a run seeded ``seed``."""
    import jax

    return fold_key(np.asarray(jax.random.PRNGKey(int(seed)), np.uint32), int(terrain_id))


def instruct(terrain_index: int, terrain, key, config: InstructorConfig = InstructorConfig(), *,
             terrain_id: int | None = None, seed: int = 0) -> Gen:
    """Generator of the instructor over one terrain (see the module docstring).

    Args:
      terrain_index: the terrain's index in the backend.
      terrain: the built `emu_mjx.terrain.Terrain` (start pose, corridor, extent, spec).
      key: (2,) uint32 raw instructor key.
      terrain_id, seed: what the episode records as the terrain's number (None: its
        index) and the instructor's seed (``key`` is ``instructor_key(seed, terrain_id)``
        in a batch run).
    Yields `Request`s, receives `StepResult`s; returns the `Episode` (instructor
    "autonomous", its 1 m searches in ``runs``).
    """
    key = np.asarray(key, np.uint32)
    tele = yield Request("teleport", np.array([int(terrain_index)], np.int64), fold_key(key, 0)[None],
                         poses=np.array([terrain.start], np.float64))
    state = tele.state
    pose = np.asarray(tele.pose[0], np.float64)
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
    tid = int(terrain_index if terrain_id is None else terrain_id)
    return _episode(status, runs, pose, tid, terrain.spec, int(seed))


def _search_stats(runs, end_pose) -> dict:
    """An autonomous episode's ``stats``: the 1 m searches' counters summed (expansions,
    rollouts, ...; ``max_progress`` their maximum), ``runs`` their number and ``end_x``
    (m) where the robot ended."""
    tot: dict = {}
    for r in runs:
        for k, v in r.stats.to_dict().items():
            tot[k] = max(tot.get(k, 0.0), v) if k == "max_progress" else tot.get(k, 0) + v
    tot["runs"] = len(runs)
    tot["end_x"] = float(np.asarray(end_pose, np.float64)[0])
    return tot


def _episode(status: str, runs, end_pose, terrain_id: int, spec, seed: int) -> Episode:
    ok = [r for r in runs if r.found and len(r.actions)]
    cat = lambda f, shape, dtype: (np.concatenate([f(r) for r in ok]).astype(dtype) if ok  # noqa: E731
                                   else np.zeros(shape, dtype))
    return Episode(
        terrain_id=terrain_id, instructor=AutonomousInstructor.name, terrain_spec=spec.to_json(),
        terrain_seed=int(spec.seed), seed=seed, status=status,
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
        stats=_search_stats(runs, end_pose),
        runs=tuple(runs),
    )


def run_instructor(backend, terrain_index: int, terrain, key, config: InstructorConfig = InstructorConfig(), *,
                   terrain_id: int | None = None, seed: int = 0) -> Episode:
    """The instructor over one terrain on `backend` (one generator driven alone)."""
    return drive(backend, [instruct(terrain_index, terrain, key, config, terrain_id=terrain_id, seed=seed)])[0]


@dataclasses.dataclass(frozen=True)
class AutonomousInstructor:
    """The autonomous instructor as a `search.instructors.Instructor` (registered as
    "autonomous"): `run_instructor` on a backend of its own (``backend``, an
    `emu_mjx.make_backend` name) over the one terrain, keyed ``instructor_key(seed,
    terrain_id)`` as in a batch run, so its episode is the one `emu instruct` records."""

    config: InstructorConfig = InstructorConfig()
    backend: str = "native"
    name = "autonomous"  # a class attribute: every episode it records says "autonomous"

    def demonstrate(self, spec, *, terrain_id: int = 0, seed: int = 0) -> Episode:
        import emu_mjx

        terrain = build_terrain(spec)
        backend = emu_mjx.make_backend(self.backend, [terrain])
        return run_instructor(backend, 0, terrain, instructor_key(seed, terrain_id), self.config,
                              terrain_id=terrain_id, seed=seed)


register_instructor(AutonomousInstructor())


def replay(backend, terrain_index: int, demo: Episode) -> np.ndarray:
    """Re-simulate every step of an episode from its stored rest state and key.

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

