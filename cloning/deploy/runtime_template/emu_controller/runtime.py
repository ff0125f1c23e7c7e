"""Onboard runtime: model file -> Controller; sensor frame -> Decision. numpy only.

Model file (JSON, ``model.json``)::

    {"schema": "emu-controller-model", "schema_version": 2 (a tree) or 3 (a network),
     "sha256": hex SHA-256 of the canonical JSON of {"schema", "schema_version", "payload"},
     "payload": {"extractor", "learner", "n_classes", "class_names",
                 "feature_spec": {extractor, version, features: [{name, unit, description}], settings},
                 "sensor_params", "robot_params", "stuck": {enabled, capacity, radius,
                 heading_tol_deg, pf, n_actions}, "provenance",
                 and the model, of one of two kinds (`model_kind`):
                 "tree" (tree.tree_to_dict) with "missing" and "leaf_estimate"; or
                 "mlp" (policy_net.net_to_dict: hidden sizes, mean, scale, layers' W and b
                 as base64 of little-endian float32 bytes)}}

A tree's file is version 2 (as before version 3 existed, so its bytes and hash are those of
older exports); a network's is version 3, which a runtime of before refuses by its version.
P(a|s) is the tree's leaf distribution (`tree.predict_proba`) or the network's softmax
(`policy_net.net_proba`: inputs standardised with a missing indicator, ReLU layers); the
Robot Stuck rule then acts on it alike.

Canonical JSON: ``json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)``
encoded as UTF-8. Loading refuses (``ModelFileError``, naming the file and what is wrong)
a file that is not complete JSON (truncated), whose checksum does not match (corrupt),
whose schema or schema version differs, or whose feature spec does not match this
package's feature code (extractor version, feature names); and, since a checksum only
proves the file is as written, every field is checked too (:func:`check_payload`): types,
the tree's structure (feature indices, children, no cycles, class distributions) or the
network's (shapes for the feature spec's d and 8 classes, finite values), the sensor, robot
and stuck settings in range. ``Controller(payload)`` runs the same checks.
Frames are checked at every cycle (:meth:`Controller.act`; ``FrameError`` naming the field).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import features as F
from . import policy_net as N
from . import sensors as S
from . import stuck as ST
from . import tree as T
from . import world_model as W

SCHEMA = "emu-controller-model"
SCHEMA_VERSION = 3  # the newest: 3 added the "mlp" kind; a tree is still written as version 2
# Version 1 files (no "leaf_estimate": their leaves hold training counts) are read with the
# behaviour they were exported with: the evaluator and the stuck rule are the same.
READABLE_VERSIONS = (1, 2, 3)
MODEL_KINDS = {"tree": 1, "mlp": 3}  # the payload field of each model kind -> the first version holding it
LEAF_ESTIMATES = ("frequency", "laplace")
EXTRACTORS = F.EXTRACTORS


class ModelFileError(ValueError):
    """The model file cannot be used (truncated, corrupt, mismatched, or a field out of
    range); the message names the file and the field."""


class FrameError(ValueError):
    """A sensor frame is malformed (missing field, wrong dtype or shape, non-finite or
    implausible pose ...); the message names the field."""


# Frames (see Controller.act): positions and corridor edges within this many metres of the
# world origin (float32 keeps 1 mm there), headings within this many radians (about 160
# turns; an unwrapped yaw may grow), roll and pitch within +-pi.
POSITION_LIMIT_M = 1e4
ANGLE_LIMIT_RAD = 1e3
# Model files: the largest sensor image (pixels) and robot-relative grid (cells) accepted.
MAX_PIXELS = 1 << 20
MAX_GRID_CELLS = 1_000_000


def canonical_json(obj) -> bytes:
    """The bytes the checksum is computed over."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def checksum(doc: dict) -> str:
    """SHA-256 (hex) over the canonical JSON of the file's schema, schema_version and payload."""
    return hashlib.sha256(canonical_json({k: doc[k] for k in ("schema", "schema_version", "payload")})).hexdigest()


def model_path() -> str:
    """Path of the model file shipped inside this package."""
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "model.json")


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def feature_params_from_settings(d: dict) -> F.FeatureParams:
    """Rebuild :class:`features.FeatureParams` from a feature spec's ``settings``."""
    d = dict(d)
    world = W.WorldModelParams(**{k: _tuples(v) for k, v in d.pop("world").items()})
    regions = tuple(F.Region(**r) for r in d.pop("regions"))
    return F.FeatureParams(world=world, regions=regions, **d)


def _read_document(path: str) -> dict:
    """The model file's JSON object, its checksum and schema checked (ModelFileError)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise ModelFileError(f"model file {path!r}: cannot be read: {e}") from e
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError, too deep, too many digits
        raise ModelFileError(f"model file {path!r}: not complete JSON (truncated or damaged, "
                             f"{len(raw)} bytes): {e}") from e
    if not isinstance(doc, dict):
        raise ModelFileError(f"model file {path!r}: expected a JSON object, got {type(doc).__name__}")
    missing = [k for k in ("schema", "schema_version", "sha256", "payload") if k not in doc]
    if missing:
        raise ModelFileError(f"model file {path!r}: missing top-level field(s) {missing}")
    if doc["schema"] != SCHEMA:
        raise ModelFileError(f"model file {path!r}: schema {doc['schema']!r:.80}, expected {SCHEMA!r}")
    try:
        got = checksum(doc)
    except (TypeError, ValueError, RecursionError) as e:
        raise ModelFileError(f"model file {path!r}: payload cannot be serialised canonically: {e}") from e
    if got != doc["sha256"]:
        raise ModelFileError(f"model file {path!r}: checksum mismatch (file says sha256 {doc['sha256']!r:.80}, "
                             f"content has {got}): the file is corrupt or was edited")
    version = doc["schema_version"]
    if not isinstance(version, int) or isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise ModelFileError(f"model file {path!r}: schema_version {version!r:.80}, this runtime "
                             f"reads versions {list(READABLE_VERSIONS)}; export the model again with a matching emu")
    return doc


def load_model_file(path) -> dict:
    """Read and validate a model file; returns its payload. Raises ModelFileError naming
    the file and the field (:func:`check_payload` lists what is checked)."""
    path = os.fspath(path)
    doc = _read_document(path)
    p = doc["payload"]
    if doc["schema_version"] == 1 and isinstance(p, dict):
        p = {"leaf_estimate": "frequency", **p}
    if isinstance(p, dict) and doc["schema_version"] < MODEL_KINDS[model_kind(p)]:
        raise ModelFileError(f"model file {path!r}: schema_version {doc['schema_version']} cannot hold a "
                             f"{model_kind(p)!r} model (version {MODEL_KINDS[model_kind(p)]} or later)")
    try:
        check_payload(p)
    except ModelFileError as e:
        raise ModelFileError(f"model file {path!r}: {e}") from None
    return p


# --------------------------------------------------------------------------- payload checks


@dataclass(frozen=True)
class _Num:
    """A number of a model file (or numbers: ``shape`` () one, (3,) three, (None, 2) one or
    more pairs) in [lo, hi] (lo excluded when ``lo_open``); ``integer``: JSON integers only."""

    lo: float
    hi: float
    lo_open: bool = False
    integer: bool = False
    shape: tuple = ()


def _pos(hi: float) -> _Num:
    return _Num(0.0, hi, lo_open=True)


def _int(lo: int, hi: int, shape: tuple = ()) -> _Num:
    return _Num(lo, hi, integer=True, shape=shape)


_SENSOR = {  # SensorParams (sensors.py): what the imager and the trackers are
    "mount": _Num(-10.0, 10.0, shape=(3,)), "tilt_deg": _Num(-90.0, 90.0), "width": _int(1, 4096),
    "height": _int(1, 4096), "hfov_deg": _Num(0.0, 170.0, lo_open=True), "vfov_deg": _Num(0.0, 170.0, lo_open=True),
    "max_range": _pos(1000.0), "min_range": _Num(0.0, 1000.0), "range_sigma_abs": _Num(0.0, 10.0),
    "range_sigma_rel": _Num(0.0, 1.0), "albedo": _Num(0.0, 1.0), "ref_range": _pos(1000.0),
    "reflect_sigma": _Num(0.0, 1.0), "attitude_sigma_deg": _Num(0.0, 180.0, shape=(3,)),
    "tracker_sigma_xy": _Num(0.0, 10.0), "tracker_sigma_yaw_deg": _Num(0.0, 180.0),
    "march_steps": _int(1, 100_000), "bisect_steps": _int(0, 64),
}
_ROBOT = {  # emu_mjx RobotParams (not shipped: the controller does not simulate the robot)
    "chassis_size": _Num(0.0, 10.0, lo_open=True, shape=(3,)), "chassis_mass": _pos(1e4), "wheel_radius": _pos(10.0),
    "wheel_width": _pos(10.0), "wheel_mass": _pos(1e4), "wheelbase": _pos(10.0), "track": _pos(10.0),
    "axle_height": _Num(-10.0, 10.0), "belly_spheres": _Num(-10.0, 10.0, shape=(None, 2)), "belly_radius": _pos(10.0),
    "max_wheel_speed": _pos(1e4), "motor_torque": _pos(1e4), "wheel_armature": _pos(1e3), "friction": _pos(100.0),
    "sensor_pole_height": _Num(-10.0, 10.0), "sensor_pole_x": _Num(-10.0, 10.0), "sensor_tilt": _Num(-np.pi, np.pi),
}
_STUCK = {  # stuck.StuckParams, and whether the rule is on
    "enabled": bool, "capacity": _int(1, 100_000), "radius": _pos(10.0), "heading_tol_deg": _pos(180.0),
    "pf": _pos(1.0), "n_actions": _int(ST.N_ACTIONS, ST.N_ACTIONS),
}
_WORLD = {  # world_model.WorldModelParams
    "world_cell": _pos(1.0), "window": _int(8, 4096), "grid_cell": _pos(1.0), "grid_x": _Num(-10.0, 10.0, shape=(2,)),
    "grid_y": _Num(-10.0, 10.0, shape=(2,)), "base_height": _Num(-10.0, 10.0), "ray_stride": _int(1, 64, (2,)),
    "max_jump_xy": _pos(1000.0), "max_jump_yaw_deg": _pos(360.0), "min_overlap": _int(0, 1_000_000),
    "wall_deg": _pos(90.0),
}
_REGION = {"name": str, "set": ("A", "B"), "x0": _Num(-10.0, 10.0), "x1": _Num(-10.0, 10.0),
           "y0": _Num(-10.0, 10.0), "y1": _Num(-10.0, 10.0)}
# The robot's atomic actions in class order (emu_mjx.robot.ACTION_NAMES, which a test holds
# equal): a model's class names must be these, so that a re-signed file whose names were
# swapped (forward <-> backward) is refused instead of driving the robot the wrong way.
ACTION_NAMES = ("forward_left", "forward", "forward_right", "spin_left", "spin_right", "backward_left", "backward",
                "backward_right")
MAX_RULE_PATHS = 3  # a Decision's rules_fired: the heaviest paths only (their text costs ~3 us a condition)
_PAYLOAD_KEYS = ("extractor", "missing", "leaf_estimate", "learner", "n_classes", "class_names", "feature_spec",
                 "sensor_params", "robot_params", "tree", "stuck", "provenance")  # a tree's
_KIND_KEYS = {"tree": _PAYLOAD_KEYS,  # each kind's payload fields: the network has no leaves, no missing mode
              "mlp": tuple(k for k in _PAYLOAD_KEYS if k not in ("missing", "leaf_estimate", "tree")) + ("mlp",)}


def model_kind(p: dict) -> str:
    """The kind of model a payload holds: "mlp" where it has an "mlp" field, else "tree"."""
    return "mlp" if "mlp" in p else "tree"


def _numbers(v, shape: tuple, integer: bool, name: str) -> np.ndarray:
    """JSON numbers nested as ``shape`` -> float64 array, else ModelFileError naming the entry."""
    if not shape:
        if isinstance(v, bool) or not isinstance(v, int if integer else (int, float)):
            raise ModelFileError(f"{name}: expected {'an integer' if integer else 'a number'}, got {v!r:.60}")
        try:
            return np.asarray(float(v))
        except OverflowError:
            raise ModelFileError(f"{name}: {v!r:.60} is out of range") from None
    n = shape[0]
    if not isinstance(v, list) or (len(v) != n if n is not None else not v):
        want = f"a list of {n}" if n is not None else "a non-empty list"
        raise ModelFileError(f"{name}: expected {want}, got {v!r:.60}")
    return np.stack([_numbers(x, shape[1:], integer, f"{name}[{i}]") for i, x in enumerate(v)])


def _check_number(v, spec: _Num, name: str) -> None:
    a = _numbers(v, spec.shape, spec.integer, name)
    if not np.all(((a > spec.lo) if spec.lo_open else (a >= spec.lo)) & (a <= spec.hi)):
        kind = "integers" if spec.integer else "numbers"
        raise ModelFileError(f"{name}: expected {kind} in {'(' if spec.lo_open else '['}{spec.lo:g}, {spec.hi:g}], "
                             f"got {v!r:.80}")


def _check_fields(d, schema: dict, name: str) -> None:
    """``d`` is an object with exactly ``schema``'s keys, each value what its entry says:
    a `_Num`, ``bool`` / ``str`` (that type), a tuple (one of those values) or a checker
    function ``(value, name)``."""
    if not isinstance(d, dict):
        raise ModelFileError(f"{name}: expected a JSON object, got {type(d).__name__}")
    missing, unknown = sorted(set(schema) - set(d)), sorted(set(d) - set(schema))
    if missing or unknown:
        raise ModelFileError(f"{name}: " + "; ".join(
            ([f"missing field(s) {missing}"] if missing else []) + ([f"unknown field(s) {unknown}"] if unknown else [])))
    for k, spec in schema.items():
        v, where = d[k], f"{name}.{k}"
        if isinstance(spec, _Num):
            _check_number(v, spec, where)
        elif spec in (bool, str):
            if not isinstance(v, spec):
                raise ModelFileError(f"{where}: expected a {spec.__name__}, got {v!r:.60}")
        elif isinstance(spec, tuple):
            if not isinstance(v, str) or v not in spec:
                raise ModelFileError(f"{where}: expected one of {list(spec)}, got {v!r:.60}")
        else:
            spec(v, where)


def _check_span(v, name: str) -> None:
    if not v[0] < v[1]:
        raise ModelFileError(f"{name}: expected (low, high) with low < high, got {v}")


def _check_regions(v, name: str) -> None:
    if not isinstance(v, list) or not v:
        raise ModelFileError(f"{name}: expected a non-empty list of regions, got {v!r:.60}")
    for i, r in enumerate(v):
        _check_fields(r, _REGION, f"{name}[{i}]")
        _check_span((r["x0"], r["x1"]), f"{name}[{i}].x0/x1")
        _check_span((r["y0"], r["y1"]), f"{name}[{i}].y0/y1")


def _check_world(v, name: str) -> None:
    _check_fields(v, _WORLD, name)
    _check_span(v["grid_x"], f"{name}.grid_x")
    _check_span(v["grid_y"], f"{name}.grid_y")
    cells = ((v["grid_x"][1] - v["grid_x"][0]) / v["grid_cell"]) * ((v["grid_y"][1] - v["grid_y"][0]) / v["grid_cell"])
    if cells > MAX_GRID_CELLS:
        raise ModelFileError(f"{name}: the robot grid has {cells:.3g} cells, at most {MAX_GRID_CELLS} are accepted")


_SETTINGS = {"bp_cell": _pos(1.0), "pd_cell": _pos(1.0), "min_coverage": _Num(0.0, 1.0), "dev_quantum": _pos(1.0),
             "regions": _check_regions, "world": _check_world}


def _check_feature_spec(p: dict) -> tuple:
    """payload.feature_spec against this package's extractor code; returns (FeatureParams, names)."""
    ext, spec = p["extractor"], p["feature_spec"]
    if not isinstance(spec, dict) or not isinstance(spec.get("features"), list) or "settings" not in spec:
        raise ModelFileError("payload.feature_spec: expected an object with 'extractor', 'version', 'features' "
                             "(a list) and 'settings'")
    version, spec_fn = EXTRACTORS[ext].version, EXTRACTORS[ext].spec
    if spec.get("extractor") != ext or spec.get("version") != version:
        raise ModelFileError(f"feature spec {spec.get('extractor')!r:.60} version {spec.get('version')!r:.60}, "
                             f"but this package computes {ext!r} version {version!r}")
    _check_fields(spec["settings"], _SETTINGS, "payload.feature_spec.settings")
    try:
        params = feature_params_from_settings(spec["settings"])
        mine = spec_fn(params)
    except (TypeError, ValueError, KeyError, AttributeError, ZeroDivisionError, OverflowError) as e:
        raise ModelFileError(f"payload.feature_spec.settings: feature settings do not fit this package: {e}") from e
    names = []
    for i, f in enumerate(spec["features"]):
        if not isinstance(f, dict) or not isinstance(f.get("name"), str):
            raise ModelFileError(f"payload.feature_spec.features[{i}]: expected an object with a 'name', got {f!r:.60}")
        names.append(f["name"])
    if list(mine.names) != names:
        bad = next((i for i, (a, b) in enumerate(zip(mine.names, names)) if a != b), min(len(mine), len(names)))
        raise ModelFileError(f"feature spec mismatch: {len(names)} features, this package "
                             f"computes {len(mine)}; first difference at index {bad}")
    return params, tuple(names)


def _check_kinds(p: dict) -> None:
    """The payload's fields (those of its kind) exist, and its names (extractor, modes,
    classes) are known."""
    keys = _KIND_KEYS[model_kind(p)]
    missing, unknown = sorted(set(keys) - set(p)), sorted(set(p) - set(keys))
    if missing or unknown:
        raise ModelFileError("payload: " + "; ".join(
            ([f"missing field(s) {missing}"] if missing else []) + ([f"unknown field(s) {unknown}"] if unknown else [])))
    tree = model_kind(p) == "tree"
    if tree and p["leaf_estimate"] not in LEAF_ESTIMATES:
        raise ModelFileError(f"leaf_estimate {p['leaf_estimate']!r:.60}, expected one of {list(LEAF_ESTIMATES)}")
    if not isinstance(p["extractor"], str) or p["extractor"] not in EXTRACTORS:
        raise ModelFileError(f"unknown extractor {p['extractor']!r:.60}; expected one of {sorted(EXTRACTORS)}")
    if tree and (not isinstance(p["missing"], str) or p["missing"] not in ("fractional", "one_side")):
        raise ModelFileError(f"missing mode {p['missing']!r:.60}, expected 'fractional' or 'one_side'")
    n, names = p["n_classes"], p["class_names"]
    if isinstance(n, bool) or n != ST.N_ACTIONS or not isinstance(n, int):
        raise ModelFileError(f"payload.n_classes: expected {ST.N_ACTIONS} (the robot's atomic actions), got {n!r:.60}")
    if (not isinstance(names, list) or len(names) != n or not all(isinstance(c, str) and c for c in names)
            or len(set(names)) != n):
        raise ModelFileError(f"payload.class_names: expected {n} different non-empty names, got {names!r:.120}")
    if tuple(names) != ACTION_NAMES:
        raise ModelFileError(f"payload.class_names: expected the robot's atomic actions in order {list(ACTION_NAMES)}, "
                             f"got {names!r:.200}")
    for k in ("learner", "provenance"):
        if not isinstance(p[k], dict):
            raise ModelFileError(f"payload.{k}: expected a JSON object, got {type(p[k]).__name__}")


def _check_tree(p: dict, names: tuple) -> T.Tree:
    try:
        tree = T.check_tree(T.tree_from_dict(p["tree"]), n_features=len(names), n_classes=p["n_classes"])
    except ValueError as e:
        raise ModelFileError(f"payload.tree: {e}") from e
    for name, want in (("feature_names", names), ("class_names", tuple(p["class_names"]))):
        got = getattr(tree, name)
        if got is not None and tuple(got) != want:
            raise ModelFileError(f"payload.tree.{name}: differ from the payload's (feature spec / class_names)")
    return tree


def _check_net(p: dict, names: tuple) -> N.PolicyNet:
    """payload.mlp: a network of the feature spec's d inputs and n_classes outputs."""
    try:
        return N.net_from_dict(p["mlp"], len(names), p["n_classes"], "payload.mlp")
    except ValueError as e:
        raise ModelFileError(str(e)) from e


class _Parts(NamedTuple):
    """What a checked payload builds: the model (the tree, or the network: the other is
    None), feature, sensor and stuck settings."""

    tree: T.Tree | None
    feature_params: F.FeatureParams
    sensor_params: S.SensorParams
    stuck_params: ST.StuckParams
    stuck_enabled: bool
    net: N.PolicyNet | None = None


def check_payload(p) -> _Parts:
    """Validate a model file's payload; raises ModelFileError naming the field.

    Checked: the payload is an object with exactly the fields of its kind (module
    docstring); extractor known, and for a tree its missing mode and leaf estimate;
    ``n_classes`` = 8 with 8 distinct class names; the feature spec is this package's
    (extractor version, names) and its settings are in range (grid and window sizes
    bounded); the tree is structurally sound (`tree.check_tree`: shapes, feature indices
    against the spec, children in range, no cycles or self loops, 8 classes, leaf
    distributions finite, >= 0, summing to 1), or the network is (`policy_net.net_from_dict`:
    float32 arrays of shapes 2 d -> hidden -> 8 for the spec's d, exact byte counts, finite
    values, scale > 0, at most `policy_net.MAX_WEIGHTS` weights);
    ``sensor_params``, ``robot_params`` and ``stuck`` have exactly their fields, each in
    range (e.g. image 1..4096 pixels a side, 0 < pf <= 1, n_actions = 8).
    """
    if not isinstance(p, dict):
        raise ModelFileError(f"payload: expected a JSON object, got {type(p).__name__}")
    _check_kinds(p)
    params, names = _check_feature_spec(p)
    tree, net = (_check_tree(p, names), None) if model_kind(p) == "tree" else (None, _check_net(p, names))
    _check_fields(p["sensor_params"], _SENSOR, "payload.sensor_params")
    sp = p["sensor_params"]
    if not sp["min_range"] < sp["max_range"]:
        raise ModelFileError(f"payload.sensor_params.min_range: expected < max_range {sp['max_range']}, "
                             f"got {sp['min_range']}")
    if sp["width"] * sp["height"] > MAX_PIXELS:
        raise ModelFileError(f"payload.sensor_params.width/height: at most {MAX_PIXELS} pixels, "
                             f"got {sp['width']} x {sp['height']}")
    _check_fields(p["robot_params"], _ROBOT, "payload.robot_params")
    _check_fields(p["stuck"], _STUCK, "payload.stuck")
    st = {k: v for k, v in p["stuck"].items() if k != "enabled"}
    try:
        stuck = ST.StuckParams(**st)
        sensor = S.SensorParams(**{k: _tuples(v) for k, v in sp.items()})
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"payload.stuck / sensor_params: {e}") from e
    return _Parts(tree, params, sensor, stuck, bool(p["stuck"]["enabled"]), net)


class _Frame(NamedTuple):
    range: np.ndarray
    attitude: np.ndarray
    pose: np.ndarray
    goal: np.ndarray


@dataclass(frozen=True)
class Decision:
    """One control decision (each field's ``metadata["doc"]`` says what it holds: the
    package's README lists them from there).

    action: int in [0, 8). action_name: its name. proba: (8,) P(a|s) from the model (the
    tree's leaves or the network's softmax). penalty: (8,) Robot Stuck penalty pf^n_a
    (ones when the rule is off).
    rules_fired: the tree paths that decided (see tree.decision_path_rules), heaviest first,
      at most `MAX_RULE_PATHS` of them; always [] for a network (it has no rules).
    features: (d,) float32 the feature vector (NaN = unknown). flags: world-model flags.
    """

    action: int = field(metadata={"doc": "the atomic action to run, its index in the action table (0..7)"})
    action_name: str = field(metadata={"doc": "that action's name (the action table's)"})
    proba: np.ndarray = field(metadata={"doc": "(8,) float64, P(a|s) of every action in table order from the "
                                               "model (a tree's leaves, or a network's softmax); sums to 1"})
    penalty: np.ndarray = field(metadata={"doc": "(8,) float64, the Robot Stuck penalty pf^n_a of every action "
                                                 "(n_a: tries of action a at this pose); all 1 with the rule off "
                                                 "or at a new pose. action = argmax(proba * penalty), first on ties"})
    rules_fired: list = field(metadata={"doc": "the tree paths that decided, heaviest first (at most "
                                               f"{MAX_RULE_PATHS}): dicts {{leaf, weight, conditions (the "
                                               "path's tests as text), class, class_weights}; [] with "
                                               "explain=False, and always [] for a network (no rules)"})
    features: np.ndarray = field(metadata={"doc": "(d,) float32, the feature vector the model read (NaN = "
                                                  "unknown); all NaN for a dropped frame"})
    flags: int = field(default=0, metadata={"doc": "world-model flags of this frame: 4 = the pose jumped, the "
                                                   "map restarted from this frame; else 0 (0 from decide()). The "
                                                   "world model's bits 1 and 2 (bad range, bad pose: frame dropped) "
                                                   "do not occur here: act raises FrameError for those frames"})


class Controller:
    """The onboard controller: world model + feature extractor + model (a tree or a network:
    ``kind``, "tree" or "mlp"; ``tree`` / ``net``, the other None) + Robot Stuck rule.

    Stateful wrapper around the pure functions (the fused world store and the stuck memory
    live on the instance); :meth:`reset` starts both afresh (new run).
    """

    def __init__(self, payload: dict):
        parts = check_payload(payload)  # ModelFileError naming the field
        self.payload = payload
        self.extractor = payload["extractor"]
        self.kind = model_kind(payload)
        self.missing = payload.get("missing")  # a tree's (None for a network)
        self.leaf_estimate = payload.get("leaf_estimate", "frequency") if self.kind == "tree" else None
        self.tree = parts.tree  # keeps its derived arrays (tree.Tree); None for a network
        self.net = parts.net  # policy_net.PolicyNet; None for a tree
        self.n_features = len(payload["feature_spec"]["features"])
        self.class_names = tuple(payload["class_names"])
        self.feature_params = parts.feature_params
        self.sensor_params = parts.sensor_params
        self.camera = W.Camera(*S.camera_arrays(self.sensor_params))
        self.stuck_enabled = parts.stuck_enabled
        self.stuck_params = parts.stuck_params
        self._extract = EXTRACTORS[self.extractor].extract
        self.reset()

    @classmethod
    def load(cls, path=None) -> "Controller":
        """Load and validate a model file (default: the one in this package)."""
        return cls(load_model_file(model_path() if path is None else path))

    def reset(self) -> None:
        self.world = W.init_state(self.feature_params.world, np)
        self.memory = ST.stuck_init(self.stuck_params.capacity, np, self.stuck_params.n_actions)

    # ------------------------------------------------------------------ decisions

    def proba(self, X) -> np.ndarray:
        """P(a|s) for feature rows X (n, d) (NaN = unknown): (n, 8) float64, rows sum to 1. A
        network refuses infinite values (FrameError), as `MLPPolicy.predict_proba` does, and
        values so large that its float32 arithmetic overflows."""
        X = _real_array(X, "features", np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise FrameError(f"features: expected shape (n, {self.n_features}), got {X.shape}")
        if self.net is not None:
            if np.isinf(X).any():  # a tree orders inf; a network's arithmetic would give NaN
                raise FrameError("features: infinite values are not allowed (NaN = unknown)")
            with np.errstate(over="ignore", invalid="ignore"):
                p = N.net_proba(self.net, X)
            if not np.all(np.isfinite(p)):
                raise FrameError(f"features: the network overflowed on values up to {np.nanmax(np.abs(X)):.3g} "
                                 "(far outside the features' ranges)")
            return p
        p = np.asarray(T.predict_proba(self.tree, X, np, self.missing), np.float64)
        s = p.sum(axis=1, keepdims=True)
        return np.where(s > 0, p / np.where(s > 0, s, 1.0), 1.0 / p.shape[1])

    def decide(self, x, pose=None, explain: bool = True) -> Decision:
        """Decision for one feature vector ``x`` (d,). With ``pose`` (x, y, yaw) and the rule on,
        the Robot Stuck penalty applies and the memory is updated; without, argmax P(a|s).
        ``rules_fired``: the tree's paths with ``explain``; [] for a network."""
        x = _real_array(x, "features", np.float32)
        if x.shape != (self.n_features,):
            raise FrameError(f"features: expected shape ({self.n_features},), got {x.shape}")
        if pose is not None:
            pose = _real_array(pose, "pose", np.float32)
            if pose.shape != (3,):
                raise FrameError(f"pose: expected shape (3,) (x m, y m, yaw rad), got {pose.shape}")
        proba = self.proba(x[None, :])[0]
        if pose is not None and self.stuck_enabled:
            a, pen, self.memory = ST.stuck_act(self.memory, pose, proba, np, self.stuck_params)
            a, pen = int(a), np.asarray(pen, np.float64)
        else:
            pen = np.ones_like(proba)
            a = int(np.argmax(proba))
        rules = T.decision_path_rules(self.tree, x.astype(np.float64), missing=self.missing,
                                      max_paths=MAX_RULE_PATHS) if explain and self.tree is not None else []
        return Decision(a, self.class_names[a], proba, pen, rules, x)

    def features(self, frame):
        """Fuse ``frame`` into the world model and return its feature vector (d,) float32."""
        return self._features(self._check(frame))

    def _features(self, fr: "_Frame"):
        # features.step computes both extractors; the robot needs one. Same functions,
        # same order, same dropped-frame rule as features.step (tested against it).
        fp = self.feature_params
        self.world = W.update(self.world, fr, self.camera, fp.world, np)
        grid = W.robot_grid(self.world, fp.world, np)
        x = self._extract(grid, fr, fp, np)
        if self.world.flags & (W.FLAG_BAD_RANGE | W.FLAG_BAD_POSE):
            x = np.full_like(x, np.nan)
        return x

    def act(self, frame, explain: bool = True) -> Decision:
        """One control cycle for a sensor frame with fields ``range`` (H, W) m (NaN = no return),
        ``attitude`` (3,) rad, ``pose`` (3,) (x m, y m, yaw rad), ``goal`` (3,) (corridor y_min,
        y_max m, desired heading rad). A NamedTuple, object or mapping with those fields.

        Each field must be real numbers: a floating-point array, or (nested) lists of Python
        numbers; bool, integer arrays, complex, strings, objects and datetimes are refused.
        ``range``: NaN or 0 .. max_range; ``attitude``: finite, roll and pitch within +-pi,
        yaw within +-``ANGLE_LIMIT_RAD``; ``pose``: finite, x and y within
        +-``POSITION_LIMIT_M``, yaw within +-``ANGLE_LIMIT_RAD``; ``goal``: finite, y_min <=
        y_max, both within +-``POSITION_LIMIT_M``, heading within +-``ANGLE_LIMIT_RAD``.
        Raises FrameError naming the bad field."""
        fr = self._check(frame)
        x = self._features(fr)
        d = self.decide(x, pose=fr.pose, explain=explain)
        return Decision(d.action, d.action_name, d.proba, d.penalty, d.rules_fired, d.features,
                        int(self.world.flags))

    def _check(self, frame) -> _Frame:
        vals = {}
        for name in _Frame._fields:
            v = frame.get(name) if isinstance(frame, Mapping) else getattr(frame, name, None)
            if v is None:
                raise FrameError(f"frame.{name} is missing (a frame needs {list(_Frame._fields)})")
            vals[name] = _real_array(v, f"frame.{name}")
        fr = _Frame(**vals)
        try:
            W.check_frame(fr, self.camera, None, self.feature_params.world)
        except ValueError as e:
            raise FrameError(str(e)) from e
        _check_magnitudes(fr)  # so every value fits float32
        return _Frame(*(np.asarray(a, np.float32) for a in fr))


def _real_array(v, name: str, dtype=None) -> np.ndarray:
    """``v`` as an array of ``dtype`` (None: its own floating dtype) if it holds real numbers:
    a floating-point array, or (nested) lists / tuples of Python numbers; anything else
    (bool, integer arrays, complex, str, object, datetime) raises FrameError naming ``name``."""
    try:
        a = np.asarray(v)
        if isinstance(v, (list, tuple)) and a.dtype.kind in "iuf":  # Python numbers, but not bools
            flat = np.asarray(v, dtype=object).reshape(-1)
            if any(isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.floating)) for x in flat):
                raise FrameError(f"{name}: expected real numbers, got a {type(v).__name__} holding a non-number")
            a = a.astype(np.float64)
        elif a.dtype.kind != "f":
            raise FrameError(f"{name}: expected real numbers (a floating-point array), got dtype {a.dtype}")
    except FrameError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise FrameError(f"{name}: not a numeric array: {e}") from e
    with np.errstate(over="ignore"):  # beyond the dtype's range: inf, which the range checks refuse
        return a if dtype is None else np.asarray(a, dtype)


def _check_magnitudes(fr: _Frame) -> None:
    """Plausible magnitudes of a frame whose shapes and finiteness were checked (FrameError)."""
    (roll, pitch, yaw), (x, y, heading), (y_min, y_max, goal_heading) = fr.attitude.tolist(), fr.pose.tolist(), \
        fr.goal.tolist()
    if max(abs(roll), abs(pitch)) > np.pi or abs(yaw) > ANGLE_LIMIT_RAD:
        raise FrameError(f"frame.attitude: expected roll, pitch within +-pi and yaw within +-{ANGLE_LIMIT_RAD:g} rad, "
                         f"got {[roll, pitch, yaw]}")
    if max(abs(x), abs(y)) > POSITION_LIMIT_M or abs(heading) > ANGLE_LIMIT_RAD:
        raise FrameError(f"frame.pose: expected x, y within +-{POSITION_LIMIT_M:g} m and yaw within "
                         f"+-{ANGLE_LIMIT_RAD:g} rad, got {[x, y, heading]}")
    if max(abs(y_min), abs(y_max)) > POSITION_LIMIT_M or abs(goal_heading) > ANGLE_LIMIT_RAD:
        raise FrameError(f"frame.goal: expected y_min, y_max within +-{POSITION_LIMIT_M:g} m and a heading within "
                         f"+-{ANGLE_LIMIT_RAD:g} rad, got {[y_min, y_max, goal_heading]}")
    if not y_min <= y_max:
        raise FrameError(f"frame.goal: expected y_min <= y_max (the corridor's edges), got {[y_min, y_max, goal_heading]}")
