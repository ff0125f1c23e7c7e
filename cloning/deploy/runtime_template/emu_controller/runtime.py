"""Onboard runtime: model file -> Controller; sensor frame -> Decision. numpy only.

Model file (JSON, ``model.json``)::

    {"schema": "emu-controller-model", "schema_version": 2,
     "sha256": hex SHA-256 of the canonical JSON of {"schema", "schema_version", "payload"},
     "payload": {"extractor", "missing", "leaf_estimate", "learner", "n_classes", "class_names",
                 "feature_spec": {extractor, version, features: [{name, unit, description}], settings},
                 "sensor_params", "robot_params", "tree", "stuck": {enabled, capacity, radius,
                 heading_tol_deg, pf, n_actions}, "provenance"}}

Canonical JSON: ``json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)``
encoded as UTF-8. Loading refuses (``ModelFileError``, naming what is wrong) a file that
is not complete JSON (truncated), whose checksum does not match (corrupt), whose schema
or schema version differs, or whose feature spec does not match this package's feature
code (extractor version, feature names).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import features as F
from . import sensors as S
from . import stuck as ST
from . import tree as T
from . import world_model as W

SCHEMA = "emu-controller-model"
SCHEMA_VERSION = 2
# Version 1 files (no "leaf_estimate": their leaves hold training counts) are read with the
# behaviour they were exported with: the evaluator and the stuck rule are the same.
READABLE_VERSIONS = (1, 2)
LEAF_ESTIMATES = ("frequency", "laplace")
EXTRACTORS = F.EXTRACTORS


class ModelFileError(ValueError):
    """The model file cannot be used (truncated, corrupt, mismatched)."""


class FrameError(ValueError):
    """A sensor frame is malformed (missing field, wrong shape, non-finite pose ...)."""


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


def load_model_file(path) -> dict:
    """Read and validate a model file; returns its payload. Raises ModelFileError."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise ModelFileError(f"model file {path!r}: cannot be read: {e}") from e
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFileError(f"model file {path!r}: not complete JSON (truncated or damaged, "
                             f"{len(raw)} bytes): {e}") from e
    if not isinstance(doc, dict):
        raise ModelFileError(f"model file {path!r}: expected a JSON object, got {type(doc).__name__}")
    missing = [k for k in ("schema", "schema_version", "sha256", "payload") if k not in doc]
    if missing:
        raise ModelFileError(f"model file {path!r}: missing top-level field(s) {missing}")
    if doc["schema"] != SCHEMA:
        raise ModelFileError(f"model file {path!r}: schema {doc['schema']!r}, expected {SCHEMA!r}")
    try:
        got = checksum(doc)
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"model file {path!r}: payload cannot be serialised canonically: {e}") from e
    if got != doc["sha256"]:
        raise ModelFileError(f"model file {path!r}: checksum mismatch (file says sha256 {doc['sha256']}, "
                             f"content has {got}): the file is corrupt or was edited")
    if doc["schema_version"] not in READABLE_VERSIONS:
        raise ModelFileError(f"model file {path!r}: schema_version {doc['schema_version']!r}, this runtime "
                             f"reads versions {list(READABLE_VERSIONS)}; export the model again with a matching emu")
    p = dict(doc["payload"])
    if doc["schema_version"] == 1:
        p.setdefault("leaf_estimate", "frequency")
    if p.get("leaf_estimate") not in LEAF_ESTIMATES:
        raise ModelFileError(f"model file {path!r}: leaf_estimate {p.get('leaf_estimate')!r}, expected one of "
                             f"{list(LEAF_ESTIMATES)}")
    ext = p.get("extractor")
    if ext not in EXTRACTORS:
        raise ModelFileError(f"model file {path!r}: unknown extractor {ext!r}; expected one of {sorted(EXTRACTORS)}")
    version, spec_fn = EXTRACTORS[ext].version, EXTRACTORS[ext].spec
    spec = p["feature_spec"]
    if spec.get("extractor") != ext or spec.get("version") != version:
        raise ModelFileError(f"model file {path!r}: feature spec {spec.get('extractor')!r} version "
                             f"{spec.get('version')!r}, but this package computes {ext!r} version {version!r}")
    try:
        mine = spec_fn(feature_params_from_settings(spec["settings"]))
    except (TypeError, ValueError, KeyError) as e:
        raise ModelFileError(f"model file {path!r}: feature settings do not fit this package: {e}") from e
    names = [f["name"] for f in spec["features"]]
    if list(mine.names) != names:
        bad = next((i for i, (a, b) in enumerate(zip(mine.names, names)) if a != b), min(len(mine), len(names)))
        raise ModelFileError(f"model file {path!r}: feature spec mismatch: {len(names)} features, this package "
                             f"computes {len(mine)}; first difference at index {bad}")
    if p["tree"]["n_features"] != len(names):
        raise ModelFileError(f"model file {path!r}: tree has {p['tree']['n_features']} features, spec {len(names)}")
    if p.get("missing") not in ("fractional", "one_side"):
        raise ModelFileError(f"model file {path!r}: missing mode {p.get('missing')!r}")
    return p


class _Frame(NamedTuple):
    range: np.ndarray
    attitude: np.ndarray
    pose: np.ndarray
    goal: np.ndarray


@dataclass(frozen=True)
class Decision:
    """One control decision.

    action: int in [0, 8). action_name: its name. proba: (8,) P(a|s) from the tree.
    penalty: (8,) Robot Stuck penalty pf^n_a (ones when the rule is off).
    rules_fired: the tree paths that decided (see tree.decision_path_rules), heaviest first.
    features: (d,) float32 the feature vector (NaN = unknown). flags: world-model flags.
    """

    action: int
    action_name: str
    proba: np.ndarray
    penalty: np.ndarray
    rules_fired: list
    features: np.ndarray
    flags: int = 0


class Controller:
    """The onboard controller: world model + feature extractor + tree + Robot Stuck rule.

    Stateful wrapper around the pure functions (the fused world store and the stuck memory
    live on the instance); :meth:`reset` starts both afresh (new run).
    """

    def __init__(self, payload: dict):
        self.payload = payload
        self.extractor = payload["extractor"]
        self.missing = payload["missing"]
        self.leaf_estimate = payload.get("leaf_estimate", "frequency")
        self.tree = T.tree_from_dict(payload["tree"])  # keeps its derived arrays (tree.Tree)
        self.class_names = tuple(payload["class_names"])
        self.feature_params = feature_params_from_settings(payload["feature_spec"]["settings"])
        sp = {k: _tuples(v) for k, v in payload["sensor_params"].items()}
        self.sensor_params = S.SensorParams(**sp)
        self.camera = W.Camera(*S.camera_arrays(self.sensor_params))
        st = dict(payload["stuck"])
        self.stuck_enabled = bool(st.pop("enabled"))
        self.stuck_params = ST.StuckParams(**st)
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
        """P(a|s) for feature rows X (n, d) (NaN = unknown): (n, 8) float64, rows sum to 1."""
        X = np.asarray(X, np.float64)
        if X.ndim != 2 or X.shape[1] != self.tree.n_features:
            raise FrameError(f"features: expected shape (n, {self.tree.n_features}), got {X.shape}")
        p = np.asarray(T.predict_proba(self.tree, X, np, self.missing), np.float64)
        s = p.sum(axis=1, keepdims=True)
        return np.where(s > 0, p / np.where(s > 0, s, 1.0), 1.0 / p.shape[1])

    def decide(self, x, pose=None, explain: bool = True) -> Decision:
        """Decision for one feature vector ``x`` (d,). With ``pose`` (x, y, yaw) and the rule on,
        the Robot Stuck penalty applies and the memory is updated; without, argmax P(a|s)."""
        x = np.asarray(x, np.float32)
        if x.shape != (self.tree.n_features,):
            raise FrameError(f"features: expected shape ({self.tree.n_features},), got {x.shape}")
        proba = self.proba(x[None, :])[0]
        if pose is not None and self.stuck_enabled:
            a, pen, self.memory = ST.stuck_act(self.memory, pose, proba, np, self.stuck_params)
            a, pen = int(a), np.asarray(pen, np.float64)
        else:
            pen = np.ones_like(proba)
            a = int(np.argmax(proba))
        rules = T.decision_path_rules(self.tree, x.astype(np.float64), missing=self.missing) if explain else []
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
        Raises FrameError naming the bad field."""
        fr = self._check(frame)
        x = self._features(fr)
        d = self.decide(x, pose=fr.pose, explain=explain)
        return Decision(d.action, d.action_name, d.proba, d.penalty, d.rules_fired, d.features,
                        int(self.world.flags))

    def _check(self, frame) -> _Frame:
        vals = {}
        for name in _Frame._fields:
            v = frame.get(name) if isinstance(frame, dict) else getattr(frame, name, None)
            if v is None:
                raise FrameError(f"frame.{name} is missing (a frame needs {list(_Frame._fields)})")
            try:
                vals[name] = np.asarray(v, np.float32)
            except (TypeError, ValueError) as e:
                raise FrameError(f"frame.{name} is not a numeric array: {e}") from e
        fr = _Frame(**vals)
        try:
            W.check_frame(fr, self.camera, None, self.feature_params.world)
        except ValueError as e:
            raise FrameError(str(e)) from e
        return fr
