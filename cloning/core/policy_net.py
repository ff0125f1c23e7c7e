"""A small policy network P(a|s) as float32 arrays, and its forward pass written once for
numpy and jax.numpy: the MLP learner's (`cloning.learn.neural`) and the exported runtime's.

Forward pass of feature rows X (n, d), NaN = unknown:

1. inputs (:func:`net_inputs`): ``z = (X - mean) / scale`` where the value is known, 0
   (the mean) where it is not, and a missing indicator per feature (1 = unknown):
   ``h0 = [z, isnan(X)]``, (n, 2 d) float32;
2. layers (:func:`net_logits`): ``h_{k+1} = relu(h_k @ W_k + b_k)`` for every layer but the
   last, logits ``= h_L @ W_L + b_L``, (n, n_classes);
3. P(a|s) (:func:`net_proba`): the softmax of the logits in float64, rows sum to 1.

The same functions train the network (jax.numpy, `cloning.learn.neural.fit_mlp`) and run it
(numpy, `MLPPolicy.predict_proba`, and the exported package's copy of this file), so the
learner and the robot compute one function.

Model file (`net_to_dict` / `net_from_dict`): ``{"format": "emu.cloning.mlp/1", "hidden":
[h1, ...], "mean": A, "scale": A, "layers": [{"W": A, "b": A}, ...]}``, each array ``A``
``{"dtype": "<f4", "shape": [...], "base64": ...}``: its little-endian float32 bytes (C
order) in base64, so every weight reads back bit for bit. :func:`check_net` checks the
shapes against d and n_classes, finite values, scale > 0 and the size bounds.

Imports only numpy and the standard library (the exported runtime ships this file).
"""

from __future__ import annotations

import base64
import binascii
import math
from typing import NamedTuple

import numpy as np

__all__ = ["FORMAT", "MAX_ABS_WEIGHT", "MAX_LAYERS", "MAX_WEIGHTS", "MIN_SCALE", "PolicyNet", "check_net", "net_from_dict", "net_inputs",
           "net_logits", "net_proba", "net_to_dict", "softmax_rows"]

FORMAT = "emu.cloning.mlp/1"
DTYPE = "<f4"  # little-endian float32, whatever the machine's byte order
# Bounds of a network read from a file (`check_net`): a decision costs about MAX_WEIGHTS
# multiply-adds, so a valid but huge network is refused at load. The learner's default
# (64, 64) on the widest extractor's inputs (paper_both: d = 580, 1,160 inputs) has 78,984.
MAX_WEIGHTS = 4_000_000
MAX_LAYERS = 16
# Magnitudes accepted (`check_net`): trained weights are O(1) (AdamW with weight decay) and a
# feature's standard deviation is at least 1e-6 (`fit_mlp` takes 1 below a variance of 1e-12),
# so a file outside these is damaged; inside them float32 does not overflow on features of
# the extractors' ranges.
MAX_ABS_WEIGHT = 1e4
MIN_SCALE = 1e-7


class PolicyNet(NamedTuple):
    """A trained network.

    mean, scale: (d,) float32 standardisation of the known training values (scale > 0).
    layers: ((W (in, out) float32, b (out,) float32), ...) input first: in = 2 d for the
      first, out = n_classes for the last.
    """

    mean: np.ndarray
    scale: np.ndarray
    layers: tuple

    @property
    def n_features(self) -> int:
        return int(np.shape(self.mean)[0])

    @property
    def n_classes(self) -> int:
        return int(np.shape(self.layers[-1][0])[1])

    @property
    def hidden(self) -> tuple[int, ...]:
        """Units of each hidden layer."""
        return tuple(int(np.shape(W)[1]) for W, _ in self.layers[:-1])

    @property
    def n_params(self) -> int:
        return int(sum(np.size(W) + np.size(b) for W, b in self.layers))


def net_inputs(X, mean, scale, xp=np):
    """The network's inputs: X (n, d) float (NaN = unknown), mean, scale (d,) -> (n, 2 d)
    float32 ``[z, isnan(X)]``, z = (X - mean) / scale where known and 0 where unknown."""
    known = ~xp.isnan(X)
    z = xp.where(known, (X - mean) / scale, 0.0)
    return xp.concatenate([z, (~known).astype(z.dtype)], axis=1).astype(xp.float32)


def net_logits(layers, h, xp=np):
    """Logits (n, n_classes) of inputs h (n, 2 d): dense layers ((W, b), ...), ReLU between."""
    for W, b in layers[:-1]:
        h = xp.maximum(h @ W + b, 0.0)
    W, b = layers[-1]
    return h @ W + b


def softmax_rows(logits) -> np.ndarray:
    """Softmax of each row of logits (n, k), computed in float64 (numpy): (n, k), rows sum to 1."""
    logits = np.asarray(logits).astype(np.float64)
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def net_proba(net: PolicyNet, X) -> np.ndarray:
    """P(a|s) of feature rows X (n, d) float (NaN = unknown): (n, n_classes) float64 (numpy)."""
    return softmax_rows(net_logits(net.layers, net_inputs(X, net.mean, net.scale, np), np))


# ------------------------------------------------------------------------------ the file format


def _encode(a) -> dict:
    a = np.ascontiguousarray(a, dtype=DTYPE)
    return {"dtype": DTYPE, "shape": [int(s) for s in a.shape], "base64": base64.b64encode(a.tobytes()).decode("ascii")}


def net_to_dict(net: PolicyNet) -> dict:
    """JSON-able dict of the network (module docstring): exact float32 bytes in base64."""
    return {"format": FORMAT, "hidden": list(net.hidden), "mean": _encode(net.mean), "scale": _encode(net.scale),
            "layers": [{"W": _encode(W), "b": _encode(b)} for W, b in net.layers]}


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _fields(d, keys: tuple, name: str) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{name}: expected a JSON object, got {type(d).__name__}")
    missing, unknown = sorted(set(keys) - set(d)), sorted(set(d) - set(keys))
    if missing or unknown:
        raise ValueError(f"{name}: " + "; ".join(([f"missing field(s) {missing}"] if missing else [])
                                                 + ([f"unknown field(s) {unknown}"] if unknown else [])))


def _decode(d, shape: tuple, name: str) -> np.ndarray:
    """The float32 array of ``d`` (`_encode`'s dict), its shape ``shape`` (None: any, one
    dimension per entry), else ValueError naming ``name``."""
    _fields(d, ("dtype", "shape", "base64"), name)
    if d["dtype"] != DTYPE:
        raise ValueError(f"{name}.dtype: expected {DTYPE!r} (little-endian float32), got {d['dtype']!r:.40}")
    got = d["shape"]
    if not isinstance(got, list) or len(got) != len(shape) or not all(_is_int(s) and s >= 1 for s in got):
        raise ValueError(f"{name}.shape: expected {len(shape)} sizes >= 1, got {got!r:.80}")
    want = [g if s is None else s for s, g in zip(shape, got)]
    if got != want:
        raise ValueError(f"{name}.shape: expected {want}, got {got}")
    n = math.prod(got)
    if n > MAX_WEIGHTS:
        raise ValueError(f"{name}.shape: {got} is {n} values, at most {MAX_WEIGHTS} are accepted")
    data = d["base64"]
    if not isinstance(data, str) or len(data) != 4 * -(-4 * n // 3):
        raise ValueError(f"{name}.base64: expected the base64 of {4 * n} bytes ({n} float32), "
                         f"got {len(data) if isinstance(data, str) else type(data).__name__} characters")
    try:
        raw = base64.b64decode(data.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError) as e:
        raise ValueError(f"{name}.base64: not base64: {e}") from None
    if len(raw) != 4 * n:
        raise ValueError(f"{name}.base64: expected {4 * n} bytes, got {len(raw)}")
    return np.frombuffer(raw, dtype=DTYPE).astype(np.float32).reshape(got)


def net_from_dict(d, n_features: int, n_classes: int, name: str = "mlp") -> PolicyNet:
    """The :class:`PolicyNet` of a :func:`net_to_dict` dict for ``n_features`` inputs and
    ``n_classes`` classes, checked (:func:`check_net`); ValueError naming the field
    (``<name>.layers[1].W.shape: ...``) otherwise."""
    _fields(d, ("format", "hidden", "mean", "scale", "layers"), name)
    if d["format"] != FORMAT:
        raise ValueError(f"{name}.format: expected {FORMAT!r}, got {d['format']!r:.80}")
    hidden = d["hidden"]
    if (not isinstance(hidden, list) or len(hidden) >= MAX_LAYERS
            or not all(_is_int(h) and 1 <= h <= MAX_WEIGHTS for h in hidden)):
        raise ValueError(f"{name}.hidden: expected at most {MAX_LAYERS - 1} layer widths (integers >= 1), "
                         f"got {hidden!r:.80}")
    layers = d["layers"]
    if not isinstance(layers, list) or len(layers) != len(hidden) + 1:
        raise ValueError(f"{name}.layers: expected {len(hidden) + 1} layers (one per hidden width and the output), "
                         f"got {len(layers) if isinstance(layers, list) else type(layers).__name__}")
    sizes = (2 * n_features, *hidden, n_classes)
    if sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:])) > MAX_WEIGHTS:
        raise ValueError(f"{name}.hidden: {hidden} makes more than {MAX_WEIGHTS} weights")
    out = []
    for i, (layer, a, b) in enumerate(zip(layers, sizes[:-1], sizes[1:])):
        _fields(layer, ("W", "b"), f"{name}.layers[{i}]")
        out.append((_decode(layer["W"], (a, b), f"{name}.layers[{i}].W"),
                    _decode(layer["b"], (b,), f"{name}.layers[{i}].b")))
    net = PolicyNet(_decode(d["mean"], (n_features,), f"{name}.mean"),
                    _decode(d["scale"], (n_features,), f"{name}.scale"), tuple(out))
    return check_net(net, n_features, n_classes, name)


def check_net(net: PolicyNet, n_features: int | None = None, n_classes: int | None = None,
              name: str = "mlp") -> PolicyNet:
    """``net`` if it is a network of ``n_features`` inputs and ``n_classes`` outputs (None:
    any): at least one layer, at most `MAX_LAYERS`; shapes chained (2 d -> ... -> k); float32
    arrays; every value finite; weights and biases within +-`MAX_ABS_WEIGHT`; scale >=
    `MIN_SCALE`; at most `MAX_WEIGHTS` weights. ValueError naming the field otherwise."""
    d = np.shape(net.mean)[0] if np.ndim(net.mean) == 1 else None
    if d is None or (n_features is not None and d != n_features) or np.shape(net.scale) != (d,):
        raise ValueError(f"{name}.mean/scale: expected shape ({n_features if n_features is not None else 'd'},), "
                         f"got {np.shape(net.mean)} and {np.shape(net.scale)}")
    if not 1 <= len(net.layers) <= MAX_LAYERS:
        raise ValueError(f"{name}.layers: expected 1 to {MAX_LAYERS} layers, got {len(net.layers)}")
    if net.n_params > MAX_WEIGHTS:
        raise ValueError(f"{name}.layers: {net.n_params} weights, at most {MAX_WEIGHTS} are accepted")
    width = 2 * d
    for i, (W, b) in enumerate(net.layers):
        if np.ndim(W) != 2 or np.shape(W)[0] != width or np.shape(b) != (np.shape(W)[1],):
            raise ValueError(f"{name}.layers[{i}]: expected W ({width}, m) and b (m,), got {np.shape(W)} and "
                             f"{np.shape(b)}")
        width = np.shape(W)[1]
    if n_classes is not None and width != n_classes:
        raise ValueError(f"{name}.layers[{len(net.layers) - 1}]: expected {n_classes} outputs (classes), got {width}")
    arrays = [("mean", net.mean), ("scale", net.scale)]
    arrays += [(f"layers[{i}].{k}", a) for i, (W, b) in enumerate(net.layers) for k, a in (("W", W), ("b", b))]
    for field, a in arrays:
        if np.asarray(a).dtype != np.float32:
            raise ValueError(f"{name}.{field}: expected float32, got {np.asarray(a).dtype}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}.{field}: expected finite values (no NaN or inf)")
        if field.startswith("layers") and np.abs(a).max() > MAX_ABS_WEIGHT:
            raise ValueError(f"{name}.{field}: expected values within +-{MAX_ABS_WEIGHT:g}, got {np.abs(a).max():.3g}")
    if not np.all(np.asarray(net.scale) >= MIN_SCALE):
        raise ValueError(f"{name}.scale: expected values >= {MIN_SCALE:g} (each feature's standard deviation)")
    return net
