"""The console against other web pages and misbehaving clients (issue 14): foreign Origin /
Sec-Fetch-Site refused, session tokens, eviction only of idle or ended runs, JSON 4xx for
every method and malformed body, chunked bodies refused, hang-ups handled quietly."""

import concurrent.futures
import glob
import http.client
import json
import os
import select
import socket
import threading
import time

import pytest

from cloning.console.server import (
    MAX_CONNECTIONS,
    MAX_PER_TOKEN,
    REQUEST_DEADLINE_S,
    RESERVED_CONNECTIONS,
    TOKEN_HEADER,
    make_server,
)
from cloning.console.session import ConsoleConfig
from emu_mjx import flat_spec

EVIL = "http://evil.example"


def short_flat(_terrain_id):
    return flat_spec(length=1.0, flat_before=0.3, flat_after=0.3)


class Console:
    """A console on a free port in a thread and an http.client client (any method, any header)."""

    def __init__(self, tmp_path, deadline_s=REQUEST_DEADLINE_S, **cfg):
        self.config = ConsoleConfig(out=str(tmp_path), seed=1, spec_for=short_flat, **cfg)
        self.srv = make_server(self.config, 0, request_deadline_s=deadline_s)
        self.port = self.srv.server_address[1]
        self.own = f"http://127.0.0.1:{self.port}"
        threading.Thread(target=self.srv.serve_forever, daemon=True).start()

    def request(self, method, path, body=None, headers=None):
        """(status, response, the body: parsed JSON, raw bytes if not JSON, None if empty)."""
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        try:
            data = json.dumps(body).encode() if isinstance(body, dict) else body
            c.request(method, path, body=data, headers={"Content-Type": "application/json", **(headers or {})})
            r = c.getresponse()
            raw = r.read()
            is_json = r.getheader("Content-Type") == "application/json"
            return r.status, r, (json.loads(raw) if is_json else raw) if raw else None
        finally:
            c.close()

    def new(self):
        st, _, j = self.request("POST", "/api/session", {}, {"Origin": self.own, "Sec-Fetch-Site": "same-origin"})
        assert st == 200, j
        return j

    def step(self, j, seq, action=1, headers=None):
        h = {TOKEN_HEADER: j["token"], "Origin": self.own, **(headers or {})}
        return self.request("POST", f"/api/session/{j['session']}/step", {"seq": seq, "action": action}, h)

    def partial_files(self):
        return sorted(glob.glob(os.path.join(self.config.out, "partial", "*.parquet")))

    def raw(self, data: bytes) -> bytes:
        """Send raw bytes on one connection; everything the server sends until it closes."""
        with socket.create_connection(("127.0.0.1", self.port), timeout=60) as s:
            s.sendall(data)
            out = b""
            while chunk := s.recv(65536):
                out += chunk
        return out

    def wait_for(self, test, what):
        """Wait until test() holds (a state, bounded by a generous deadline)."""
        deadline = time.time() + 60
        while not test() and time.time() < deadline:
            time.sleep(0.01)
        assert test(), what

    def quiet(self):
        """Wait until no connection accepted so far is still being served (a state, bounded by
        a deadline)."""
        deadline = time.time() + 60
        while self.srv.open_connections and time.time() < deadline:
            time.sleep(0.01)
        assert self.srv.open_connections == 0

    def close(self):
        self.srv.shutdown()
        self.srv.server_close()


@pytest.fixture
def console(tmp_path):
    c = Console(tmp_path)
    yield c
    c.close()


def test_foreign_origin_is_refused(console):
    refused = [{"Origin": EVIL}, {"Origin": "null"}, {"Origin": f"http://127.0.0.1:{console.port + 1}"},
               {"Sec-Fetch-Site": "cross-site"}, {"Sec-Fetch-Site": "same-site"},
               {"Origin": console.own, "Sec-Fetch-Site": "cross-site"}]
    for h in refused:
        for method, path in (("POST", "/api/session"), ("GET", "/api/info")):
            st, r, j = console.request(method, path, {} if method == "POST" else None, h)
            assert st == 403 and j["code"] == "origin" and "cross-site" in j["error"], (h, st, j)
            assert r.getheader("Content-Type") == "application/json"
    assert console.partial_files() == []  # no run was started, no empty recording left
    for h in ({"Origin": console.own}, {"Origin": f"http://localhost:{console.port}"}, {"Sec-Fetch-Site": "none"}, {}):
        assert console.request("GET", "/api/info", headers=h)[0] == 200, h
    st, _, page = console.request("GET", "/", headers={"Sec-Fetch-Site": "cross-site"})  # a link still opens the page
    assert st == 200 and page.startswith(b"<!doctype html>")


def test_a_live_session_survives_a_burst_of_foreign_requests(tmp_path):
    c = Console(tmp_path, max_sessions=4)
    try:
        mine = c.new()
        sid = mine["session"]
        foreign = [("POST", "/api/session", {}, {"Origin": EVIL}),
                   ("POST", "/api/session", {}, {"Sec-Fetch-Site": "cross-site"}),
                   ("POST", f"/api/session/{sid}/step", {"seq": 0, "action": 5}, {"Origin": EVIL}),
                   ("POST", f"/api/session/{sid}/finish", {"seq": 0, "reason": "stuck"},
                    {"Origin": EVIL, TOKEN_HEADER: mine["token"]})]
        burst = [foreign[i % len(foreign)] for i in range(32)]
        with concurrent.futures.ThreadPoolExecutor(8) as pool:
            replies = list(pool.map(lambda a: c.request(*a), burst))
        assert all(st == 403 and j["code"] == "origin" for st, _, j in replies)
        # without the token (a guess at the session id is not enough), from any origin
        for h in ({}, {TOKEN_HEADER: "x" * 32}, {TOKEN_HEADER: mine["token"][:-1]}):
            st, _, j = c.request("POST", f"/api/session/{sid}/step", {"seq": 0, "action": 5}, h)
            assert st == 403 and j["code"] == "token", (h, st, j)
            assert c.request("GET", f"/api/session/{sid}", headers=h)[0] == 403
        assert c.partial_files() == []  # a run not stepped yet has no file
        st, _, j = c.step(mine, 0, 1)
        assert st == 200 and j["seq"] == 1 and j["last"]["action"] == "forward"
        assert c.partial_files() == [mine["file"]]
    finally:
        c.close()


def test_sessions_are_dropped_only_when_ended_or_idle(tmp_path):
    c = Console(tmp_path / "a", max_sessions=2)  # idle_s: 15 min, never reached here
    try:
        a, b = c.new(), c.new()
        n = len(c.partial_files())
        for _ in range(32):  # a local tool hammering POST /api/session cannot push a live run out
            st, _, j = c.request("POST", "/api/session", {})
            assert st == 503 and j["code"] == "capacity" and "idle for 900 s" in j["error"]
        assert len(c.partial_files()) == n  # refused: nothing written
        st, _, _ = c.request("POST", f"/api/session/{b['session']}/finish", {"seq": 0, "reason": "stuck"},
                             {TOKEN_HEADER: b["token"]})
        assert st == 200
        d = c.new()  # room made by dropping the run that ended
        assert set(c.srv.console.sessions) == {a["session"], d["session"]}
        assert c.step(a, 0)[0] == 200
    finally:
        c.close()
    c = Console(tmp_path / "b", max_sessions=2, idle_s=0.0)  # every session counts as idle at once ...
    try:
        a, b = c.new(), c.new()
        sessions = c.srv.console.sessions
        with sessions[a["session"]].lock:  # ... but one whose action is running is never dropped
            c.new()
            assert a["session"] in sessions and b["session"] not in sessions
            with sessions[list(sessions)[-1]].lock:
                st, _, j = c.request("POST", "/api/session", {})
                assert st == 503 and j["code"] == "capacity"
        assert c.step(a, 0)[0] == 200
    finally:
        c.close()


def test_malformed_and_nested_json_get_400(console):
    j = console.new()
    path, h = f"/api/session/{j['session']}/step", {TOKEN_HEADER: j["token"]}
    cases = [(b"[" * 60_000, "nested too deeply"), (b'{"seq": 0, "action": ' + b"[" * 30_000 + b"}", "nested too deeply"),
             (b'{"seq": ' + b"9" * 5000 + b', "action": 1}', "malformed JSON"), (b"\xff\xfe{}", "malformed JSON"),
             (b'{"seq": 0, "action": "' + b"x" * 60_000 + b'"}', "unknown action")]
    for body, want in cases:
        st, _, r = console.request("POST", path, body, h)
        assert st == 400 and want in r["error"] and len(r["error"]) < 400, (want, st, r)
    for body in (b"[" * 60_000, b'{"a": ' * 8_000 + b"1" + b"}" * 8_000):
        st, _, r = console.request("POST", "/api/session", body)
        assert st == 400 and r["code"] == "json"
    assert console.request("GET", f"/api/session/{j['session']}", headers=h)[2]["seq"] == 0
    assert console.partial_files() == []


def test_every_other_method_gets_a_json_405(console):
    for method in ("HEAD", "OPTIONS", "PUT", "DELETE", "PATCH", "TRACE", "FOO"):
        for path in ("/", "/api/info", "/api/session"):
            st, r, j = console.request(method, path, b"{}" if method in ("PUT", "PATCH") else None, {"Origin": EVIL})
            assert st == 405 and r.getheader("Content-Type") == "application/json", (method, path, st)
            assert r.getheader("Allow") == "GET, POST"
            if method == "HEAD":
                assert j is None and int(r.getheader("Content-Length")) > 0  # headers of the JSON reply, no body
            else:
                assert j["code"] == "method" and method in j["error"]
    assert console.partial_files() == []


def test_chunked_and_badly_framed_bodies_are_refused(console):
    host = f"Host: 127.0.0.1:{console.port}\r\n"
    chunked = (f"POST /api/session HTTP/1.1\r\n{host}Transfer-Encoding: chunked\r\n\r\n"
               f"2\r\n{{}}\r\n0\r\n\r\nGET /api/info HTTP/1.1\r\n{host}\r\n").encode()
    out = console.raw(chunked)
    assert out.startswith(b"HTTP/1.1 411 ") and out.count(b"HTTP/1.1") == 1  # the body is not read as a request
    head, body = out.split(b"\r\n\r\n", 1)
    assert b"Content-Type: application/json" in head and json.loads(body)["code"] == "length"
    for lengths in ("Content-Length: 2\r\nContent-Length: 3\r\n", "Content-Length: -2\r\n", "Content-Length: 0x2\r\n"):
        out = console.raw(f"POST /api/session HTTP/1.1\r\n{host}{lengths}\r\n{{}}".encode())
        assert out.startswith(b"HTTP/1.1 400 ") and json.loads(out.split(b"\r\n\r\n", 1)[1])["code"] == "length"
    out = console.raw(b"NOT A REQUEST LINE\r\n\r\n")  # refused by the standard library itself: still JSON
    assert out.startswith(b"HTTP/1.1 400 ") and json.loads(out.split(b"\r\n\r\n", 1)[1])["code"] == "http"
    assert console.partial_files() == []


def test_clients_that_hang_up_are_handled_quietly(console, capfd):
    j = console.new()
    step = json.dumps({"seq": 0, "action": 1}).encode()
    req = (f"POST /api/session/{j['session']}/step HTTP/1.1\r\nHost: 127.0.0.1:{console.port}\r\n"
           f"{TOKEN_HEADER}: {j['token']}\r\nContent-Type: application/json\r\n").encode()
    for data in (b"", b"GET /api/in", req + f"Content-Length: {len(step) + 50}\r\n\r\n".encode() + step,
                 req + f"Content-Length: {len(step)}\r\n\r\n".encode() + step):
        s = socket.create_connection(("127.0.0.1", console.port))
        s.sendall(data)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # close with a reset
        s.close()
    assert console.request("GET", "/api/info")[0] == 200  # answered: every connection above was accepted before it
    console.quiet()  # ... and has been handled to its end
    err = capfd.readouterr().err
    assert "Traceback" not in err and "BrokenPipe" not in err and "ConnectionReset" not in err, err
    seq = console.request("GET", f"/api/session/{j['session']}", headers={TOKEN_HEADER: j["token"]})[2]["seq"]
    assert seq in (0, 1) and console.step(j, seq)[0] == 200  # the server still serves that run


def reply_of(sock) -> tuple[int, dict]:
    """Read one JSON reply (status, body) from a raw socket, by its Content-Length."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        assert chunk, data
        data += chunk
    head, body = data.split(b"\r\n\r\n", 1)
    n = int(next(v for k, v in (h.split(b": ", 1) for h in head.split(b"\r\n")[1:]) if k.lower() == b"content-length"))
    while len(body) < n:
        body += sock.recv(65536)
    return int(head.split()[1]), json.loads(body)


def test_connections_beyond_the_cap_get_a_json_503(console):
    """Past MAX_CONNECTIONS open ones, the reserved connections serve only a live run's page."""
    idle = [socket.create_connection(("127.0.0.1", console.port), timeout=60) for _ in range(MAX_CONNECTIONS)]
    try:
        console.wait_for(lambda: console.srv.general == MAX_CONNECTIONS, "the idle connections were taken in")
        st, _, j = console.request("GET", "/api/info")  # no token: not for the reserved places
        assert st == 503 and j["code"] == "connections" and "X-Emu-Token" in j["error"], j
        st, _, j = console.request("POST", "/api/session", {})
        assert st == 503 and j["code"] == "connections"
    finally:
        for s in idle:
            s.close()
    console.quiet()
    assert console.request("GET", "/api/info")[0] == 200
    assert console.partial_files() == []


class SlowClients:
    """n connections that each send one byte of a request every `every` s (a new connection
    when the server drops one), in a thread of their own until `close`."""

    def __init__(self, port: int, n: int, every: float):
        self.port, self.every, self.dropped = port, every, 0
        self.request = f"GET /api/info HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode()
        self.socks = [self.connect() for _ in range(n)]
        self.sent = {s: 1 for s in self.socks}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def connect(self) -> socket.socket:
        s = socket.create_connection(("127.0.0.1", self.port), timeout=60)
        s.sendall(self.request[:1])
        return s

    def replace(self, s) -> None:
        s.close()
        self.socks.remove(s)
        del self.sent[s]
        self.dropped += 1
        new = self.connect()
        self.socks.append(new)
        self.sent[new] = 1

    def run(self) -> None:
        next_byte = time.monotonic() + self.every
        while not self.stop.is_set():
            ready, _, _ = select.select(self.socks, [], [], 0.05)
            for s in ready:  # the server answered or closed: a slow client comes back at once
                self.replace(s)
            if time.monotonic() >= next_byte:
                next_byte += self.every
                for s in list(self.socks):
                    try:
                        s.sendall(self.request[self.sent[s]:self.sent[s] + 1])
                        self.sent[s] += 1
                    except OSError:
                        self.replace(s)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(60)
        for s in self.socks:
            s.close()


SLOW_DEADLINE_S = 3.0  # the slow-client test's request deadline and byte interval, s


@pytest.fixture
def slow_console(tmp_path):
    c = Console(tmp_path, deadline_s=SLOW_DEADLINE_S)
    yield c
    c.close()


def test_slow_clients_do_not_lock_the_page_out_of_its_run(slow_console):
    """Issue 40: 64 connections that each send one byte every 10 s once got every other
    request of the page a 503 for as long as they lasted (the 30 s timeout applied to each
    read). Now the page is answered within 2 s throughout, on a new connection every time,
    while the slow clients hold every open connection (each dropped at its request's
    deadline, and back at once). Deadline and byte interval are scaled from 10 s to 3 s
    (the same ratio) so the test waits 3-18 s, not 10-60 s."""
    console = slow_console
    mine = console.new()
    slow = SlowClients(console.port, MAX_CONNECTIONS, every=SLOW_DEADLINE_S)
    try:
        console.wait_for(lambda: console.srv.general == MAX_CONNECTIONS, "the slow clients hold every open connection")
        st, _, j = console.request("GET", "/api/info")  # a client without a run's token: no room
        assert st == 503 and j["code"] == "connections", j
        h = {TOKEN_HEADER: mine["token"]}
        seq, times, t0 = 0, [], time.monotonic()
        # until every slow client has been dropped at its deadline once (and came back), at most 18 s
        while (time.monotonic() < t0 + SLOW_DEADLINE_S or slow.dropped < MAX_CONNECTIONS) \
                and time.monotonic() < t0 + 6 * SLOW_DEADLINE_S:
            t = time.monotonic()
            st, _, j = console.request("GET", f"/api/session/{mine['session']}", headers=h)
            assert st == 200 and j["seq"] == seq, (st, j)
            if seq < 3:
                st, _, j = console.step(mine, seq, 3 + seq % 2)  # spin left / right: the run goes on
                assert st == 200 and j["seq"] == seq + 1, (st, j)
                seq += 1
            times.append(time.monotonic() - t)
        assert slow.dropped >= MAX_CONNECTIONS  # every slow client was dropped at its deadline at least once ...
        console.wait_for(lambda: console.srv.general == MAX_CONNECTIONS, "the slow clients came back")
        assert len(times) >= 5 and max(times) < 2.0, times  # the check
    finally:
        slow.close()
    console.quiet()
    assert console.request("GET", "/api/info")[0] == 200


def test_a_request_must_arrive_whole_within_its_deadline(tmp_path):
    """A client that sends a byte every 0.2 s (no read ever waits long) is dropped when its
    request has not arrived whole by the deadline, not served forever."""
    c = Console(tmp_path, deadline_s=2.0)
    try:
        request = f"GET /api/info HTTP/1.1\r\nHost: 127.0.0.1:{c.port}\r\n".encode() + b"X-Pad: " + b"a" * 1000
        with socket.create_connection(("127.0.0.1", c.port), timeout=60) as s:
            t0, sent, closed = time.monotonic(), 0, False
            while sent < len(request) and time.monotonic() < t0 + 60:
                try:
                    s.sendall(request[sent:sent + 1])
                except OSError:
                    closed = True
                    break
                sent += 1
                if select.select([s], [], [], 0.2)[0]:
                    closed = s.recv(1) == b""
                    break
            assert closed and sent < len(request)
            assert time.monotonic() - t0 >= 2.0  # not before the deadline
        c.quiet()
        assert c.request("GET", "/api/info")[0] == 200  # a whole request is served
    finally:
        c.close()


def test_the_reserved_connections_serve_a_runs_page_only(console):
    """With every open connection held, slow clients in the reserved places are pushed out
    by the page's connection; a page may hold MAX_PER_TOKEN reserved connections."""
    mine = console.new()
    h = f"Host: 127.0.0.1:{console.port}\r\n{TOKEN_HEADER}: {mine['token']}\r\n"
    get_mine = f"GET /api/session/{mine['session']} HTTP/1.1\r\n{h}\r\n".encode()
    held = [socket.create_connection(("127.0.0.1", console.port), timeout=60) for _ in range(MAX_CONNECTIONS)]
    try:
        console.wait_for(lambda: console.srv.general == MAX_CONNECTIONS, "every open connection is held")
        slow = [socket.create_connection(("127.0.0.1", console.port), timeout=60)
                for _ in range(RESERVED_CONNECTIONS)]
        held += slow
        for s in slow:
            s.sendall(b"G")
        console.wait_for(lambda: len(console.srv.reserved) == RESERVED_CONNECTIONS, "the slow ones are reserved")
        pages = []
        for _ in range(MAX_PER_TOKEN):  # each pushes out the oldest slow one and is served (kept alive)
            s = socket.create_connection(("127.0.0.1", console.port), timeout=60)
            held.append(s)
            s.sendall(get_mine)
            st, j = reply_of(s)
            assert st == 200 and j["session"] == mine["session"], j
            pages.append(s)
        for s in slow[:MAX_PER_TOKEN]:  # the oldest two were pushed out: a 503, then closed
            st, j = reply_of(s)
            assert st == 503 and j["code"] == "connections" and "pushed out" in j["error"], j
            assert s.recv(1) == b""
        s = socket.create_connection(("127.0.0.1", console.port), timeout=60)  # the page's third
        held.append(s)
        s.sendall(get_mine)
        st, j = reply_of(s)
        assert st == 503 and j["code"] == "connections" and f"holds {MAX_PER_TOKEN}" in j["error"], j
        for s in pages:  # its kept-alive two still serve it
            s.sendall(get_mine)
            assert reply_of(s)[0] == 200
    finally:
        for s in held:
            s.close()
    console.quiet()
