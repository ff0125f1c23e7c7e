"""The console's HTTP side: the local web server, its request checks and the JSON API.

The human instructor console (paper II-B, Fig. 3A) is a local web page on which a person
drives the simulated robot over a stepfield sequence seeing only what the controller
has: the corridor's position relative to the robot (from the *tracked* pose),
false-colour range and reflectance images, an artificial horizon (pitch, roll) and the
last action's result. Each key press runs one atomic action and returns the new frame.
A run, its rules and its recording are `cloning.console.session`; the pictures are
`cloning.console.imaging`; the page is static/ (no build step, no CDN).

Server: stdlib ``ThreadingHTTPServer`` bound to 127.0.0.1 only (requests naming any other
Host are refused, against DNS rebinding; bodies over 64 KiB get 413). JSON API (errors
are ``{"error", "code"}`` with a 4xx status)::

    GET  /                         the page (static/)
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
"""

from __future__ import annotations

import http.server
import json
import os
import secrets
import threading
from collections import OrderedDict

from cloning.console.imaging import RANGE_COLOURS, RANGE_SHOWN, REFLECTANCE_COLOURS, legend
from cloning.console.session import FOLDERS, REVERSING, ApiError, ConsoleConfig, Session, first_free_terrain
from emu_mjx.robot import ACTION_NAMES

__all__ = ["ConsoleServer", "KEYS", "MAX_BODY", "make_server", "parse_action"]

STATIC_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
# Keypad layout (7 8 9 / 4 6 / 1 2 3) and letters (q w e / a d / z x c), paper's order.
KEYS = {name: (digit, letter) for name, digit, letter in zip(ACTION_NAMES, "78946123", "qweadzxc")}
MAX_BODY = 64 * 1024
_STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}


# --------------------------------------------------------------------------------------
# Sessions and the JSON API
# --------------------------------------------------------------------------------------


class ConsoleServer:
    """The sessions of one console and the API behind the HTTP handler (no HTTP here)."""

    def __init__(self, config: ConsoleConfig):
        self.config = config
        self.sessions: OrderedDict[str, Session] = OrderedDict()
        self.lock = threading.Lock()
        for d in FOLDERS:
            os.makedirs(os.path.join(config.out, d), exist_ok=True)
        self.next_terrain = first_free_terrain(config)

    def info(self) -> dict:
        return {"mode": self.config.mode, "seed": self.config.seed, "max_reverse": self.config.max_reverse,
                "actions": [{"index": i, "name": n, "keys": list(KEYS[n])} for i, n in enumerate(ACTION_NAMES)],
                "reversing": [ACTION_NAMES[i] for i in REVERSING],
                "range_scale_m": list(RANGE_SHOWN), "range_legend": legend(RANGE_COLOURS),
                "reflectance_legend": legend(REFLECTANCE_COLOURS),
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
