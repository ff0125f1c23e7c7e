"""A teacher policy that labels DAgger's visited states (VIPER-style distillation, issue 38).

A teacher is a fitted policy P(a|s) over the features of its own extractor (today the MLP
of `cloning.learn.neural`, `MLPPolicy`), saved with that extractor's name and feature spec
so that whoever loads it computes the same features (`cloning.app.dagger`'s labeller
"policy"; the student tree may use another extractor).

Its label of a state (`teacher_choice`): the first most probable action of ``predict_proba``
(argmax, the lowest action id on ties), and the choice's weight, the margin P(best) -
P(second) of its probabilities (in [0, 1]; 0 on a tie). VIPER (Bastani et al. 2018) weighs
a state by V(s) - min_a Q(s, a), what a wrong action could cost there; a teacher without a
Q function gives no costs, and the margin is the proxy used here: it is large where the
teacher is sure of one action and near 0 where two actions are as good to it, the states
where the student's choice matters least (docs/decisions.md, "A teacher's weight").

The teacher file (``.npz``, `save_teacher` / `load_teacher`, no pickles): ``format``
"emu-teacher", ``version`` 1, ``kind`` "mlp", ``extractor``, ``spec`` (the extractor's
`FeatureSpec.to_dict()` as JSON), ``config`` (`MLPConfig.to_dict()` as JSON), ``mean``,
``scale`` (d,) float32, ``best_epoch``, and per layer k ``W<k>`` (in, out), ``b<k>`` (out,)
float32: the network exactly as trained (``predict_proba`` of the loaded teacher equals the
saved one's, bit for bit).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from cloning.core import features as F
from cloning.learn.neural import MLPConfig, MLPPolicy

__all__ = ["TEACHER_FORMAT", "TEACHER_VERSION", "Teacher", "arrays_sha256", "load_teacher", "save_teacher",
           "teacher_choice"]

TEACHER_FORMAT = "emu-teacher"
TEACHER_VERSION = 1


@dataclasses.dataclass(frozen=True, eq=False)
class Teacher:
    """A loaded teacher.

    Attributes:
      model: the policy, ``predict_proba(X (n, d)) -> (n, 8)`` and ``n_features`` d.
      extractor: the registered extractor (`cloning.core.features.EXTRACTORS`) its features come from.
      spec: that extractor's `FeatureSpec.to_dict()` as the teacher was trained on it.
      sha256: the sha256 of the teacher file's arrays (`arrays_sha256`: names, dtypes, shapes and
        bytes, not the file's bytes, whose zip entries hold write times): the same network
        saved twice has the same digest ("" for one not read from a file).
    """

    model: object
    extractor: str
    spec: dict
    sha256: str = ""

    def check_features(self, params: F.FeatureParams, who: str) -> None:
        """ValueError naming `who` where the run's features of the teacher's extractor (with
        `params`) are not those it was trained on (another version, names or settings)."""
        want = json.loads(json.dumps(F.extractor(self.extractor).spec(params).to_dict()))  # as the file holds it
        if want != self.spec:
            raise ValueError(f"{who}: the teacher was trained on {self.extractor} features of version "
                             f"{self.spec.get('version')!r} and other settings than this run's (version "
                             f"{want.get('version')!r}); retrain it on this run's features")

    def choose(self, X) -> tuple[np.ndarray, np.ndarray]:
        """`teacher_choice` of ``model.predict_proba(X)``: (action (n,) int32, margin (n,) float64)."""
        return teacher_choice(self.model.predict_proba(np.asarray(X, np.float32)))


def teacher_choice(proba) -> tuple[np.ndarray, np.ndarray]:
    """(action (n,) int32: argmax, the first on ties; margin (n,) float64: P(best) - P(second))
    of class probabilities proba (n, K), K >= 2."""
    p = np.asarray(proba, np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"proba: expected (n, K >= 2) class probabilities, got shape {p.shape}")
    top2 = np.sort(p, axis=1)[:, -2:]
    return np.argmax(p, axis=1).astype(np.int32), top2[:, 1] - top2[:, 0]


def save_teacher(path: str, model: MLPPolicy, extractor: str, params: F.FeatureParams = F.FeatureParams()) -> str:
    """Write `model` (an `MLPPolicy` trained on `extractor`'s features made with `params`) as a
    teacher file at `path` (module docstring), atomically; returns `path`."""
    from emu_mjx.files import atomic_target

    if not isinstance(model, MLPPolicy):
        raise ValueError(f"model: a teacher file holds an MLPPolicy, got {type(model).__name__}")
    spec = F.extractor(extractor).spec(params)
    if model.n_features != len(spec):
        raise ValueError(f"model: expected {len(spec)} {extractor} features, got n_features {model.n_features}")
    layers = {}
    for k, (W, b) in enumerate(model.weights):
        layers[f"W{k}"], layers[f"b{k}"] = np.asarray(W, np.float32), np.asarray(b, np.float32)
    with atomic_target(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, format=np.array(TEACHER_FORMAT), version=np.array(TEACHER_VERSION), kind=np.array(model.kind),
                     extractor=np.array(extractor), spec=np.array(json.dumps(spec.to_dict())),
                     config=np.array(json.dumps(model.config.to_dict())), mean=model.mean, scale=model.scale,
                     n_classes=np.array(model.n_classes), best_epoch=np.array(model.best_epoch), **layers)
    return path


def load_teacher(path: str) -> Teacher:
    """The teacher in the file at `path`; `emu_mjx.files.FileError` (a ValueError naming the
    file) for a missing, damaged or other file."""
    from emu_mjx.files import FileError, read_npz

    z = read_npz(path, ("format", "version", "kind", "extractor", "spec", "config", "mean", "scale", "n_classes",
                        "best_epoch", "W0", "b0"))
    z = {**z, **read_npz(path)}
    if str(z["format"]) != TEACHER_FORMAT or int(z["version"]) != TEACHER_VERSION:
        raise FileError(path, f"not a teacher file of version {TEACHER_VERSION} (format {str(z['format'])!r:.40}, "
                              f"version {z['version']!s:.10})")
    if str(z["kind"]) != "mlp":
        raise FileError(path, f"a teacher of kind {str(z['kind'])!r:.40}; this version reads 'mlp'")
    extractor = str(z["extractor"])
    if extractor not in F.EXTRACTORS:
        raise FileError(path, f"its extractor {extractor!r:.40} is not one of {', '.join(F.EXTRACTORS)}")
    try:
        spec, cfg = json.loads(str(z["spec"])), json.loads(str(z["config"]))
        config = MLPConfig(**{**cfg, "hidden": tuple(cfg["hidden"])})
    except (ValueError, TypeError, KeyError) as e:
        raise FileError(path, f"its spec or config do not read ({type(e).__name__}: {str(e)[:80]})") from None
    n = len(config.hidden) + 1
    if any(f"W{k}" not in z or f"b{k}" not in z for k in range(n)):
        raise FileError(path, f"expected {n} layers W0..W{n - 1}, b0..b{n - 1}")
    weights = tuple((z[f"W{k}"].astype(np.float32), z[f"b{k}"].astype(np.float32)) for k in range(n))
    d = int(z["mean"].shape[0])
    model = MLPPolicy(int(z["n_classes"]), d, z["mean"].astype(np.float32), z["scale"].astype(np.float32), weights,
                      config, np.zeros(0), np.zeros(0), int(z["best_epoch"]))
    if weights[0][0].shape[0] != 2 * d or len(spec.get("features", ())) != d:
        raise FileError(path, f"its first layer or spec do not match its {d} features")
    return Teacher(model, extractor, spec, arrays_sha256(z))


def arrays_sha256(arrays: dict) -> str:
    """sha256 (hex) of named arrays: each name, dtype, shape and C-order bytes, in name order."""
    import hashlib

    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(json.dumps([k, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    return h.hexdigest()
