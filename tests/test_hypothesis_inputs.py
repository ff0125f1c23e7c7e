"""Property-based tests (hypothesis) of three readers of outside input (issue 40): pipeline
configuration files through the `--config` reader, decision trees through the model file's
tree check, and byte streams through the console's HTTP server. Each input either works or
is refused the documented way, never with another exception, a 500 or a hang. Examples are
few and derandomized (a few seconds each); docs/reliability.md says what was run by hand."""

import json
import socket
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloning.app.cli import read_pipeline_config
from cloning.app.config import PipelineConfig
from cloning.core.tree import MIN_LEAF_WEIGHT, Tree, check_tree, predict_proba, tree_from_dict, tree_to_dict

FUZZ = settings(max_examples=60, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
CONFIG_CLASSES = ("PipelineConfig", "SearchConfig", "DatasetConfig", "StuckParams", "StuckSweepConfig",
                  "DaggerConfig")

# JSON values a hand-edited file may hold where a setting was (sizes near the bounds, huge and
# negative numbers, NaN and inf as Python's json writes them, wrong types, nesting)
SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 3), st.integers(-2**70, 2**70),
    st.sampled_from([0, 1, 2, 10**6, 10**6 + 1, 10**9, 2**31 - 1, 2**31, 2**63]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 0.5, 1.0, 1.5, -0.5]),
    st.text(max_size=8), st.sampled_from(["native", "mjx", "planes_deviations", "block_patterns", "nope"]))
JSON = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                                        max_size=3), max_leaves=8)


@st.composite
def config_documents(draw):
    """A configuration's JSON object (small, full or small DAgger) with 0-3 settings replaced
    by any JSON value (top level or inside a part), removed, or added under a new name."""
    base = draw(st.sampled_from([PipelineConfig(), PipelineConfig.full(), PipelineConfig.small_dagger()]))
    doc = json.loads(json.dumps(base.to_dict()))
    for _ in range(draw(st.integers(0, 3))):
        parts = [k for k, v in doc.items() if isinstance(v, dict)]
        where = doc[draw(st.sampled_from(parts))] if parts and draw(st.booleans()) else doc
        how = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if how == "add":
            where[draw(st.text(min_size=1, max_size=6))] = draw(JSON)
        elif where:
            key = draw(st.sampled_from(sorted(where)))
            if how == "delete":
                del where[key]
            else:
                where[key] = draw(JSON)
    return doc


@FUZZ
@given(doc=config_documents(), wrapped=st.booleans())
def test_config_files_are_read_as_valid_settings_or_refused_naming_the_field(tmp_path_factory, doc, wrapped):
    path = tmp_path_factory.mktemp("cfg") / "config.json"
    path.write_text(json.dumps({"pipeline": doc} if wrapped else doc))
    try:
        cfg = read_pipeline_config(str(path))
    except ValueError as e:
        msg = str(e)
        assert "\n" not in msg and msg.startswith(f"--config: {str(path)!r}: "), msg
        assert any(c in msg for c in CONFIG_CLASSES), msg  # names the setting's owner and field
        return
    # accepted: a valid configuration, which reads back as itself
    assert isinstance(cfg, PipelineConfig)
    assert PipelineConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


@st.composite
def trees(draw, n_features=6, n_classes=8):
    """A valid random tree (parents first, as J48's trees are stored) of up to 31 nodes."""
    feature, threshold, left, right, parent, missing, value = [], [], [], [], [], [], []

    def node(p):
        feature.append(-1), threshold.append(np.nan), left.append(-1), right.append(-1), parent.append(p)
        missing.append(0.5), value.append([0.0] * n_classes)
        return len(feature) - 1

    todo = [node(0)]
    while todo:
        i = todo.pop(0)
        if len(feature) + 2 <= 31 and draw(st.booleans()):
            feature[i] = draw(st.integers(0, n_features - 1))
            threshold[i] = draw(st.floats(-1, 1))
            missing[i] = draw(st.floats(0, 1))
            left[i], right[i] = node(i), node(i)
            todo += [left[i], right[i]]
        else:
            value[i] = draw(st.lists(st.floats(0, 20), min_size=n_classes, max_size=n_classes))
            value[i][draw(st.integers(0, n_classes - 1))] += 1.0  # every leaf holds some weight
    return Tree(np.array(feature, np.int32), np.array(threshold), np.array(left, np.int32), np.array(right, np.int32),
                np.array(parent, np.int32), np.array(missing), np.array(value), n_features)


@st.composite
def tree_documents(draw):
    """A valid tree's dict (as the model file holds it) with 0-3 entries of its arrays
    replaced by any JSON value, an array cut or grown, or a field replaced or removed."""
    d = tree_to_dict(draw(trees()))
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(["feature", "threshold", "left", "right", "parent", "missing_left", "value",
                                    "n_features", "format", "class_names"]))
        how = draw(st.sampled_from(["entry", "entry", "entry", "cut", "grow", "field", "delete"]))
        v = d.get(key)
        if how == "delete":
            d.pop(key, None)
        elif how == "field" or not isinstance(v, list) or not v:
            d[key] = draw(JSON)
        elif how == "cut":
            del v[draw(st.integers(0, len(v) - 1))]
        elif how == "grow":
            v.append(draw(JSON))
        else:
            i = draw(st.integers(0, len(v) - 1))
            ints = st.integers(-3, len(v) + 2) if key in ("left", "right", "parent", "feature") else SCALARS
            v[i] = draw(st.one_of(ints, JSON))
    return d


@FUZZ
@given(d=tree_documents(), rows=st.lists(st.lists(st.one_of(st.floats(-2, 2), st.just(np.nan)), min_size=6,
                                                  max_size=6), min_size=1, max_size=4))
def test_tree_arrays_load_and_give_distributions_or_are_refused_by_field(d, rows):
    """The model file's tree check (`tree_from_dict`, then `check_tree` with the payload's
    sizes, as the exported runtime runs it)."""
    try:
        tree = check_tree(tree_from_dict(d), n_features=6, n_classes=8)
    except ValueError as e:
        msg = str(e)
        assert "\n" not in msg and msg.startswith(("Tree", "tree dict")), msg
        return
    p = predict_proba(tree, np.array(rows, np.float64))
    assert p.shape == (len(rows), 8) and np.all(np.isfinite(p)) and np.all(p >= 0)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-9)
    leaves = np.asarray(tree.feature) < 0
    assert np.all(np.asarray(tree.value)[leaves].sum(axis=1) > MIN_LEAF_WEIGHT)


# --------------------------------------------------------------------------------------
# The console's HTTP server
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    from cloning.console.server import make_server
    from cloning.console.session import ConsoleConfig
    from emu_mjx import flat_spec

    cfg = ConsoleConfig(out=str(tmp_path_factory.mktemp("console")), seed=1,
                        spec_for=lambda _t: flat_spec(length=1.0, flat_before=0.3, flat_after=0.3))
    srv = make_server(cfg, 0, request_deadline_s=5.0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv
    srv.shutdown()
    srv.server_close()


HEADER_NAMES = ["Host", "Content-Length", "Transfer-Encoding", "Origin", "Sec-Fetch-Site", "X-Emu-Token",
                "Content-Type", "Connection", "Expect", "X" * 70]
TEXT = st.text(st.characters(codec="latin-1"), max_size=40)


@st.composite
def request_streams(draw, port):
    """Bytes a client may send: random bytes, or requests built of drawn methods, paths,
    versions, headers (the ones the console reads, with drawn values) and bodies, one or two
    on the connection."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.binary(max_size=300))
    out = b""
    for _ in range(draw(st.integers(1, 2))):
        method = draw(st.sampled_from(["GET", "POST", "PUT", "HEAD", "OPTIONS", "get", ""]) | TEXT)
        path = draw(st.sampled_from(["/", "/api/info", "/api/session", "/api/session/abc/step", "/static/../x",
                                     "/index.html", "*", "/api/session/" + "a" * 300]) | TEXT)
        version = draw(st.sampled_from(["HTTP/1.1", "HTTP/1.0", "HTTP/0.9", "HTTP/2", "", "HTTP/1.1 x"]))
        lines = [f"{method} {path} {version}".strip()]
        if draw(st.booleans()):
            lines.append(f"Host: 127.0.0.1:{port}")
        for _ in range(draw(st.integers(0, 4))):
            name = draw(st.sampled_from(HEADER_NAMES) | TEXT)
            value = draw(st.sampled_from(["0", "2", "-1", "99999999999", "chunked", "null", "none", "cross-site",
                                          "application/json", "close", "100-continue"]) | TEXT)
            lines.append(f"{name}: {value}")
        body = draw(st.sampled_from([b"", b"{}", b'{"seq": 0, "action": 1}', b"[" * 500, b"\xff\xfe"])
                    | st.binary(max_size=100))
        out += ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body
    return out


def _statuses(data: bytes) -> list[int]:
    """The status of every reply in what the server sent."""
    out = []
    for part in data.split(b"HTTP/1.1 ")[1:]:
        code = part[:3]
        if code.isdigit():
            out.append(int(code))
    return out


@given(data=st.data())
@settings(max_examples=40, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
def test_request_streams_get_a_4xx_or_a_close_never_a_500_or_a_hang(console, data):
    port = console.server_address[1]
    stream = data.draw(request_streams(port))
    with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
        try:
            s.sendall(stream)
            s.shutdown(socket.SHUT_WR)  # the client has said everything: the server must answer or close
        except OSError:  # the server closed first (a refused request): fine
            pass
        got = b""
        while True:
            try:
                chunk = s.recv(65536)  # a hang would end in the 60 s socket timeout: a failure
            except ConnectionResetError:
                break
            if not chunk:
                break
            got += chunk
    codes = _statuses(got)
    assert all(c < 500 or c == 503 for c in codes), (stream[:200], got[:400])
    assert b'"internal"' not in got, got[:400]
    for c in codes:
        assert 200 <= c < 600
    with socket.create_connection(("127.0.0.1", port), timeout=60) as s:  # the server still serves
        s.sendall(f"GET /api/info HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n".encode())
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 200 "), reply[:200]
