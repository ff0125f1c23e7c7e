"""The human instructor console (paper II-B, Fig. 3A): a local web page to drive the robot.

A person drives the simulated robot over a stepfield sequence seeing only what the
controller has: the corridor's position relative to the robot (from the *tracked* pose),
false-colour range and reflectance images, an artificial horizon (pitch, roll) and the
last action's result. Each key press runs one atomic action in the native MuJoCo backend
(one batch of one run per step) and returns the new frame.

Server: stdlib ``ThreadingHTTPServer`` bound to 127.0.0.1 only (requests naming any other
Host are refused, against DNS rebinding). JSON API (errors are ``{"error", "code"}`` with
a 4xx status)::

    GET  /                         the page (static/, no build step, no CDN)
    GET  /api/info                 mode, seed, actions and their keys, output folders
    POST /api/session              a new run (one per browser tab) -> frame payload
    GET  /api/session/<id>         the run's current frame payload
    POST /api/session/<id>/step    {"seq": n, "action": 0..7 or a name} -> frame payload
    POST /api/session/<id>/finish  {"seq": n, "reason": "stuck"} -> frame payload

``seq`` is the step the client believes comes next (0 after the teleport); a request whose
seq is not the session's next step (replayed, out of order, from a stale tab) is refused
with 409 and changes nothing. A step while another runs in the same session is refused
(409 "busy"). Malformed JSON, unknown actions and bad fields get 400; unknown sessions 404;
steps after the run ended 410; a refused action under the evaluation rule 422.

Recording (the shared trace format, `search.traces`, instructor "human"): the run is
written after the teleport and after every step to ``<out>/partial/`` with status
"incomplete" (atomic temp-name + rename, so a closed browser or killed server leaves a
valid partial file). When the run ends the final file is written to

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

Randomness: the session key is ``fold_in(PRNGKey(seed), terrain_id)``; the teleport uses
``fold_in(key, 0)`` and step i ``fold_in(key, i + 1)`` (stored per step in the trace).
Sensor noise for the frame shown before step i comes from
``numpy.random.default_rng([seed, terrain_id, i])``.
"""

from __future__ import annotations

import base64
import dataclasses
import http.server
import json
import os
import re
import secrets
import struct
import threading
import time
import zlib
from collections import OrderedDict
from typing import Callable

import numpy as np

from emu_mjx.robot import ACTION_NAMES
from emu_mjx.scene import quat_to_matrix
from emu_mjx.sensors import SensorParams, sense_numpy, wrap_angle
from emu_mjx.sim import Outcome, RestState, poses_from_qpos
from emu_mjx.terrain import TerrainSpec, build_terrain, random_sequence_specs

__all__ = [
    "ConsoleConfig",
    "ConsoleServer",
    "ApiError",
    "Session",
    "KEYS",
    "REVERSING",
    "make_server",
    "png_bytes",
]

STATIC_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
FOLDERS = ("train", "failed", "evaluation", "partial")
# Keypad layout (7 8 9 / 4 6 / 1 2 3) and letters (q w e / a d / z x c), paper's order.
KEYS = {name: (digit, letter) for name, digit, letter in zip(ACTION_NAMES, "78946123", "qweadzxc")}
REVERSING = tuple(i for i, n in enumerate(ACTION_NAMES) if n.startswith("backward"))
MAX_BODY = 64 * 1024
RANGE_SHOWN = (0.3, 2.0)  # m, ends of the range false-colour scale
_STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}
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
      max_sessions: live sessions kept in memory (least recently used dropped; their
        partial files stay).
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
    max_sessions: int = 16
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


# --------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------


def png_bytes(rgb: np.ndarray) -> bytes:
    """Encode an (H, W, 3) uint8 image as PNG (stdlib zlib; no image library needed)."""
    rgb = np.ascontiguousarray(rgb, np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"png_bytes: expected an (H, W, 3) uint8 image, got shape {rgb.shape}")
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


_LUTS: dict[str, np.ndarray] = {}


def _lut(name: str) -> np.ndarray:
    """(256, 3) uint8 colour table of a matplotlib colormap (cached)."""
    if name not in _LUTS:
        import matplotlib

        _LUTS[name] = (matplotlib.colormaps[name](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    return _LUTS[name]


def false_colour(a, lo: float, hi: float, cmap: str, invalid=(0, 0, 0)) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 through cmap over [lo, hi]; NaN -> invalid colour."""
    a = np.asarray(a, np.float64)
    idx = np.clip(np.round((np.nan_to_num(a, nan=lo) - lo) / (hi - lo) * 255), 0, 255).astype(np.int64)
    rgb = _lut(cmap)[idx]
    rgb[~np.isfinite(a)] = invalid
    return rgb


def data_url(rgb: np.ndarray) -> str:
    """An image as a data: URL (PNG), so a frame is one JSON response."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(rgb)).decode("ascii")


def legend(cmap: str) -> str:
    """A 256 x 12 colour bar of cmap as a data: URL."""
    return data_url(np.repeat(_lut(cmap)[None], 12, axis=0))


# --------------------------------------------------------------------------------------
# One run
# --------------------------------------------------------------------------------------


def _fold(key, data: int) -> np.ndarray:
    import jax

    return np.asarray(jax.random.fold_in(np.asarray(key, np.uint32), int(data)), np.uint32)


def session_key(seed: int, terrain_id: int) -> np.ndarray:
    """(2,) uint32 raw key of the run on terrain terrain_id under seed."""
    import jax

    return _fold(np.asarray(jax.random.PRNGKey(int(seed)), np.uint32), int(terrain_id))


class Session:
    """One browser tab's run: its own terrain, simulator, frames and trace.

    Thread safety: `step` and `finish` take the session's lock without waiting (a
    second request while one runs is refused as busy).
    """

    def __init__(self, sid: str, terrain_id: int, config: ConsoleConfig):
        from emu_mjx import make_backend

        self.sid, self.terrain_id, self.config = sid, int(terrain_id), config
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
        res = self.backend.teleport(np.zeros(1, np.int64), np.array([self.terrain.start]), _fold(self.key, 0)[None])
        self.state = res.state
        self.frame = self._sense()
        self.path = self._flush()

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
                "range_png": data_url(false_colour(f.range, *RANGE_SHOWN, "turbo")),
                "reflectance_png": data_url(false_colour(f.reflectance, 0.0, 1.0, "magma")),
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
        key = _fold(self.key, self.seq + 1)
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


# --------------------------------------------------------------------------------------
# Sessions and requests
# --------------------------------------------------------------------------------------


class ConsoleServer:
    """The sessions of one console and the API behind the HTTP handler (no HTTP here)."""

    def __init__(self, config: ConsoleConfig):
        self.config = config
        self.sessions: OrderedDict[str, Session] = OrderedDict()
        self.lock = threading.Lock()
        for d in FOLDERS:
            os.makedirs(os.path.join(config.out, d), exist_ok=True)
        self.next_terrain = self._first_free_terrain()

    def _first_free_terrain(self) -> int:
        """One past the highest terrain number already recorded under this seed in out."""
        pat = re.compile(rf"^s{self.config.seed}_t(\d+)_")
        ids = [int(m.group(1)) for d in FOLDERS for f in os.listdir(os.path.join(self.config.out, d))
               if (m := pat.match(f))]
        return max(ids) + 1 if ids else 0

    def info(self) -> dict:
        return {"mode": self.config.mode, "seed": self.config.seed, "max_reverse": self.config.max_reverse,
                "actions": [{"index": i, "name": n, "keys": list(KEYS[n])} for i, n in enumerate(ACTION_NAMES)],
                "reversing": [ACTION_NAMES[i] for i in REVERSING],
                "range_scale_m": list(RANGE_SHOWN), "range_legend": legend("turbo"),
                "reflectance_legend": legend("magma"),
                "out": {d: os.path.join(self.config.out, d) for d in FOLDERS}}

    def create(self) -> Session:
        """A new run on the next unused terrain; drops the least recently used beyond the cap."""
        with self.lock:
            tid = self.next_terrain
            self.next_terrain += 1
            sid = secrets.token_hex(6)
        s = Session(sid, tid, self.config)
        with self.lock:
            self.sessions[sid] = s
            while len(self.sessions) > self.config.max_sessions:
                self.sessions.popitem(last=False)
        return s

    def get(self, sid: str) -> Session:
        with self.lock:
            s = self.sessions.get(sid)
            if s is None:
                raise ApiError(404, "session", f"unknown session {sid!r}: it never existed, the server restarted, "
                                               "or it was dropped; start a new run (a partial run stays in "
                                               f"{os.path.join(self.config.out, 'partial')})")
            self.sessions.move_to_end(sid)
            return s

    def handle(self, method: str, path: str, body: bytes | None) -> dict:
        """Route one API request; returns the JSON reply or raises ApiError."""
        parts = [p for p in path.split("?")[0].split("/") if p]
        if parts[:1] != ["api"]:
            raise ApiError(404, "path", f"no such API path {path!r}")
        if parts == ["api", "info"] and method == "GET":
            return self.info()
        if parts == ["api", "session"] and method == "POST":
            _json_object(body, allow_empty=True)
            return self.create().payload()
        if len(parts) == 3 and parts[1] == "session" and method == "GET":
            return self.get(parts[2]).payload()
        if len(parts) == 4 and parts[1] == "session" and method == "POST" and parts[3] in ("step", "finish"):
            s = self.get(parts[2])
            req = _json_object(body)
            seq = _seq(req)
            if parts[3] == "step":
                return s.step(seq, parse_action(req.get("action")))
            return s.finish(seq, req.get("reason"))
        raise ApiError(404 if method in ("GET", "POST") else 405, "path", f"no such API call: {method} {path}")


def _json_object(body: bytes | None, allow_empty: bool = False) -> dict:
    """The request body as a JSON object, or a 400 naming what is wrong."""
    if not body:
        if allow_empty:
            return {}
        raise ApiError(400, "json", "expected a JSON object body, got an empty body")
    try:
        req = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ApiError(400, "json", f"malformed JSON body: {e}") from None
    if not isinstance(req, dict):
        raise ApiError(400, "json", f"expected a JSON object body, got {type(req).__name__}")
    return req


def _seq(req: dict) -> int:
    seq = req.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise ApiError(400, "seq", f"field 'seq': expected the next step number (integer >= 0), got {seq!r}")
    return seq


def parse_action(a) -> int:
    """An action index 0..7 or name (emu_mjx.robot.ACTION_NAMES) -> index, else a 400."""
    if isinstance(a, str) and a in ACTION_NAMES:
        return ACTION_NAMES.index(a)
    if isinstance(a, int) and not isinstance(a, bool) and 0 <= a < len(ACTION_NAMES):
        return a
    raise ApiError(400, "action", f"field 'action': unknown action {a!r}; expected 0..{len(ACTION_NAMES) - 1} "
                                  f"or one of {list(ACTION_NAMES)}")


# --------------------------------------------------------------------------------------
# HTTP
# --------------------------------------------------------------------------------------


class _Handler(http.server.BaseHTTPRequestHandler):
    """Static page + JSON API; the ConsoleServer hangs on the HTTP server as .console."""

    server_version = "emu-console/1"
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt, *args):  # quiet unless asked
        if getattr(self.server, "verbose", False):
            super().log_message(fmt, *args)

    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, obj: dict) -> None:
        self._send(status, json.dumps(obj, allow_nan=False).encode(), "application/json")

    def _host_ok(self) -> bool:
        port = self.server.server_address[1]
        return self.headers.get("Host", "") in (f"127.0.0.1:{port}", f"localhost:{port}")

    def _body(self) -> bytes:
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            raise ApiError(400, "length", "bad Content-Length header") from None
        if n < 0 or n > MAX_BODY:
            self.close_connection = True  # the unread body must not be parsed as a request
            raise ApiError(413, "length", f"request body of {n} bytes; at most {MAX_BODY}")
        return self.rfile.read(n) if n else b""

    def _dispatch(self, method: str) -> None:
        try:
            body = self._body() if method == "POST" else None
            if not self._host_ok():
                raise ApiError(403, "host", "the console answers only requests for 127.0.0.1 or localhost")
            path = self.path.split("?")[0]
            if method == "GET" and not path.startswith("/api/"):
                return self._static(path)
            self._json(200, self.server.console.handle(method, self.path, body))
        except ApiError as e:
            self._json(e.status, {"error": e.message, "code": e.code})
        except Exception as e:  # a bug: say so, keep serving
            self._json(500, {"error": f"internal error: {type(e).__name__}: {e}", "code": "internal"})

    def _static(self, path: str) -> None:
        name = "index.html" if path in ("/", "/index.html") else path.removeprefix("/static/")
        files = set(os.listdir(STATIC_DIR))
        if name not in files or "/" in name:
            raise ApiError(404, "path", f"no such page {path!r}")
        with open(os.path.join(STATIC_DIR, name), "rb") as f:
            data = f.read()
        self._send(200, data, _STATIC_TYPES.get(os.path.splitext(name)[1], "application/octet-stream"))

    def do_GET(self):  # noqa: N802
        self._dispatch("GET")

    def do_POST(self):  # noqa: N802
        self._dispatch("POST")

    def do_PUT(self):  # noqa: N802
        self._json(405, {"error": "method not allowed; use GET or POST", "code": "method"})

    do_DELETE = do_PUT


def make_server(config: ConsoleConfig, port: int = 8765, verbose: bool = False) -> http.server.ThreadingHTTPServer:
    """A ThreadingHTTPServer on 127.0.0.1:port (0 = a free port) serving the console."""
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", int(port)), _Handler)
    srv.daemon_threads = True
    srv.console = ConsoleServer(config)
    srv.verbose = verbose
    return srv
