"""Pick an array namespace (``numpy`` or ``jax.numpy``) and paper over their few differences.

The world model and the feature extractors are written once against an ``xp`` argument.
This module must stay importable with numpy alone (the exported controller runs on the
robot without JAX), so jax is only imported when asked for.

The shims here are the only places where numpy and jax.numpy need different code:

- :func:`bincount` - weighted histogram with a static length (scatter-add).
- :func:`take` - gather ``a[index]`` (``np.take`` in numpy: same values, faster).
- :func:`is_jax` - whether ``xp`` is jax.numpy (used only for dtype/host-side decisions,
  never for control flow on traced values).
"""

from __future__ import annotations

import numpy as np


def get_xp(name: str = "numpy"):
    """Return the array namespace called ``name``: ``"numpy"``/``"np"`` or ``"jax"``/``"jnp"``."""
    if name in ("numpy", "np"):
        return np
    if name in ("jax", "jnp", "jax.numpy"):
        import jax.numpy as jnp  # lazy: numpy-only installs never reach this line

        return jnp
    raise ValueError(f"unknown array namespace {name!r}; expected 'numpy' or 'jax'")


def is_jax(xp) -> bool:
    """True when ``xp`` is ``jax.numpy``."""
    return getattr(xp, "__name__", "").startswith("jax")


def bincount(xp, index, weights, length: int):
    """Weighted histogram: ``out[k] = sum(weights[index == k])`` with a static ``length``.

    ``index`` int (N,), values in [0, length); ``weights`` float (N,). Entries that should
    not count must carry weight 0 (and any in-range index) - fixed shapes, no boolean
    indexing. Returns float (length,).
    """
    if is_jax(xp):
        return xp.zeros((length,), dtype=weights.dtype).at[index].add(weights)
    out = np.bincount(index, weights=weights, minlength=length)
    return out.astype(weights.dtype, copy=False)


def take(xp, a, index):
    """``a[index]`` for a 1-D ``a`` and an int array ``index`` of any shape, all in range.

    numpy: ``np.take`` (the same values as fancy indexing, about twice as fast on the
    robot); jax: plain indexing (a clamped gather, as before).
    """
    if is_jax(xp):
        return a[index]
    return np.take(a, index)


def asarray(xp, a, dtype=None):
    """``xp.asarray`` with an optional dtype (float32 by default for float input)."""
    return xp.asarray(a, dtype=dtype)
