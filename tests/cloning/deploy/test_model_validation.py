"""The exported runtime checks a model file in full, not only its checksum, and checks every
frame: a re-signed file with a bad field is refused with `ModelFileError` naming the file and
the field; a frame of the wrong dtype or of implausible magnitude with `FrameError` naming the
field. Fuzzed (hypothesis): mutated, re-signed model files and random frames either work or
raise the documented error, nothing else."""

import dataclasses
import json
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloning.core import features as F
from cloning.deploy.export import export_controller, forget_package, import_package
from cloning.learn.learners import fit_learner
from emu_mjx import sensors as S
from emu_mjx.robot import RobotParams

SPEC = F.planes_deviations_spec(F.FeatureParams())
GOAL = np.array([-0.5, 0.5, 0.0], np.float32)
FUZZ = settings(max_examples=120, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module")
def ec(tmp_path_factory):
    """The exported package of a J48 tree on synthetic Planes-and-Deviations examples."""
    g = np.random.default_rng(0)
    X = g.normal(0, 0.05, size=(400, len(SPEC))).astype(np.float32)
    y = np.where(X[:, 0] > 0.02, 1, np.where(X[:, 6] > 0, 0, np.where(X[:, -1] > 0.03, 2, 4)))
    X[g.random(X.shape) < 0.1] = np.nan
    out = export_controller(fit_learner("j48", X, y), str(tmp_path_factory.mktemp("pkg") / "pkg"))
    name = "emu_controller_validation_test"
    module = import_package(os.path.join(out, "emu_controller"), name)
    yield module
    forget_package(name)


@pytest.fixture(scope="module")
def good(ec):
    with open(ec.model_path()) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def frame():
    """One noisy sensor frame over 4 cm blocks (numpy sensors)."""
    g = np.random.default_rng(1)
    h = np.repeat(np.repeat((g.integers(0, 3, (12, 20)) * 0.04).astype(np.float32), 20, 0), 20, 1)
    f = S.sense_numpy(g, h, 0.005, np.array([-0.5, -0.6]), np.array([0.3, 0.0, 0.14]), S.rpy_to_matrix(0, 0, 0.1), GOAL)
    return {k: np.asarray(getattr(f, k)) for k in ("range", "attitude", "pose", "goal")}


def _signed(ec, doc) -> str:
    doc = dict(doc)
    doc["sha256"] = ec.runtime.checksum(doc)
    return json.dumps(doc)


def _write(tmp_path, text: str, name="model.json") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _edit(good, path, value):
    """A deep copy of the model document with payload[path...] set to value (or deleted: ...)."""
    doc = json.loads(json.dumps(good))
    node = doc
    keys = ("payload", *path)
    for k in keys[:-1]:
        node = node[k]
    if value is ...:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return doc


def _internal(good):
    """(index of the first split node below the root, its left and right children, number of nodes)."""
    t = good["payload"]["tree"]
    i = next(k for k, f in enumerate(t["feature"]) if f >= 0 and k > 0)
    return i, t["left"][i], t["right"][i], len(t["feature"])


def test_the_exported_file_passes_every_check(ec, good):
    payload = ec.load_model_file(ec.model_path())
    parts = ec.check_payload(payload)
    assert parts.tree.n_features == len(SPEC) and parts.tree.n_classes == 8
    assert dataclasses.asdict(parts.sensor_params) == dataclasses.asdict(S.SensorParams()) and parts.stuck_enabled


def test_the_range_tables_cover_every_dataclass_field(ec):
    rt = ec.runtime
    assert set(rt._SENSOR) == {f.name for f in dataclasses.fields(S.SensorParams)}
    assert set(rt._ROBOT) == {f.name for f in dataclasses.fields(RobotParams)}
    assert set(rt._STUCK) - {"enabled"} == {f.name for f in dataclasses.fields(rt.ST.StuckParams)}
    world = F.FeatureParams().world
    assert set(rt._WORLD) == {f.name for f in dataclasses.fields(world)}
    assert set(rt._SETTINGS) == {f.name for f in dataclasses.fields(F.FeatureParams)}
    assert set(rt._REGION) == {f.name for f in dataclasses.fields(F.Region)}


def _cases(good):
    i, left, right, n = _internal(good)
    leaf = next(k for k, f in enumerate(good["payload"]["tree"]["feature"]) if f < 0)
    t = good["payload"]["tree"]
    feature = list(t["feature"])
    feature[i] = 9999
    to_self, out, twin, up, zero_leaf = list(t["left"]), list(t["left"]), list(t["right"]), list(t["left"]), \
        [list(r) for r in t["value"]]
    to_self[i], out[i], twin[i] = i, n + 5, left
    up[right] = 1 if right != 1 else 2  # a leaf that gets a child: then it is not a leaf
    zero_leaf[leaf] = [0.0] * 8
    negative = [list(r) for r in t["value"]]
    negative[leaf][0] = -1.0
    thr = list(t["threshold"])
    thr[i] = None
    ml = list(t["missing_left"])
    ml[i] = 1.5
    return [
        ((), None, "payload: expected a JSON object"),
        (("tree", "feature"), feature, rf"Tree.feature\[{i}\]: expected -1 \(a leaf\) or a feature index in \[0, {len(SPEC)}\)"),
        (("tree", "left"), to_self, rf"Tree.left/right\[{i}\]: expected two children other than the node itself"),
        (("tree", "left"), out, rf"Tree.left/right\[{i}\]: expected child indices in \[1, {n}\)"),
        (("tree", "right"), twin, rf"Tree.left/right\[{i}\]: expected two children other than the node itself"),
        (("tree", "left"), up, r"Tree\.(left/right|parent)"),
        (("tree", "parent"), [0] + [-3] * (n - 1), r"Tree.parent\[1\]: expected a node index >= 0"),
        (("tree", "value"), [r[:7] for r in t["value"]], "Tree.class_names: expected 7 entries, got 8"),
        (("tree", "value"), zero_leaf, rf"Tree.value\[{leaf}\]: a leaf needs a finite total class weight"),
        (("tree", "value"), negative, rf"Tree.value\[{leaf}\]: expected finite class weights >= 0"),
        (("tree", "threshold"), thr, rf"Tree.threshold\[{i}\]: expected a finite threshold"),
        (("tree", "missing_left"), ml, rf"Tree.missing_left\[{i}\]: expected a share in \[0, 1\]"),
        (("tree", "feature"), [float(f) for f in t["feature"]], r"Tree.feature\[0\]: expected an int32 integer"),
        (("tree", "n_features"), 3, f"Tree.feature_names: expected 3 entries, got {len(SPEC)}"),
        (("tree", "left"), ..., r"tree dict: missing field\(s\) \['left'\]"),
        (("tree",), [], "tree dict: expected a JSON object"),
        (("sensor_params", "width"), 0, r"payload.sensor_params.width: expected integers in \[1, 4096\], got 0"),
        (("sensor_params", "width"), 176.0, "payload.sensor_params.width: expected an integer"),
        (("sensor_params", "min_range"), 8.0, "payload.sensor_params.min_range: expected < max_range"),
        (("sensor_params", "mount"), [0.0, 0.0], "payload.sensor_params.mount: expected a list of 3"),
        (("sensor_params", "lens"), 1.0, r"payload.sensor_params: unknown field\(s\) \['lens'\]"),
        (("robot_params", "wheel_radius"), -0.075, "payload.robot_params.wheel_radius: expected numbers in \\(0"),
        (("robot_params", "belly_spheres"), [], "payload.robot_params.belly_spheres: expected a non-empty list"),
        (("stuck", "pf"), 1.5, r"payload.stuck.pf: expected numbers in \(0, 1\]"),
        (("stuck", "capacity"), 0, "payload.stuck.capacity"),
        (("stuck", "n_actions"), 7, "payload.stuck.n_actions"),
        (("stuck", "enabled"), "yes", "payload.stuck.enabled: expected a bool"),
        (("n_classes",), 9, "payload.n_classes: expected 8"),
        (("class_names",), ["forward"] * 8, "payload.class_names: expected 8 different"),
        (("class_names",), _swapped(good["payload"]["class_names"]), "expected the robot's atomic actions in order"),
        (("feature_spec", "settings", "world", "window"), 10**9, "payload.feature_spec.settings.world.window"),
        (("feature_spec", "settings", "world", "grid_cell"), 1e-5, "the robot grid has"),
        (("feature_spec", "settings", "world"), ..., "payload.feature_spec.settings: missing field"),
        (("feature_spec", "settings", "regions"), [], "payload.feature_spec.settings.regions: expected a non-empty"),
        (("feature_spec", "features"), None, "payload.feature_spec: expected an object"),
        (("learner",), None, "payload.learner: expected a JSON object"),
        (("extractor",), ["planes_deviations"], "unknown extractor"),
        (("provenance",), ..., r"payload: missing field\(s\) \['provenance'\]"),
    ]


def _swapped(names: list) -> list:
    """The class names with forward and backward swapped (a re-signed file that would drive backwards)."""
    i, j = names.index("forward"), names.index("backward")
    out = list(names)
    out[i], out[j] = out[j], out[i]
    return out


def _chain(good, splits: int, depth_only: bool = False) -> dict:
    """The model document with its tree replaced by a chain of ``splits`` splits (each a
    leaf on the left, the chain on the right): 2 splits + 1 nodes, depth ``splits``."""
    t = good["payload"]["tree"]
    n = 2 * splits + 1
    split = np.arange(n) % 2 == 0
    split[-1] = False
    idx = np.arange(n)
    tree = {**t, "feature": np.where(split, 0, -1).tolist(), "threshold": [0.0 if s else None for s in split],
            "left": np.where(split, idx + 1, -1).tolist(), "right": np.where(split, idx + 2, -1).tolist(),
            "parent": np.concatenate([[0], (idx[1:] - 1) // 2 * 2]).tolist(), "missing_left": [0.5] * n,
            "value": [[1.0] * 8] * n}
    return _edit(good, ("tree",), tree)


def test_the_runtimes_action_table_is_the_robots(ec):
    from emu_mjx.robot import ACTION_NAMES

    assert ec.runtime.ACTION_NAMES == ACTION_NAMES


def test_a_tree_past_the_node_or_depth_bound_is_refused_at_load(ec, good, tmp_path):
    """A valid, re-signed 50,000-split chain once loaded and then took 26 s per decision
    (issue 40): refused at load by node count, and a deep chain within the node bound by
    depth; a chain at both bounds' edge loads and decides."""
    T = ec.runtime.T
    for splits, message in ((50_000, f"more than the {T.MAX_NODES} a controller's tree may have"),
                            (T.MAX_DEPTH + 1, f"depth {T.MAX_DEPTH + 1}, more than the {T.MAX_DEPTH}")):
        p = _write(tmp_path, _signed(ec, _chain(good, splits)), f"chain{splits}.json")
        with pytest.raises(ec.ModelFileError, match=message):
            ec.load_model_file(p)
    edge = _chain(good, T.MAX_DEPTH)
    ctrl = ec.Controller(edge["payload"])
    assert ctrl.tree.max_depth == T.MAX_DEPTH


def test_a_resigned_file_with_a_bad_field_is_refused_by_name(ec, good, tmp_path):
    cases = _cases(good)
    assert len(cases) > 30
    for path, value, message in cases:
        doc = _edit(good, path, value) if path else {**good, "payload": value}
        p = _write(tmp_path, _signed(ec, doc))
        with pytest.raises(ec.ModelFileError, match=message) as e:
            ec.load_model_file(p)
        assert str(e.value).startswith(f"model file {p!r}: "), (path, str(e.value))
        assert "\n" not in str(e.value)
        if path:  # the constructor runs the same checks on a payload handed to it
            with pytest.raises(ec.ModelFileError, match=message):
                ec.Controller(doc["payload"])


def test_the_checksum_and_version_stay_checked_first(ec, good, tmp_path):
    doc = _edit(good, ("stuck", "pf"), 1.5)
    with pytest.raises(ec.ModelFileError, match="checksum mismatch"):
        ec.load_model_file(_write(tmp_path, json.dumps(doc)))  # edited, not re-signed
    with pytest.raises(ec.ModelFileError, match="schema_version True"):
        ec.load_model_file(_write(tmp_path, _signed(ec, {**good, "schema_version": True})))
    with pytest.raises(ec.ModelFileError, match="not complete JSON"):
        ec.load_model_file(_write(tmp_path, "[" * 100_000 + "]" * 100_000))
    with pytest.raises(ec.ModelFileError, match="not complete JSON"):
        ec.load_model_file(_write(tmp_path, '{"schema": ' + "1" * 5000 + "}"))
    text = _signed(ec, good).replace(f'"pf": {good["payload"]["stuck"]["pf"]!r}', '"pf": NaN')
    assert "NaN" in text
    with pytest.raises(ec.ModelFileError, match="cannot be serialised canonically|checksum mismatch"):
        ec.load_model_file(_write(tmp_path, text))


# --------------------------------------------------------------------------- frames


BAD_DTYPES = {
    "bool": lambda a: a > 0,
    "int": lambda a: a.astype(np.int32),
    "uint8": lambda a: a.astype(np.uint8),
    "complex": lambda a: a.astype(np.complex64),
    "str": lambda a: a.astype(str),
    "object": lambda a: a.astype(object),
    "datetime": lambda a: np.zeros(a.shape, "datetime64[s]"),
    "timedelta": lambda a: np.zeros(a.shape, "timedelta64[s]"),
}


@pytest.mark.parametrize("field", ["range", "attitude", "pose", "goal"])
@pytest.mark.parametrize("dtype", sorted(BAD_DTYPES))
def test_frames_of_a_wrong_dtype_are_refused_by_field(ec, frame, field, dtype):
    ctl = ec.Controller.load()
    a = np.nan_to_num(frame[field], nan=1.0)
    with pytest.raises(ec.FrameError, match=rf"^frame\.{field}: expected real numbers"):
        ctl.act({**frame, field: BAD_DTYPES[dtype](a)})


def test_frames_of_python_numbers_and_other_float_widths_work_the_same(ec, frame):
    ctl = ec.Controller.load()
    want = ctl.act(frame)
    for f in ({**frame, "pose": frame["pose"].tolist(), "goal": [-0.5, 0.5, 0]},
              {**frame, "attitude": frame["attitude"].astype(np.float64), "range": frame["range"].astype(np.float64)}):
        ctl.reset()
        got = ctl.act(f)
        assert got.action == want.action
        np.testing.assert_array_equal(got.features, want.features)
    ctl.reset()
    assert 0 <= ctl.act({**frame, "range": frame["range"].astype(np.float16)}).action < 8
    with pytest.raises(ec.FrameError, match="frame.pose: expected real numbers, got a list holding a non-number"):
        ctl.act({**frame, "pose": [0.0, True, 0.0]})
    with pytest.raises(ec.FrameError, match="frame.goal: not a numeric array"):
        ctl.act({**frame, "goal": [[0.0], [1.0, 2.0], 0.0]})


@pytest.mark.parametrize("field, value, message", [
    ("pose", [1e30, 0.0, 0.0], r"frame.pose: expected x, y within \+-10000 m"),
    ("pose", [0.0, 0.0, 1e30], "frame.pose: expected x, y within .* and yaw within"),
    ("pose", [0.0, np.inf, 0.0], "frame.pose must be finite"),
    ("attitude", [1e30, 0.0, 0.0], r"frame.attitude: expected roll, pitch within \+-pi"),
    ("attitude", [0.0, 3.5, 0.0], r"frame.attitude: expected roll, pitch within \+-pi"),
    ("goal", [0.5, -0.5, 0.0], r"frame.goal: expected y_min <= y_max"),
    ("goal", [-1e30, 0.5, 0.0], r"frame.goal: expected y_min, y_max within \+-10000 m"),
    ("goal", [-0.5, 0.5, np.nan], "frame.goal must be finite"),
    ("range", np.full((144, 176), 1e30), "frame.range has 25344 invalid pixels"),
    ("range", np.zeros((144, 175)), r"frame.range has shape \(144, 175\)"),
])
def test_implausible_frames_are_refused_by_field(ec, frame, field, value, message):
    with pytest.raises(ec.FrameError, match=message):
        ec.Controller.load().act({**frame, field: np.asarray(value, np.float64)})


def test_decide_checks_features_and_pose(ec):
    ctl = ec.Controller.load()
    x = np.zeros(len(SPEC), np.float32)
    assert 0 <= ctl.decide(x, pose=[0.0, 0.0, 0.0]).action < 8
    with pytest.raises(ec.FrameError, match="features: expected real numbers"):
        ctl.decide(x.astype(str))
    with pytest.raises(ec.FrameError, match=r"pose: expected shape \(3,\)"):
        ctl.decide(x, pose=np.zeros(2))


# --------------------------------------------------------------------------- fuzzing

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.sampled_from([-1, 0, 1, 2, 7, 8, 9999, 10**9])
    | st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from([0.0, 0.5, 1.0, -1e30, 1e30, 1e-12])
    | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=6)
SECTIONS = ("tree",) * 4 + ("sensor_params", "robot_params", "stuck", "feature_spec") * 2 + (
    "class_names", "n_classes", "extractor", "missing", "leaf_estimate", "learner", "provenance", None)


def json_paths(node, prefix=()):
    """Every path (tuple of keys / indices) inside ``node``, containers included."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from json_paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from json_paths(v, prefix + (i,))


@st.composite
def mutated_documents(draw, good):
    """The model document with 1-2 of its payload's values replaced (by any JSON), nudged
    (a number +- a little), scaled (a number times a positive factor, which keeps many
    files valid) or deleted: a section first, then a path inside it."""
    doc = json.loads(json.dumps(good))
    for _ in range(draw(st.integers(1, 2))):
        payload, section = doc["payload"], draw(st.sampled_from(SECTIONS))
        if section is None or not isinstance(payload, dict):
            doc["payload"] = draw(JSON)
            continue
        path = draw(st.sampled_from(list(json_paths(payload.get(section), (section,)))[:3000]))
        node = payload
        for k in path[:-1]:
            node = node[k]
        key = path[-1]
        old = node.get(key) if isinstance(node, dict) else node[key]
        how = draw(st.sampled_from(["replace", "nudge", "scale", "scale", "delete"]))
        number = isinstance(old, (int, float)) and not isinstance(old, bool)
        if how == "nudge" and number:
            node[key] = old + draw(st.sampled_from([-2, -1, 1, 2, 0.5, -1e-9, 1000]))
        elif how == "scale" and number:
            node[key] = old * draw(st.sampled_from([0.5, 0.9, 1.1, 2.0]))
        elif how == "delete":
            node.pop(key, None) if isinstance(node, dict) else node.pop(key)
        else:
            node[key] = draw(JSON)
    return doc


def _decides_sanely(ec, ctl, frame, n_features):
    """proba rows are distributions, decide and act give an action in [0, 8) (or FrameError)."""
    g = np.random.default_rng(0)
    X = g.normal(0, 0.05, (8, n_features))
    X[g.random(X.shape) < 0.3] = np.nan
    p = ctl.proba(X)
    assert p.shape == (8, 8) and np.all(np.isfinite(p)) and np.all(p >= 0)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-9)
    assert 0 <= ctl.decide(X[0].astype(np.float32), pose=np.zeros(3, np.float32)).action < 8
    try:
        d = ctl.act(frame)
    except ec.FrameError:  # e.g. the model's camera was changed: the frame's shape is not its
        return
    assert 0 <= d.action < 8 and np.all(np.isfinite(d.proba))


def test_fuzzed_model_files_load_and_decide_or_raise_model_file_error(ec, good, frame, tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz_model")
    outcomes = {"loaded": 0, "refused": 0}

    @settings(FUZZ, max_examples=200)
    @given(doc=mutated_documents(good), resign=st.sampled_from([True, True, True, False]))
    def check(doc, resign):
        text = _signed(ec, doc) if resign else json.dumps(doc)
        p = _write(d, text)
        try:
            payload = ec.load_model_file(p)
        except ec.ModelFileError as e:
            assert str(e).startswith(f"model file {p!r}: ")
            outcomes["refused"] += 1
            return
        outcomes["loaded"] += 1
        _decides_sanely(ec, ec.Controller(payload), frame, payload["tree"]["n_features"])

    check()
    assert outcomes["refused"] > 20 and outcomes["loaded"] > 5, outcomes


def test_fuzzed_model_file_bytes_are_refused_unless_only_layout_changed(ec, good, tmp_path_factory):
    raw = _signed(ec, good).encode()
    d = tmp_path_factory.mktemp("fuzz_bytes")

    @settings(max_examples=40, deadline=None, database=None, derandomize=True)
    @given(cut=st.integers(0, len(raw) - 1), flips=st.lists(st.tuples(st.integers(0, len(raw) - 1),
                                                                       st.integers(1, 255)), min_size=1, max_size=4))
    def check(cut, flips):
        b = bytearray(raw)
        for i, x in flips:
            b[i] ^= x
        p = d / "m.json"
        p.write_bytes(bytes(b[:cut]) if cut % 3 == 0 else bytes(b))
        try:
            payload = ec.load_model_file(str(p))
        except ec.ModelFileError as e:
            assert str(e).startswith("model file ")
            return
        assert payload == good["payload"]  # what changed was only layout (e.g. a space became a tab)

    check()


REALS = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, 0.5, -0.5, 3.5, 1e4, 1e30, -1e30])
ODD = st.sampled_from([None, "abc", True, 3, [1, 2], {"a": 1}, np.zeros(3, bool), np.zeros(3, np.complex64),
                       np.array(["1", "2", "3"]), np.zeros(3, "datetime64[s]"), np.zeros(3, np.int16),
                       np.zeros(3, object), np.zeros((3, 1)), np.zeros(4), np.longdouble("1e4000") * np.ones(3)])


@st.composite
def frames(draw, base):
    with np.errstate(over="ignore"):  # 1e30 as float16 is inf: a frame the runtime must refuse
        return _frame(draw, base)


def _frame(draw, base):
    f = {k: np.array(v) for k, v in base.items()}
    for name in ("attitude", "pose", "goal"):
        kind = draw(st.sampled_from(["keep"] * 6 + ["reals", "odd", "list", "missing"]))
        if kind == "reals":
            f[name] = np.array(draw(st.lists(REALS, min_size=3, max_size=3)), draw(st.sampled_from(
                [np.float16, np.float32, np.float64])))
        elif kind == "odd":
            f[name] = draw(ODD)
        elif kind == "list":
            f[name] = [draw(REALS | st.integers(-5, 5) | st.booleans()) for _ in range(3)]
        elif kind == "missing":
            del f[name]
    kind = draw(st.sampled_from(["keep", "pixels", "odd", "float64"]))
    if kind == "pixels":
        r = f["range"].copy()
        for _ in range(draw(st.integers(1, 5))):
            r[draw(st.integers(0, 143)), draw(st.integers(0, 175))] = draw(REALS)
        f["range"] = r
    elif kind == "odd":
        f["range"] = draw(ODD)
    elif kind == "float64":
        f["range"] = f["range"].astype(np.float64)
    return f


def test_fuzzed_frames_act_or_raise_frame_error(ec, frame):
    ctl = ec.Controller.load()
    outcomes = {"acted": 0, "refused": 0}

    @settings(max_examples=150, deadline=None, database=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow])
    @given(f=frames(frame))
    def check(f):
        ctl.reset()
        try:
            d = ctl.act(f, explain=False)
        except ec.FrameError as e:
            assert str(e).startswith("frame.") and "\n" not in str(e)
            outcomes["refused"] += 1
            return
        outcomes["acted"] += 1
        assert 0 <= d.action < 8 and np.all(np.isfinite(d.proba)) and math.isclose(d.proba.sum(), 1.0)

    check()
    assert outcomes["refused"] > 30 and outcomes["acted"] > 10, outcomes
