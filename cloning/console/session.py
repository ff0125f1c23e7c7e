"""One console run: what a run is, its rules, and how it is recorded (paper II-B, III).

A `Session` is one browser tab's run on its own terrain with its own native MuJoCo
backend (one batch of one run per step). It holds the state machine of a run
(``incomplete`` -> ``solved`` | ``failed:<why>``), the robustness rules a request must
pass (the next ``seq`` only, one action at a time, nothing after the end) and the Human
Expert rule; the HTTP side (`cloning.console.server`) only routes requests to it.
Refusals are `ApiError` (an HTTP status, a short code, a message for people).

Recording (the shared trace format, `search.traces`, instructor "human"): the run is
written after every step to ``<out>/partial/`` with status "incomplete" (atomic
temp-name + rename, so a closed browser or killed server leaves a valid partial file). A
run never stepped writes nothing (`Session.written` stays False): a reloaded or closed
tab leaves no 0-step recording, and the console gives its terrain to the next new run.
When the run ends the final file is written to

* ``<out>/train/``      solved runs (recovered mistakes included): training data;
* ``<out>/failed/``     flipped, left the corridor, declared stuck, step budget spent:
                        kept apart and left out of training by default (paper II-B);
* ``<out>/evaluation/`` every finished run of ``--evaluation`` mode, solved or not
                        (the Human Expert baseline of the evaluation harness);

and then the partial file is removed (a crash between the two leaves both; readers
prefer the final file). File names: ``s<seed>_t<terrain_id>_<session>.parquet``.

Human evaluation mode (paper III): the expert may not reverse for more than 2
consecutive control cycles nor try random actions to free the robot; if that would be
needed, the robot is deemed stuck. The console *refuses* a 3rd consecutive reversing
action (backward_left / backward / backward_right) with a 422 and a message, records a
"reverse_limit" rule event in the trace, and leaves the choice to the person: another
action, or "Declare stuck" (ends the run as failed:stuck). Random actions cannot be told
apart from deliberate ones automatically; every action that did not move the robot is
recorded as a "no_motion" event so that an evaluator can audit the run.

Randomness: the session key is ``fold_in(PRNGKey(seed), terrain_id)`` (the instructor
key, `search.instructor.instructor_key`); the teleport uses ``fold_in(key, 0)`` and step i
``fold_in(key, i + 1)`` (stored per step in the trace). Sensor noise for the frame shown
before step i comes from ``numpy.random.default_rng([seed, terrain_id, i])``.

As an instructor (`HumanInstructor`, registered as "human" in `search.instructors` when
this module is imported): one `Session` on the terrain, recorded as above, whose actions
come from a ``choose`` function given each frame the page would show (a person behind a
user interface of their own, or a script in tests) instead of the page's key presses.
The registered instance has no ``choose``: its `demonstrate` raises, as only a person
can supply one; register one that has with ``register_instructor(HumanInstructor(choose),
replace=True)``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import secrets
import threading
import time
from typing import Callable

import numpy as np

from cloning.console.imaging import range_png, reflectance_png
from emu_mjx.robot import ACTION_NAMES
from emu_mjx.scene import quat_to_matrix
from emu_mjx.sensors import SensorParams, sense_numpy, wrap_angle
from emu_mjx.sim import Outcome, RestState, poses_from_qpos
from emu_mjx.stepfields import random_sequence_specs
from emu_mjx.terrain import build_terrain
from emu_mjx.terrain_specs import MAX_SEQUENCES, TerrainSpec
from search.instructor import fold_key, instructor_key
from search.instructors import register_instructor

__all__ = [
    "ConsoleConfig",
    "ApiError",
    "Session",
    "HumanInstructor",
    "FOLDERS",
    "REVERSING",
    "session_key",
    "poses_from_state",
    "first_free_terrain",
]

FOLDERS = ("train", "failed", "evaluation", "partial")
REVERSING = tuple(i for i, n in enumerate(ACTION_NAMES) if n.startswith("backward"))
_FAILURES = {Outcome.FLIPPED: "failed:flipped", Outcome.LEFT_CORRIDOR: "failed:left_corridor"}


@dataclasses.dataclass(frozen=True)
class ConsoleConfig:
    """Settings of one console server.

    Attributes:
      out: output folder (train/, failed/, evaluation/, partial/ below it).
      seed: terrain and run seed; terrain k of a session is
        ``random_sequence_specs(k + 1, seed)[k]`` (seed 1 = training terrains,
        seed 2 = held-out evaluation terrains, as in emu_mjx.terrain).
      evaluation: Human Expert evaluation mode (reversing rule, evaluation/ folder).
      max_reverse: most consecutive reversing actions allowed in evaluation mode.
      max_steps: action budget of one run (failed:steps past it).
      max_sessions: live sessions kept in memory. To make room for a new one, sessions
        whose run ended, then sessions idle for idle_s, are dropped (least recently used
        first; their partial files stay); a session whose action is running never is. If
        none can be dropped the new session is refused.
      idle_s: s without a request (with the session's token) after which a session may
        be dropped to make room.
      grid_resolution: m, cell of the height grid the range imager is simulated on.
      sensor: the sensor model.
      spec_for: terrain_id -> TerrainSpec, overriding the random sequences (tests,
        practice on flat ground); None = the paper's random stepfield sequences.
    """

    out: str = "out/console"
    seed: int = 1
    evaluation: bool = False
    max_reverse: int = 2
    max_steps: int = 400
    max_sessions: int = 64
    idle_s: float = 900.0
    grid_resolution: float = 0.01
    sensor: SensorParams = SensorParams()
    spec_for: Callable[[int], TerrainSpec] | None = None

    def __post_init__(self):
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"ConsoleConfig.seed: expected an integer >= 0, got {self.seed!r}")
        for name in ("max_reverse", "max_steps", "max_sessions"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"ConsoleConfig.{name}: expected an integer >= 1, got {v!r}")
        if not (isinstance(self.idle_s, (int, float)) and not isinstance(self.idle_s, bool)
                and math.isfinite(self.idle_s) and self.idle_s >= 0):
            raise ValueError(f"ConsoleConfig.idle_s: expected a finite number of seconds >= 0, got {self.idle_s!r}")

    @property
    def mode(self) -> str:
        return "evaluation" if self.evaluation else "demonstration"

    def spec(self, terrain_id: int) -> TerrainSpec:
        """The TerrainSpec of terrain number terrain_id."""
        if self.spec_for is not None:
            return self.spec_for(terrain_id)
        return random_sequence_specs(terrain_id + 1, self.seed)[terrain_id]


class ApiError(Exception):
    """A refused request: HTTP status, a short machine code and a message for people."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


def session_key(seed: int, terrain_id: int) -> np.ndarray:
    """(2,) uint32 raw key of the run on terrain terrain_id under seed (the instructor key,
    `search.instructor.instructor_key`)."""
    return instructor_key(seed, terrain_id)


def first_free_terrain(config: ConsoleConfig) -> int:
    """One past the highest terrain number already recorded under config.seed in config.out.

    Only names of this console's recordings count (``s<seed>_t<id>_<session>.parquet``)
    with an id below `emu_mjx.terrain_specs.MAX_SEQUENCES`; a stray file past it (say
    ``partial/s1_t00999999_x.parquet``, which once made every new run fail with a 500) is
    skipped with one line on stderr."""
    import sys

    pat = re.compile(rf"^s{config.seed}_t(\d+)_[A-Za-z0-9_-]+\.parquet$")
    ids = []
    for d in FOLDERS:
        for f in sorted(os.listdir(os.path.join(config.out, d))):
            m = pat.match(f)
            if m and int(m.group(1)) + 1 >= MAX_SEQUENCES:
                print(f"emu console: skipping {os.path.join(d, f)}: terrain number {int(m.group(1))} is past the "
                      f"{MAX_SEQUENCES} random sequences a console draws", file=sys.stderr, flush=True)
            elif m:
                ids.append(int(m.group(1)))
    return max(ids) + 1 if ids else 0


class Session:
    """One browser tab's run: its own terrain, simulator, frames and trace.

    Thread safety: `step` and `finish` take the session's lock without waiting (a
    second request while one runs is refused as busy).

    token: the unguessable secret (`secrets.token_urlsafe`, 32 characters) every request on
    the session must carry (checked by `cloning.console.server`); touched: time.monotonic()
    of the last request that carried it; written: whether the run has a file yet (its
    first step, rule event or end writes one; `path` is where it is or will be).
    """

    def __init__(self, sid: str, terrain_id: int, config: ConsoleConfig):
        from emu_mjx import make_backend

        self.sid, self.terrain_id, self.config = sid, int(terrain_id), config
        self.token = secrets.token_urlsafe(24)
        self.spec = config.spec(self.terrain_id)
        self.terrain = build_terrain(self.spec)
        self.backend = make_backend("native", [self.terrain], nthread=1)
        self.heights, self.origin = self.terrain.height_grid(config.grid_resolution)
        c = self.terrain.corridor
        self.goal = np.array([c.y_min, c.y_max, 0.0])
        self.goal_x = float(c.x_end)
        self.key = session_key(config.seed, self.terrain_id)
        self.lock = threading.Lock()
        self.steps: list[dict] = []
        self.events: list[dict] = []
        self.status = "incomplete"
        self.last: dict | None = None
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self.touched = time.monotonic()
        res = self.backend.teleport(np.zeros(1, np.int64), np.array([self.terrain.start]), fold_key(self.key, 0)[None])
        self.state = res.state
        self.frame = self._sense()
        self.written = False  # nothing on disk until the run has a step, a rule event or an end
        self.path = os.path.join(config.out, self.folder(), self.file_name())

    # ---- sensing and payloads -------------------------------------------------------

    def _sense(self):
        """The noisy frame the controller (and the person) gets at the current state."""
        q = np.asarray(self.state.qpos[0], np.float64)
        rng = np.random.default_rng([self.config.seed, self.terrain_id, len(self.steps)])
        return sense_numpy(rng, self.heights, self.config.grid_resolution, self.origin, q[:3],
                           quat_to_matrix(np.asarray(q[3:7], np.float64), np), self.goal, self.config.sensor)

    @property
    def seq(self) -> int:
        """The sequence number the next step request must carry."""
        return len(self.steps)

    @property
    def done(self) -> bool:
        return self.status != "incomplete"

    @property
    def in_use(self) -> bool:
        """Whether an action (or finish) is running now."""
        return self.lock.locked()

    def touch(self) -> None:
        self.touched = time.monotonic()

    def idle_for(self, now: float) -> float:
        """s since the last request on this session (now: time.monotonic())."""
        return now - self.touched

    def reversing(self) -> int:
        """How many of the latest actions were reversing actions, back to back."""
        n = 0
        for s in reversed(self.steps):
            if s["action"] not in REVERSING:
                break
            n += 1
        return n

    def payload(self) -> dict:
        """What the page shows: the frame (images, attitude, tracked pose, goal) and run state."""
        f = self.frame
        return {
            "session": self.sid, "seq": self.seq, "step": self.seq, "terrain_id": self.terrain_id,
            "mode": self.config.mode, "status": self.status, "done": self.done, "file": self.path,
            "reversing": self.reversing(), "max_reverse": self.config.max_reverse, "last": self.last,
            "frame": {
                "range_png": range_png(f.range),
                "reflectance_png": reflectance_png(f.reflectance),
                "attitude": [float(v) for v in f.attitude],
                "pose": [float(v) for v in f.pose],
                "goal": [float(v) for v in f.goal],
            },
        }

    # ---- actions --------------------------------------------------------------------

    def _check_seq(self, seq) -> None:
        if self.done:
            raise ApiError(410, "finished", f"session {self.sid}: the run has ended ({self.status}); start a new run")
        if seq != self.seq:
            what = "replayed or stale" if isinstance(seq, int) and seq < self.seq else "out of order"
            raise ApiError(409, "seq", f"session {self.sid}: step request seq {seq} is {what}; "
                                       f"the next step is seq {self.seq}")

    def _acquire(self) -> None:
        if not self.lock.acquire(blocking=False):
            raise ApiError(409, "busy", f"session {self.sid}: an action is still running; wait for its frame")
        self.touched = time.monotonic()

    def step(self, seq: int, action: int) -> dict:
        """Run one atomic action (refusing stale seq, busy sessions and rule breaks)."""
        self._acquire()
        try:
            self._check_seq(seq)
            self._check_rule(action)
            self._run(action)
            return self.payload()
        finally:
            self.lock.release()

    def _check_rule(self, action: int) -> None:
        """Evaluation mode: refuse a reversing action past max_reverse in a row."""
        n = self.reversing()
        if not (self.config.evaluation and action in REVERSING and n >= self.config.max_reverse):
            return
        self.events.append({"rule": "reverse_limit", "step": self.seq, "action": ACTION_NAMES[action],
                            "consecutive": n, "time": time.time()})
        self._flush()
        raise ApiError(422, "rule", f"Human Expert rule: no reversing for more than {self.config.max_reverse} "
                                    f"control cycles; {ACTION_NAMES[action]} refused. Choose another action, "
                                    "or press 'Declare stuck' if the robot cannot go on without it.")

    def _run(self, action: int) -> None:
        key = fold_key(self.key, self.seq + 1)
        q0 = np.asarray(self.state.qpos[0], np.float64)
        v0 = np.asarray(self.state.qvel[0], np.float64)
        before = self.frame.pose
        res = self.backend.run_actions(np.zeros(1, np.int64), self.state, np.array([action]), key[None],
                                       goal_x=np.array([self.goal_x]))
        outcome = Outcome(int(res.outcome[0]))
        self.steps.append({"qpos": q0, "qvel": v0, "pose": np.asarray(poses_from_qpos(q0)[0]), "action": action,
                           "outcome": int(outcome), "next_pose": np.asarray(res.pose[0], np.float64), "key": key})
        self.state = RestState(np.asarray(res.state.qpos), np.asarray(res.state.qvel))
        self.frame = self._sense()
        moved = np.asarray(self.frame.pose, np.float64) - np.asarray(before, np.float64)
        turned = float(np.degrees(wrap_angle(moved[2])))
        self.last = {"action": ACTION_NAMES[action], "outcome": outcome.name.lower(),
                     "moved_m": round(float(np.hypot(moved[0], moved[1])), 3), "turned_deg": round(turned, 1)}
        if outcome == Outcome.STUCK:
            self.events.append({"rule": "no_motion", "step": self.seq - 1, "action": ACTION_NAMES[action],
                                "time": time.time()})
        if outcome == Outcome.GOAL:
            self.status = "solved"
        elif outcome in _FAILURES:
            self.status = _FAILURES[outcome]
        elif self.seq >= self.config.max_steps:
            self.status = "failed:steps"
        if self.done:
            self._finalise()
        else:
            self._flush()

    def finish(self, seq: int, reason: str) -> dict:
        """End the run at the person's request ("stuck": the robot is deemed stuck)."""
        self._acquire()
        try:
            self._check_seq(seq)
            if reason != "stuck":
                raise ApiError(400, "reason", f"finish: reason expected 'stuck', got {reason!r}")
            self.events.append({"rule": "declared_stuck", "step": self.seq, "time": time.time()})
            self.status = "failed:stuck"
            self.last = {"action": None, "outcome": "declared stuck", "moved_m": 0.0, "turned_deg": 0.0}
            self._finalise()
            return self.payload()
        finally:
            self.lock.release()

    # ---- recording ------------------------------------------------------------------

    def file_name(self) -> str:
        return f"s{self.config.seed}_t{self.terrain_id:05d}_{self.sid}.parquet"

    def folder(self) -> str:
        """Where the run's file belongs now (see the module docstring)."""
        if not self.done:
            return "partial"
        if self.config.evaluation:
            return "evaluation"
        return "train" if self.status == "solved" else "failed"

    def episode(self):
        """The run so far as a `search.traces.Episode` (instructor "human")."""
        from search.traces import Episode

        S = len(self.steps)

        def stack(name, shape, dtype=np.float64):
            return np.array([s[name] for s in self.steps], dtype).reshape((S,) + shape)

        stats = {"mode": self.config.mode, "complete": self.done, "session": self.sid, "started": self.started,
                 "rule_events": self.events, "no_motion_steps": sum(e["rule"] == "no_motion" for e in self.events),
                 "max_reverse": self.config.max_reverse if self.config.evaluation else None,
                 "end_pose": [float(v) for v in poses_from_state(self.state)],
                 "sensor_noise": "numpy.random.default_rng([seed, terrain_id, step])"}
        return Episode(self.terrain_id, "human", self.spec.to_json(), int(self.spec.seed), int(self.config.seed),
                       self.status, stack("qpos", (11,)), stack("qvel", (10,)), stack("pose", (3,)),
                       stack("next_pose", (3,)), stack("action", (), np.int64), stack("outcome", (), np.int64),
                       np.full(S, np.nan), np.zeros(S, np.int64), np.full(S, self.goal_x), stack("key", (2,), np.uint32),
                       stats)

    def _flush(self) -> str:
        """Write the run to its current folder (atomic); returns the path."""
        from search.traces import write_traces

        path = os.path.join(self.config.out, self.folder(), self.file_name())
        extra = {"source": "emu console", "mode": self.config.mode, "complete": self.done, "session": self.sid}
        write_traces(path, [self.episode()], extra)
        self.written = True
        return path

    def _finalise(self) -> None:
        """Write the final file, then remove the partial one."""
        partial = os.path.join(self.config.out, "partial", self.file_name())
        self.path = self._flush()
        if os.path.exists(partial):
            os.remove(partial)


def poses_from_state(state: RestState) -> np.ndarray:
    """(3,) x, y, yaw of a one-run rest state."""
    return np.asarray(poses_from_qpos(np.asarray(state.qpos[0], np.float64))[0])


@dataclasses.dataclass(frozen=True)
class HumanInstructor:
    """A person at the console as a `search.instructors.Instructor` (registered as "human";
    module docstring): one `Session` on the terrain, driven by ``choose`` through the
    session's own `Session.step` and `Session.finish`, so its episode (instructor "human")
    and files are a console run's.

    Attributes:
      choose: ``choose(frame) -> action`` given the frame the page shows before each step
        (`emu_mjx.sensors.Frame`: range and reflectance images, attitude (3,) rad, tracked
        pose (3,) x m, y m, yaw rad, goal (3,)); the action is an index 0..7
        (`emu_mjx.robot.ACTION_NAMES`), or None to quit, which ends the run as the page's
        "Declare stuck" does (failed:stuck). None (the registered instance): `demonstrate`
        raises a ValueError, a person must supply it.
      config: the console's settings (the recording folder ``out``, ``max_steps``, the
        evaluation rule, the sensor); the terrain and the seed are the episode's. In
        evaluation mode a refused reversing action raises the session's `ApiError` (422).
    """

    choose: Callable | None = None
    config: ConsoleConfig = ConsoleConfig()
    name = "human"  # a class attribute: every episode it records says "human"

    def demonstrate(self, spec, *, terrain_id: int = 0, seed: int = 0):
        """One run (`search.traces.Episode`, instructor "human") on the terrain of ``spec``,
        recorded under ``config.out`` as the console records it."""
        if self.choose is None:
            raise ValueError("HumanInstructor: no choose: the human instructor's actions come from a person; "
                             "pass choose(frame) -> action 0..7 or None, e.g. register_instructor("
                             "HumanInstructor(choose), replace=True), or record runs with `emu console`")
        cfg = dataclasses.replace(self.config, seed=int(seed), spec_for=lambda _terrain_id: spec)
        run = Session(secrets.token_hex(6), terrain_id, cfg)
        while not run.done:
            action = self.choose(run.frame)
            if action is None:
                run.finish(run.seq, "stuck")
            elif isinstance(action, (int, np.integer)) and not isinstance(action, bool) \
                    and 0 <= action < len(ACTION_NAMES):
                run.step(run.seq, int(action))
            else:
                raise ValueError(f"HumanInstructor.choose: expected an action index 0..{len(ACTION_NAMES) - 1} "
                                 f"(emu_mjx.robot.ACTION_NAMES) or None, got {action!r}")
        return run.episode()


register_instructor(HumanInstructor())
