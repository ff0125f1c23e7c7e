"""The console's HTTP side: the local web server, its request checks and the JSON API.

The human instructor console (paper II-B, Fig. 3A) is a local web page on which a person
drives the simulated robot over a stepfield sequence seeing only what the controller
has: the corridor's position relative to the robot (from the *tracked* pose),
false-colour range and reflectance images, an artificial horizon (pitch, roll) and the
last action's result. Each key press runs one atomic action and returns the new frame.
A run, its rules and its recording are `cloning.console.session`; the pictures are
`cloning.console.imaging`; the page is static/ (no build step, no CDN).

Server: stdlib ``ThreadingHTTPServer`` bound to 127.0.0.1 only. JSON API (every error,
for every method and every malformed request, is ``{"error", "code"}`` with a 4xx status,
never an HTML page)::

    GET  /                         the page (static/)
    GET  /api/info                 mode, seed, actions and their keys, output folders
    POST /api/session              a new run (one per browser tab) -> frame payload + "token"
    GET  /api/session/<id>         the run's current frame payload
    POST /api/session/<id>/step    {"seq": n, "action": 0..7 or a name} -> frame payload
    POST /api/session/<id>/finish  {"seq": n, "reason": "stuck"} -> frame payload

``seq`` is the step the client believes comes next (0 after the teleport); a request whose
seq is not the session's next step (replayed, out of order, from a stale tab) is refused
with 409 and changes nothing. A step while another runs in the same session is refused
(409 "busy"). Malformed JSON, unknown actions and bad fields get 400; unknown sessions 404;
steps after the run ended 410; a refused action under the evaluation rule 422.

Against other web pages and local misbehaviour (docs/console.md, "Security"):

* Host must be 127.0.0.1:<port> or localhost:<port> (against DNS rebinding), else 403.
* Every API request that carries ``Origin`` or ``Sec-Fetch-Site`` must come from the
  console's own page (Origin ``http://127.0.0.1:<port>`` / ``http://localhost:<port>``,
  Sec-Fetch-Site ``same-origin`` or ``none``), else 403 "origin" (browsers send these on
  every cross-site request; tools that send neither are served).
* A new run's reply holds an unguessable ``token`` (`secrets.token_urlsafe`); every request
  on that run must carry it in the ``X-Emu-Token`` header, else 403 "token", so nothing
  but the tab that started a run can drive it or keep it alive.
* Live runs are capped (`ConsoleConfig.max_sessions`); to make room only runs that ended or
  have been idle for `ConsoleConfig.idle_s` are dropped, never one in use; if none can be,
  the new run is refused (503 "capacity") before anything is written.
* Bodies: at most 64 KiB (413), ``Content-Length`` only (chunked or any other
  ``Transfer-Encoding``: 411), JSON objects only (deep nesting, huge numbers: 400).
  Methods other than GET and POST: 405. A request the standard library itself refuses
  (bad request line, header too long) gets its status with a JSON body.
* Slow and many clients: each request must arrive whole within 10 s of the moment the
  server starts waiting for it (`REQUEST_DEADLINE_S`: the whole request, not each read, so
  a client sending one byte every few seconds is dropped too). 64 connections are served
  at once for anyone; 4 more are kept for the pages of live runs (a request on them must
  carry a live run's token, at most 2 connections per token; a slow client that has not
  shown one is pushed out by the next connection), so slow clients holding every open
  connection do not lock the page out of its run. 503 "connections" beyond. Clients that
  hang up (broken pipe, reset) are dropped without a traceback.
"""

from __future__ import annotations

import heapq
import http.server
import io
import json
import os
import secrets
import socket
import sys
import threading
import time
from collections import OrderedDict

from cloning.console.imaging import RANGE_COLOURS, RANGE_SHOWN, REFLECTANCE_COLOURS, legend
from cloning.console.session import FOLDERS, REVERSING, ApiError, ConsoleConfig, Session, first_free_terrain
from emu_mjx.robot import ACTION_NAMES

__all__ = ["ConsoleServer", "KEYS", "MAX_BODY", "TOKEN_HEADER", "make_server", "parse_action"]

STATIC_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
# Keypad layout (7 8 9 / 4 6 / 1 2 3) and letters (q w e / a d / z x c), paper's order.
KEYS = {name: (digit, letter) for name, digit, letter in zip(ACTION_NAMES, "78946123", "qweadzxc")}
MAX_BODY = 64 * 1024
TOKEN_HEADER = "X-Emu-Token"
SOCKET_TIMEOUT_S = 30.0  # a reply's writes (a client that does not read it is dropped)
REQUEST_DEADLINE_S = 10.0  # a whole request, the wait for its first byte included, not each read
MAX_CONNECTIONS = 64  # connections of clients the console cannot tell apart (no run's token yet)
RESERVED_CONNECTIONS = 4  # beyond those: only for requests that carry a live run's token
MAX_PER_TOKEN = 2  # reserved connections one run's page may hold
PUSHED_OUT = "this one was pushed out by a newer connection before it showed a run's token"
_METHODS = ("GET", "POST")
_HUNG_UP = (ConnectionError, TimeoutError)  # BrokenPipe, ConnectionReset, ConnectionAborted; socket timeouts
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
        self.starting = 0  # runs being set up (counted against max_sessions)
        for d in FOLDERS:
            os.makedirs(os.path.join(config.out, d), exist_ok=True)
        self.next_terrain = first_free_terrain(config)
        self.free_terrains: list[int] = []  # a heap: terrains of dropped runs that were never stepped

    def info(self) -> dict:
        return {"mode": self.config.mode, "seed": self.config.seed, "max_reverse": self.config.max_reverse,
                "actions": [{"index": i, "name": n, "keys": list(KEYS[n])} for i, n in enumerate(ACTION_NAMES)],
                "reversing": [ACTION_NAMES[i] for i in REVERSING],
                "range_scale_m": list(RANGE_SHOWN), "range_legend": legend(RANGE_COLOURS),
                "reflectance_legend": legend(REFLECTANCE_COLOURS),
                "out": {d: os.path.join(self.config.out, d) for d in FOLDERS}}

    def _make_room(self) -> None:
        """Drop sessions until one more fits (runs that ended first, then runs idle for
        config.idle_s, least recently used first; never one whose action is running), or
        refuse the new run with a 503. Call with self.lock held."""
        now = time.monotonic()
        while len(self.sessions) + self.starting >= self.config.max_sessions:
            free = [sid for sid, s in self.sessions.items() if not s.in_use and s.done]
            free = free or [sid for sid, s in self.sessions.items() if not s.in_use and s.idle_for(now) >= self.config.idle_s]
            if not free:
                raise ApiError(503, "capacity", f"{self.config.max_sessions} runs are live and none has ended or been "
                                                f"idle for {self.config.idle_s:g} s; finish a run or try again later")
            dropped = self.sessions.pop(free[0])  # its partial file stays
            if not dropped.written:  # never stepped: no file holds its terrain, the next run gets it
                heapq.heappush(self.free_terrains, dropped.terrain_id)

    def create(self) -> Session:
        """A new run on the lowest terrain a dropped, never-stepped run gave back, else the
        next unused one (see `_make_room` for when it is refused)."""
        with self.lock:
            self._make_room()
            if self.free_terrains:
                tid = heapq.heappop(self.free_terrains)
            else:
                tid = self.next_terrain
                self.next_terrain += 1
            self.starting += 1
            sid = secrets.token_hex(6)
        made = False
        try:
            s = Session(sid, tid, self.config)
            made = True
        finally:
            with self.lock:
                self.starting -= 1
                if made:
                    self.sessions[sid] = s
                else:
                    heapq.heappush(self.free_terrains, tid)
        return s

    def holds_token(self, token: str | None) -> bool:
        """Whether `token` is the token of a live run (constant time per run)."""
        if not isinstance(token, str):
            return False
        with self.lock:
            return any(secrets.compare_digest(token.encode(), s.token.encode()) for s in self.sessions.values())

    def get(self, sid: str, token: str | None) -> Session:
        """The live session `sid`, if `token` is its token (404 unknown, 403 wrong token)."""
        with self.lock:
            s = self.sessions.get(sid)
            if s is None:
                raise ApiError(404, "session", f"unknown session {sid[:40]!r}: it never existed, the server restarted, "
                                               "or it was dropped; start a new run (a partial run stays in "
                                               f"{os.path.join(self.config.out, 'partial')})")
            if not (isinstance(token, str) and secrets.compare_digest(token.encode(), s.token.encode())):
                raise ApiError(403, "token", f"session {sid}: missing or wrong {TOKEN_HEADER} header; only the page "
                                             "that started a run can use it")
            self.sessions.move_to_end(sid)
            s.touch()
            return s

    def handle(self, method: str, path: str, body: bytes | None, token: str | None = None) -> dict:
        """Route one API request (token: the request's X-Emu-Token); returns the JSON
        reply or raises ApiError."""
        parts = [p for p in path.split("?")[0].split("/") if p]
        if method not in _METHODS:
            raise ApiError(405, "method", f"method {method[:20]} not allowed; use GET or POST")
        if parts[:1] != ["api"]:
            raise ApiError(404, "path", f"no such API path {path[:200]!r}")
        if parts == ["api", "info"] and method == "GET":
            return self.info()
        if parts == ["api", "session"] and method == "POST":
            _json_object(body, allow_empty=True)
            s = self.create()
            return {**s.payload(), "token": s.token}
        if len(parts) == 3 and parts[1] == "session" and method == "GET":
            return self.get(parts[2], token).payload()
        if len(parts) == 4 and parts[1] == "session" and method == "POST" and parts[3] in ("step", "finish"):
            s = self.get(parts[2], token)
            req = _json_object(body)
            seq = _seq(req)
            if parts[3] == "step":
                return s.step(seq, parse_action(req.get("action")))
            return s.finish(seq, req.get("reason"))
        raise ApiError(404, "path", f"no such API call: {method} {path[:200]}")


def _json_object(body: bytes | None, allow_empty: bool = False) -> dict:
    """The request body as a JSON object, or a 400 naming what is wrong (malformed,
    nested too deeply, numbers too long, not an object)."""
    if not body:
        if allow_empty:
            return {}
        raise ApiError(400, "json", "expected a JSON object body, got an empty body")
    try:
        req = json.loads(body.decode("utf-8"))
    except RecursionError:
        raise ApiError(400, "json", "malformed JSON body: nested too deeply") from None
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError, an integer of over 4300 digits
        raise ApiError(400, "json", f"malformed JSON body: {str(e)[:200]}") from None
    if not isinstance(req, dict):
        raise ApiError(400, "json", f"expected a JSON object body, got {type(req).__name__}")
    return req


def _seq(req: dict) -> int:
    seq = req.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise ApiError(400, "seq", f"field 'seq': expected the next step number (integer >= 0), got {_short(seq)}")
    return seq


def _short(v, n: int = 60) -> str:
    t = repr(v)
    return t if len(t) <= n else t[:n - 3] + "..."


def parse_action(a) -> int:
    """An action index 0..7 or name (emu_mjx.robot.ACTION_NAMES) -> index, else a 400."""
    if isinstance(a, str) and a in ACTION_NAMES:
        return ACTION_NAMES.index(a)
    if isinstance(a, int) and not isinstance(a, bool) and 0 <= a < len(ACTION_NAMES):
        return a
    raise ApiError(400, "action", f"field 'action': unknown action {_short(a)}; expected 0..{len(ACTION_NAMES) - 1} "
                                  f"or one of {list(ACTION_NAMES)}")


# --------------------------------------------------------------------------------------
# HTTP
# --------------------------------------------------------------------------------------


class _Handler(http.server.BaseHTTPRequestHandler):
    """Static page + JSON API; the ConsoleServer hangs on the HTTP server as .console.
    Every method (do_GET, do_POST and any other name the client sends) goes to _dispatch."""

    server_version = "emu-console/1"
    protocol_version = "HTTP/1.1"
    timeout = SOCKET_TIMEOUT_S  # StreamRequestHandler sets it on the connection's socket
    deadline = 0.0  # time.monotonic() by which the request being read must have arrived whole

    def setup(self):
        super().setup()
        self.rfile.close()  # the stdlib's reader (it holds a reference that keeps the socket open)
        self.rfile = io.BufferedReader(_DeadlineReader(self.connection, self))

    def handle_one_request(self):
        self.deadline = time.monotonic() + self.server.request_deadline_s
        super().handle_one_request()  # a TimeoutError while reading closes the connection

    def __getattr__(self, name: str):
        if name.startswith("do_"):  # HEAD, OPTIONS, PUT, DELETE, PATCH, ...: a JSON 405, not the stdlib's HTML 501
            return lambda: self._dispatch(name[3:])
        raise AttributeError(name)

    def do_GET(self):  # noqa: N802
        self._dispatch("GET")

    def do_POST(self):  # noqa: N802
        self._dispatch("POST")

    def log_message(self, fmt, *args):  # quiet unless asked
        if getattr(self.server, "verbose", False):
            super().log_message(fmt, *args)

    def send_error(self, code, message=None, explain=None):
        """The standard library's own refusals (bad request line, headers too long, ...) as JSON;
        a 503 on a connection pushed out before its request came in whole."""
        self.close_connection = True
        if self.request_version == "HTTP/0.9":  # an unparsable request line: answer with headers all the same
            self.request_version = self.protocol_version
        if self.request in self.server.pushed:
            return self._json(503, {"error": f"more than {MAX_CONNECTIONS} connections at once, and {PUSHED_OUT}",
                                    "code": "connections"})
        reason = self.responses.get(code, ("error",))[0]
        self._json(int(code), {"error": message or reason, "code": "http"})

    def _send(self, status: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        try:
            self.send_response(status)
            for k, v in {"Content-Type": ctype, "Content-Length": str(len(body)), "Cache-Control": "no-store",
                         "X-Content-Type-Options": "nosniff", **(extra or {})}.items():
                self.send_header(k, v)
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)
        except _HUNG_UP:  # the client left: nothing to tell it
            self.close_connection = True

    def _json(self, status: int, obj: dict) -> None:
        extra = {"Allow": ", ".join(_METHODS)} if status == 405 else None
        self._send(status, json.dumps(obj, allow_nan=False).encode(), "application/json", extra)

    def _host_ok(self) -> bool:
        port = self.server.server_address[1]
        return self.headers.get("Host", "") in (f"127.0.0.1:{port}", f"localhost:{port}")

    def _foreign(self) -> str | None:
        """What marks the request as coming from another site (None: nothing does)."""
        port = self.server.server_address[1]
        site = self.headers.get("Sec-Fetch-Site")
        if site is not None and site not in ("same-origin", "none"):
            return f"Sec-Fetch-Site {_short(site)}"
        origin = self.headers.get("Origin")
        if origin is not None and origin not in (f"http://127.0.0.1:{port}", f"http://localhost:{port}"):
            return f"Origin {_short(origin)}"
        return None

    def _body(self) -> bytes:
        """The request body by its Content-Length; 411 for Transfer-Encoding, 400 / 413 for
        a bad or too large length (the connection is closed: its bytes cannot be framed)."""
        lengths = self.headers.get_all("Content-Length") or []
        if self.headers.get("Transfer-Encoding") is not None:
            self.close_connection = True
            raise ApiError(411, "length", "Transfer-Encoding (chunked) bodies are not accepted; send Content-Length")
        if len(lengths) > 1 or (lengths and not (lengths[0].isascii() and lengths[0].strip().isdigit())):
            self.close_connection = True
            raise ApiError(400, "length", "bad Content-Length header")
        n = int(lengths[0]) if lengths else 0
        if n > MAX_BODY:
            self.close_connection = True  # the unread body must not be parsed as a request
            raise ApiError(413, "length", f"request body of {n} bytes; at most {MAX_BODY}")
        body = self.rfile.read(n) if n else b""
        if len(body) < n:
            self.close_connection = True
            raise ApiError(400, "length", f"body ended after {len(body)} of {n} bytes")
        return body

    def _dispatch(self, method: str) -> None:
        try:
            self.server.admit(self.request, self.headers.get(TOKEN_HEADER))
            body = self._body()
            if not self._host_ok():
                raise ApiError(403, "host", "the console answers only requests for 127.0.0.1 or localhost")
            if method not in _METHODS:
                raise ApiError(405, "method", f"method {method[:20]} not allowed; use GET or POST")
            path = self.path.split("?")[0]
            if method == "GET" and not path.startswith("/api/"):
                return self._static(path)
            foreign = self._foreign()
            if foreign is not None:
                raise ApiError(403, "origin", f"cross-site request refused ({foreign}): the console's API answers "
                                              "only its own page")
            self._json(200, self.server.console.handle(method, self.path, body, self.headers.get(TOKEN_HEADER)))
        except ApiError as e:
            if e.status == 503 and e.code == "connections":
                self.close_connection = True
            self._json(e.status, {"error": e.message, "code": e.code})
        except _HUNG_UP:
            self.close_connection = True
        except Exception as e:  # a bug: say so, keep serving
            self._json(500, {"error": f"internal error: {type(e).__name__}: {e}", "code": "internal"})
        if self.close_connection:
            self._drain()

    def _drain(self) -> None:
        """Before closing a connection whose request may not have been read in full: stop
        writing, then read and drop what the client still sends (up to 1 MiB, 1 s), so the
        close does not reset the connection before the client has read the reply."""
        try:
            self.wfile.flush()
            self.connection.shutdown(socket.SHUT_WR)
            self.deadline = time.monotonic() + 1.0
            for _ in range(16):
                if not self.rfile.read1(65536):
                    break
        except (OSError, ValueError):
            pass

    def _static(self, path: str) -> None:
        name = "index.html" if path in ("/", "/index.html") else path.removeprefix("/static/")
        files = set(os.listdir(STATIC_DIR))
        if name not in files or "/" in name:
            raise ApiError(404, "path", f"no such page {path[:200]!r}")
        with open(os.path.join(STATIC_DIR, name), "rb") as f:
            data = f.read()
        self._send(200, data, _STATIC_TYPES.get(os.path.splitext(name)[1], "application/octet-stream"))


class _DeadlineReader(io.RawIOBase):
    """The connection's bytes for ``rfile``, each read bounded by what is left of the
    handler's ``deadline``: a request must arrive whole by then, however slowly its bytes
    trickle in (a per-read timeout restarts with every byte). Writes keep the socket's
    own timeout."""

    def __init__(self, sock: socket.socket, handler: _Handler):
        self.sock, self.handler = sock, handler

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        left = self.handler.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("the request did not arrive whole within its deadline")
        self.sock.settimeout(left)
        try:
            return self.sock.recv_into(b)
        finally:
            self.sock.settimeout(SOCKET_TIMEOUT_S)


class _HttpServer(http.server.ThreadingHTTPServer):
    """ThreadingHTTPServer whose connections slow or many clients cannot use up.

    Up to MAX_CONNECTIONS connections are served at once for anyone. Past them up to
    RESERVED_CONNECTIONS more are taken in for the pages of live runs: such a connection's
    first request must carry a live run's token (`admit`; a JSON 503 and the connection
    closed otherwise), at most MAX_PER_TOKEN per token. When every reserved place is taken,
    a new connection pushes out the oldest one that has not shown a token yet (a slow
    client still sending its headers), so slow clients cannot hold the reserve against
    the page; with every reserved place held by runs' pages, it gets a JSON 503. Each
    request must arrive whole within `request_deadline_s` (`_DeadlineReader`). No
    traceback for clients that hang up."""

    daemon_threads = True
    request_queue_size = 128  # listen backlog (the stdlib's 5 stalls a burst of connections)

    def __init__(self, address, handler, request_deadline_s: float = REQUEST_DEADLINE_S):
        super().__init__(address, handler)
        self.request_deadline_s = float(request_deadline_s)
        self.count_lock = threading.Lock()
        self.open_connections = 0  # connections being served now
        self.general = 0  # of them in the MAX_CONNECTIONS open to anyone
        self.reserved: dict[socket.socket, str | None] = {}  # reserved connection -> its run's token (None: not yet)
        self.kind: dict[socket.socket, str] = {}  # connection -> "general" | "reserved"
        self.pushed: set[socket.socket] = set()  # reserved connections pushed out, until they close

    def process_request(self, request, client_address):
        pushed_out = kind = None
        with self.count_lock:
            if self.general < MAX_CONNECTIONS:
                self.general, kind = self.general + 1, "general"
            else:
                if len(self.reserved) >= RESERVED_CONNECTIONS:
                    pushed_out = next((c for c, token in self.reserved.items() if token is None), None)
                    if pushed_out is not None:
                        del self.reserved[pushed_out]
                        self.pushed.add(pushed_out)
                if len(self.reserved) < RESERVED_CONNECTIONS:
                    self.reserved[request], kind = None, "reserved"
            if kind is not None:
                self.kind[request] = kind
                self.open_connections += 1
        if kind is None:
            return self._refuse(request)
        if pushed_out is not None:  # its handler reads the end of the stream and closes it
            try:
                pushed_out.shutdown(socket.SHUT_RD)
            except OSError:
                pass
        try:
            super().process_request(request, client_address)
        except BaseException:  # no thread started: give the place back
            self._release(request)
            raise

    def _refuse(self, request) -> None:
        body = json.dumps({"error": f"more than {MAX_CONNECTIONS + RESERVED_CONNECTIONS} connections at once",
                           "code": "connections"})
        try:
            request.sendall(f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n{body}".encode())
        except OSError:
            pass
        self.shutdown_request(request)

    def _release(self, request) -> None:
        with self.count_lock:
            kind = self.kind.pop(request, None)
            if kind == "general":
                self.general -= 1
            self.reserved.pop(request, None)
            self.pushed.discard(request)
            if kind is not None:
                self.open_connections -= 1

    def admit(self, request, token: str | None) -> None:
        """Let a request be served on its connection, or raise a 503 ("connections"): a
        reserved connection serves only requests that carry a live run's token, at most
        MAX_PER_TOKEN connections per token; a general one serves every request."""
        with self.count_lock:
            if self.kind.get(request) != "reserved":
                return
            if request in self.pushed:
                why = PUSHED_OUT
            elif self.reserved[request] is not None:
                return
            elif not self.console.holds_token(token):
                why = f"the {RESERVED_CONNECTIONS} kept beyond them serve only requests that carry a live run's " \
                      f"{TOKEN_HEADER}"
            elif sum(t == token for t in self.reserved.values()) >= MAX_PER_TOKEN:
                why = f"this run's page holds {MAX_PER_TOKEN} of the connections kept for runs' pages already"
            else:
                self.reserved[request] = token
                return
        raise ApiError(503, "connections", f"more than {MAX_CONNECTIONS} connections at once, and {why}; "
                                           "try again later")

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release(request)

    def handle_error(self, request, client_address):
        if isinstance(sys.exc_info()[1], _HUNG_UP):
            return  # a client that hung up: nothing to report
        super().handle_error(request, client_address)


def make_server(config: ConsoleConfig, port: int = 8765, verbose: bool = False,
                request_deadline_s: float = REQUEST_DEADLINE_S) -> http.server.ThreadingHTTPServer:
    """A ThreadingHTTPServer on 127.0.0.1:port (0 = a free port) serving the console;
    each request must arrive whole within request_deadline_s s of the moment the server
    starts waiting for it."""
    srv = _HttpServer(("127.0.0.1", int(port)), _Handler, request_deadline_s)
    srv.console = ConsoleServer(config)
    srv.verbose = verbose
    return srv
