"""The console against other web pages and misbehaving clients (issue 14): foreign Origin /
Sec-Fetch-Site refused, session tokens, eviction only of idle or ended runs, JSON 4xx for
every method and malformed body, chunked bodies refused, hang-ups handled quietly."""

import concurrent.futures
import glob
import http.client
import json
import os
import socket
import threading
import time

import pytest

from cloning.console.server import MAX_CONNECTIONS, TOKEN_HEADER, make_server
from cloning.console.session import ConsoleConfig
from emu_mjx import flat_spec

EVIL = "http://evil.example"


def short_flat(_terrain_id):
    return flat_spec(length=1.0, flat_before=0.3, flat_after=0.3)


class Console:
    """A console on a free port in a thread and an http.client client (any method, any header)."""

    def __init__(self, tmp_path, **cfg):
        self.config = ConsoleConfig(out=str(tmp_path), seed=1, spec_for=short_flat, **cfg)
        self.srv = make_server(self.config, 0)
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
        assert c.partial_files() == [mine["file"]]
        st, _, j = c.step(mine, 0, 1)
        assert st == 200 and j["seq"] == 1 and j["last"]["action"] == "forward"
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
    assert console.partial_files() == [j["file"]]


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


def test_connections_beyond_the_cap_get_a_json_503(console):
    idle = [socket.create_connection(("127.0.0.1", console.port), timeout=60) for _ in range(MAX_CONNECTIONS)]
    try:
        out = console.raw(b"")
        assert out.startswith(b"HTTP/1.1 503 ") and json.loads(out.split(b"\r\n\r\n", 1)[1])["code"] == "capacity"
    finally:
        for s in idle:
            s.close()
    console.quiet()
    assert console.request("GET", "/api/info")[0] == 200
