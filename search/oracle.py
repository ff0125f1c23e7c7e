"""The A* instructor as an *oracle* controller: an upper bound, not a fair competitor.

Each control cycle, for every active robot, the oracle runs one budget-limited 1 m A*
search (`search.astar.astar`) from the robot's current *rest state* in the simulator
itself, batched over robots through one `search.multiplexer.Multiplexer`, and takes the first
action of the found path (it replans every step; the rest of the path is thrown away).

What it sees: the oracle reads the simulator's exact rest state (qpos, qvel) and
searches the true terrain with the true physics. Only the stochasticity differs: its
searches draw their own keys (frozen within one search, as the instructor's), while
the episode's rollouts use the harness's keys, so a plan can still fail by chance. This
is the paper's "A* based controller" (Section III), which there took over an hour per
step on a reconstructed world model; here it has the ground truth and a node budget, so
read it as an upper bound on what a terrain-aware planner could do, and as a check of
how much of the instructor survives being cut into single steps.

It fits the batched controller interface (`cloning.evaluate.controllers.Controller`: ``reset``,
``act``, ``needs_frames``) by duck typing; this module does not import `cloning`.
It needs from the observation, besides ``pose`` (B, 3) and ``step``:

* ``obs.states``: an `emu_mjx.sim.RestState` of all B robots (qpos (B, 11), qvel (B, 10)),
  the harness's current simulator states; required.
* ``obs.terrain_index`` (B,) if the observation has it, else the ``terrain_index``
  given to the constructor (the same array as passed to ``run_episodes``).

Robots whose pose is NaN (their episode has ended) are not searched.

Cost and fallback: a decision is a short *ladder* of searches (`OracleConfig.ladder`,
default 1 m with at most 150 node expansions, then 0.4 m with 50: at most 200 expansions
= 1600 rollouts per robot per decision). The searches are *weighted* A*: the heuristic's
best single-action progress is 0.15 m instead of the instructor's admissible 0.30 m
(weight 2), so a path may be up to twice as long as the shortest one but is found with
far fewer expansions on a stepfield (docs/instructor.md, "The A* oracle"); the oracle needs a good first action, not the shortest path. Where a 1 m search
still cannot finish within its budget, the nearer goal line gives a terrain-aware first
action. Only when every rung fails (budget spent or frontier empty) does the oracle take
``fallback_action`` (forward). All rungs of a decision share one key (one frozen world).

Keys: the search of robot ``i`` at control cycle ``t`` uses
``fold_in(fold_in(PRNGKey(seed), t), i)``, so the same seed gives the same decisions.

As an instructor (`OracleInstructor`, registered as "oracle" in `search.instructors`):
one robot on one terrain, driven by `control_episode`, the step loop of every
instructor that decides one action per control cycle (the map A* uses it too): the
teleport keyed ``fold_in(key, 0)`` and step i ``fold_in(key, i + 1)`` of the
instructor key ``fold_in(PRNGKey(seed), terrain_id)`` (the console's convention), each
step's rollout towards the corridor's far end; the episode ends "solved" at the goal,
"failed:flipped" / "failed:left_corridor", "failed:stuck" when the robot moved less than
`STUCK_DISTANCE` over `STUCK_WINDOW` steps (the evaluation harness's rule) or
"failed:steps" after ``max_steps``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from emu_mjx.sim import Outcome, RestState, StepResult
from emu_mjx.terrain import build_terrain
from search.astar import SearchConfig, SearchResult, astar
from search.instructor import fold_key, instructor_key
from search.instructors import register_instructor
from search.multiplexer import Multiplexer
from search.traces import Episode

__all__ = ["OracleConfig", "OracleState", "AStarOracle", "ChunkedBackend", "oracle_keys", "ladder_search", "first_actions",
           "OracleInstructor", "control_episode", "STUCK_WINDOW", "STUCK_DISTANCE"]

FORWARD = 1  # emu_mjx.robot.ATOMIC_ACTIONS index of "forward"
STUCK_WINDOW, STUCK_DISTANCE = 8, 0.05  # steps, m: `control_episode`'s no-progress rule (the harness's defaults)
_ENDS = {Outcome.GOAL: "solved", Outcome.FLIPPED: "failed:flipped", Outcome.LEFT_CORRIDOR: "failed:left_corridor"}


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """Static settings of the oracle.

    Attributes:
      search: the A* settings of every rung (tolerances, heuristic, batch_nodes);
        its goal_distance and max_expansions are replaced by each rung's.
      ladder: ((goal distance m, node budget), ...) tried in order until one search
        finds a path; goal lines are capped at the corridor's far end.
      fallback_action: action taken when a search fails (1 = forward).
      seed: seed of the oracle's search keys.
      chunk: None -> the multiplexer pads each backend call to a power of two (>= 8) on
        MJX; an int -> every backend call is split / padded to exactly ``chunk`` rollouts
        (one compiled MJX shape; pass the episode batch size in tests to reuse its
        compilation, or e.g. 4096 on a GPU).
    """

    search: SearchConfig = SearchConfig(best_progress=0.15, max_expansions=150, batch_nodes=16)
    ladder: tuple = ((1.0, 150), (0.4, 50))
    fallback_action: int = FORWARD
    seed: int = 0
    chunk: int | None = None

    def __post_init__(self):
        if not isinstance(self.search, SearchConfig):
            raise ValueError(f"OracleConfig.search: expected a SearchConfig, got {type(self.search).__name__}")
        if not (isinstance(self.fallback_action, int) and 0 <= self.fallback_action < 8):
            raise ValueError(f"OracleConfig.fallback_action: expected an action index 0..7, got {self.fallback_action!r}")
        ladder = tuple(tuple(r) for r in self.ladder)
        if not ladder or any(len(r) != 2 or not (r[0] > 0) or not (isinstance(r[1], int) and r[1] >= 1) for r in ladder):
            raise ValueError(f"OracleConfig.ladder: expected ((goal distance m > 0, node budget int >= 1), ...), "
                             f"got {self.ladder!r}")
        object.__setattr__(self, "ladder", ladder)
        if self.chunk is not None and not (isinstance(self.chunk, int) and self.chunk >= 1):
            raise ValueError(f"OracleConfig.chunk: expected None or an integer >= 1, got {self.chunk!r}")

    def to_dict(self) -> dict:
        return {"search": self.search.to_dict(), "ladder": [list(r) for r in self.ladder],
                "fallback_action": self.fallback_action, "seed": self.seed,
                "chunk": self.chunk}


@dataclasses.dataclass(frozen=True)
class OracleState:
    """Per-robot counters over an episode, (B,) int64 each: searches run, searches that
    failed (fallback taken), node expansions and rollouts simulated."""

    searches: np.ndarray
    fallbacks: np.ndarray
    expansions: np.ndarray
    rollouts: np.ndarray

    @staticmethod
    def zeros(batch: int) -> "OracleState":
        z = lambda: np.zeros(batch, np.int64)  # noqa: E731
        return OracleState(z(), z(), z(), z())

    def totals(self) -> dict:
        return {f.name: int(getattr(self, f.name).sum()) for f in dataclasses.fields(self)}


class ChunkedBackend:
    """Backend adapter: every `run_actions` / `teleport` call is split into calls of
    exactly ``chunk`` runs (the last padded by repeating its first run), so MJX compiles
    one shape. ``terrains`` and the other attributes are the wrapped backend's."""

    def __init__(self, backend, chunk: int):
        if not (isinstance(chunk, int) and chunk >= 1):
            raise ValueError(f"chunk: expected an integer >= 1, got {chunk!r}")
        self.backend, self.chunk = backend, chunk

    def __getattr__(self, name):
        return getattr(self.backend, name)

    def _chunks(self, B: int):
        for o in range(0, B, self.chunk):
            n = min(self.chunk, B - o)
            yield n, np.concatenate([np.arange(o, o + n), np.full(self.chunk - n, o, np.int64)])

    @staticmethod
    def _join(parts) -> StepResult:
        cat = lambda f: np.concatenate([f(p) for p in parts])  # noqa: E731
        return StepResult(RestState(cat(lambda p: p.state.qpos), cat(lambda p: p.state.qvel)),
                          cat(lambda p: p.pose), cat(lambda p: p.tilt), cat(lambda p: p.outcome),
                          cat(lambda p: p.at_rest), None)

    @staticmethod
    def _cut(r: StepResult, n: int) -> StepResult:
        return StepResult(RestState(np.asarray(r.state.qpos)[:n], np.asarray(r.state.qvel)[:n]),
                          np.asarray(r.pose)[:n], np.asarray(r.tilt)[:n], np.asarray(r.outcome)[:n],
                          np.asarray(r.at_rest)[:n], None)

    def run_actions(self, terrain_index, states: RestState, actions, keys, goal_x=None):
        k, a, keys = np.asarray(terrain_index), np.asarray(actions), np.asarray(keys)
        g = None if goal_x is None else np.asarray(goal_x)
        parts = [self._cut(self.backend.run_actions(k[i], states[i], a[i], keys[i], None if g is None else g[i]), n)
                 for n, i in self._chunks(len(k))]
        return self._join(parts)

    def teleport(self, terrain_index, poses, keys):
        k, p, keys = np.asarray(terrain_index), np.asarray(poses), np.asarray(keys)
        return self._join([self._cut(self.backend.teleport(k[i], p[i], keys[i]), n) for n, i in self._chunks(len(k))])


def oracle_keys(seed: int, step: int, robots: np.ndarray) -> np.ndarray:
    """(B, 2) uint32 search keys ``fold_in(fold_in(PRNGKey(seed), step), i)`` for robots (B,)."""
    import jax

    base = jax.random.fold_in(jax.random.PRNGKey(int(seed)), int(step))
    idx = np.asarray(robots, np.uint32)
    return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(idx), np.uint32).reshape(len(idx), 2)


def ladder_search(terrain_index: int, start: RestState, x: float, x_end: float, key, config: OracleConfig,
                  x_limits: tuple[float, float]):
    """Generator (see `search.astar`): the rungs of ``config.ladder`` from pose x (m) until
    one finds a path; returns (SearchResult of the last rung, rungs run, expansions in all)."""
    res, spent = None, 0
    for n, (dist, budget) in enumerate(config.ladder):
        cfg = dataclasses.replace(config.search, goal_distance=float(dist), max_expansions=int(budget))
        res = yield from astar(terrain_index, start, min(x + float(dist), x_end), key, cfg, x_limits)
        spent += res.stats.expansions
        if res.found and len(res.actions):
            return res, n + 1, spent
    return res, len(config.ladder), spent


def first_actions(results: list[SearchResult], fallback: int) -> tuple[np.ndarray, np.ndarray]:
    """(B,) int32 first action of each found path (fallback where none) and (B,) bool failed."""
    failed = np.array([not (r.found and len(r.actions)) for r in results], bool)
    acts = np.array([int(r.actions[0]) if not f else fallback for r, f in zip(results, failed)], np.int32)
    return acts, failed


@dataclasses.dataclass(frozen=True, eq=False)
class AStarOracle:
    """A* instructor as a batched controller (see the module docstring).

    Attributes:
      backend: the simulator the oracle searches in: the evaluation backend itself (same
        terrains, same indices). Not part of the oracle's identity (``compare=False``).
      terrain_index: (B,) terrain of each robot, used when the observation carries none.
      config: `OracleConfig`.
    """

    backend: object = dataclasses.field(repr=False, compare=False)
    terrain_index: np.ndarray | None = None
    config: OracleConfig = OracleConfig()
    name: str = "A* Oracle"
    needs_frames: bool = False

    def reset(self, batch: int) -> OracleState:
        if self.terrain_index is not None and len(np.asarray(self.terrain_index)) != batch:
            raise ValueError(f"AStarOracle.terrain_index: expected {batch} entries (one per robot), "
                             f"got {len(np.asarray(self.terrain_index))}")
        return OracleState.zeros(batch)

    def _terrains(self, obs, B: int) -> np.ndarray:
        k = getattr(obs, "terrain_index", None)
        if k is None:
            k = self.terrain_index
        if k is None:
            raise ValueError("AStarOracle: the observation has no terrain_index and none was given to the constructor")
        k = np.asarray(k, np.int64)
        if k.shape != (B,):
            raise ValueError(f"AStarOracle: terrain_index: expected shape ({B},), got {k.shape}")
        return k

    def act(self, state: OracleState, obs) -> tuple[np.ndarray, OracleState]:
        """Actions (B,) int32 for the B robots of ``obs``; ended robots (NaN pose) get the fallback."""
        pose = np.asarray(obs.pose, np.float64)
        B = len(pose)
        states = getattr(obs, "states", None)
        if states is None:
            raise ValueError("AStarOracle needs the simulator's rest states: the observation must carry "
                             "states=RestState(qpos (B, 11), qvel (B, 10))")
        if len(states) != B:
            raise ValueError(f"AStarOracle: obs.states: expected {B} rest states, got {len(states)}")
        k = self._terrains(obs, B)
        cfg = self.config
        actions = np.full(B, cfg.fallback_action, np.int32)
        active = np.flatnonzero(np.all(np.isfinite(pose), axis=1))
        if len(active) == 0:
            return actions, state
        tb = self.backend.terrains
        keys = oracle_keys(cfg.seed, int(getattr(obs, "step", 0)), active)
        backend = self.backend if cfg.chunk is None else ChunkedBackend(self.backend, cfg.chunk)
        mux = Multiplexer(backend, pad=False if cfg.chunk is not None else None)
        for j, i in enumerate(active):
            x0, x1, _, _ = tb.extent(int(k[i]))
            mux.add(j, ladder_search(int(k[i]), states[[int(i)]], float(pose[i, 0]), float(tb.x_end[k[i]]), keys[j],
                                     cfg, (x0, x1)))
        while len(mux):
            mux.step()
        done = [mux.finished[j] for j in range(len(active))]
        results = [d[0] for d in done]
        acts, failed = first_actions(results, cfg.fallback_action)
        actions[active] = acts
        if state is None:
            state = OracleState.zeros(B)
        add = lambda a, v: a + np.bincount(active, weights=v, minlength=B).astype(np.int64)  # noqa: E731
        state = OracleState(
            searches=add(state.searches, np.ones(len(active))),
            fallbacks=add(state.fallbacks, failed.astype(float)),
            expansions=add(state.expansions, np.array([d[2] for d in done], float)),
            rollouts=add(state.rollouts, 8 * np.array([d[2] for d in done], float)))
        return actions, state


def control_episode(name: str, act, backend, terrain, *, terrain_id: int, seed: int, max_steps: int,
                    stats=None) -> Episode:
    """One robot driven over terrain 0 of ``backend`` (the built ``terrain``), one action
    per step, recorded as an `Episode` of instructor ``name`` (module docstring).

    act: ``act(step, state, pose) -> action``: the rest state (`RestState` of one run) and
    pose (3,) x, y, yaw before the step. stats: None, or a function () -> dict of the
    instructor's counters, called at the end, kept in the episode's stats beside
    ``end_x`` (m). Steps record run 0, footprint NaN and the goal line ``x_end``.
    """
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps: expected an integer >= 1, got {max_steps!r}")
    key = instructor_key(seed, terrain_id)
    zero = np.zeros(1, np.int64)
    x_end = float(terrain.corridor.x_end)
    res = backend.teleport(zero, np.array([terrain.start], np.float64), fold_key(key, 0)[None])
    state, pose = RestState(np.asarray(res.state.qpos), np.asarray(res.state.qvel)), np.asarray(res.pose[0], np.float64)
    steps, status = [], "incomplete"
    while status == "incomplete":
        t = len(steps)
        a = int(act(t, state, pose))
        k = fold_key(key, t + 1)
        res = backend.run_actions(zero, state, np.array([a], np.int32), k[None], goal_x=np.array([x_end]))
        nxt = np.asarray(res.pose[0], np.float64)
        steps.append((state.qpos[0], state.qvel[0], pose, a, int(res.outcome[0]), nxt, k))
        state, pose = RestState(np.asarray(res.state.qpos), np.asarray(res.state.qvel)), nxt
        poses = [s[2] for s in steps] + [pose]
        if int(res.outcome[0]) in _ENDS:
            status = _ENDS[Outcome(int(res.outcome[0]))]
        elif len(steps) >= STUCK_WINDOW and np.hypot(*(poses[-1][:2] - poses[-1 - STUCK_WINDOW][:2])) < STUCK_DISTANCE:
            status = "failed:stuck"
        elif len(steps) >= max_steps:
            status = "failed:steps"
    col = lambda i, dtype, shape: np.array([s[i] for s in steps], dtype).reshape((len(steps),) + shape)  # noqa: E731
    S = len(steps)
    return Episode(int(terrain_id), name, terrain.spec.to_json(), int(terrain.spec.seed), int(seed), status,
                   col(0, np.float64, (11,)), col(1, np.float64, (10,)), col(2, np.float64, (3,)),
                   col(5, np.float64, (3,)), col(3, np.int32, ()), col(4, np.int8, ()), np.full(S, np.nan),
                   np.zeros(S, np.int16), np.full(S, x_end), col(6, np.uint32, (2,)),
                   {**(stats() if stats is not None else {}), "end_x": float(pose[0])})


@dataclasses.dataclass(frozen=True)
class OracleInstructor:
    """The A* oracle as a `search.instructors.Instructor` (registered as "oracle"): an
    `AStarOracle` on a backend of its own (``backend``, an `emu_mjx.make_backend` name) over
    the one terrain, its search keys seeded by the episode's ``seed``, stepped by
    `control_episode` for at most ``max_steps``; stats: its `OracleState` totals."""

    config: OracleConfig = OracleConfig()
    max_steps: int = 60
    backend: str = "native"
    name = "oracle"  # a class attribute: every episode it records says "oracle"

    def demonstrate(self, spec, *, terrain_id: int = 0, seed: int = 0) -> Episode:
        import types

        import emu_mjx

        terrain = build_terrain(spec)
        be = emu_mjx.make_backend(self.backend, [terrain])
        oracle = AStarOracle(be, np.zeros(1, np.int64), dataclasses.replace(self.config, seed=int(seed)))
        memo = {"state": oracle.reset(1)}

        def act(t, state, pose):
            obs = types.SimpleNamespace(pose=pose[None], states=state, step=t, terrain_index=np.zeros(1, np.int64))
            a, memo["state"] = oracle.act(memo["state"], obs)
            return a[0]

        return control_episode(self.name, act, be, terrain, terrain_id=terrain_id, seed=seed,
                               max_steps=self.max_steps, stats=lambda: memo["state"].totals())


register_instructor(OracleInstructor())
