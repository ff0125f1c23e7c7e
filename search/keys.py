"""The A* search's edge keys: ``fold_in(fold_in(search_key, node_id), action)``.

Inside one search every (node, action) result is simulated once, with a PRNG key derived
from the search key, the node id and the action (the frozen stochasticity of
`search.astar`). The keys are computed in numpy with Threefry-2x32, bit for bit JAX's
``jax.random.fold_in`` of raw threefry keys, ahead for blocks of node ids
(`node_edge_keys`), so a search makes no JAX call for them; `fold_edge_keys` is the JAX
form, for a caller that holds a jitted function.
"""

from __future__ import annotations

import numpy as np

from emu_mjx.robot import ATOMIC_ACTIONS
from emu_mjx.sim import padded_batch

__all__ = ["N_ACTIONS", "edge_keys", "fold_edge_keys", "fold_in", "node_edge_keys", "threefry2x32"]

N_ACTIONS = len(ATOMIC_ACTIONS)  # edges per node: the robot's atomic actions

# Threefry-2x32's rotations (Salmon et al. 2011; JAX's `threefry2x32`), two sets of four
_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_THREEFRY_PARITY = 0x1BD11BDA


def fold_edge_keys(k, n, a):
    """(B, 2) ``fold_in(fold_in(k, n[b]), a[b])`` (JAX; k (2,), n, a (B,) uint32)."""
    import jax

    return jax.vmap(lambda n1, a1: jax.random.fold_in(jax.random.fold_in(k, n1), a1))(n, a)


def threefry2x32(k0, k1, x0, x1) -> tuple[np.ndarray, np.ndarray]:
    """Threefry-2x32 with 20 rounds, bit for bit JAX's ``threefry2x32`` (numpy).

    k0, k1: the key's two uint32 words; x0, x1: the count's two uint32 words; all
    arrays that broadcast to one shape (S,). Returns the two (S,) uint32 output words.
    """
    k0, k1 = np.asarray(k0, np.uint32), np.asarray(k1, np.uint32)
    ks = (k0, k1, k0 ^ k1 ^ np.uint32(_THREEFRY_PARITY))
    x0 = np.add(x0, ks[0], dtype=np.uint32)
    x1 = np.add(x1, ks[1], dtype=np.uint32)
    x0, x1 = np.broadcast_arrays(x0, x1)
    x0, x1 = x0.copy(), x1.copy()
    t = np.empty_like(x1)
    for i in range(5):
        for r in _THREEFRY_ROTATIONS[i % 2]:
            np.add(x0, x1, out=x0)
            np.left_shift(x1, np.uint32(r), out=t)
            np.right_shift(x1, np.uint32(32 - r), out=x1)
            np.bitwise_or(x1, t, out=x1)
            np.bitwise_xor(x1, x0, out=x1)
        np.add(x0, ks[(i + 1) % 3], out=x0)
        np.add(x1, ks[(i + 2) % 3], out=x1)
        np.add(x1, np.uint32(i + 1), out=x1)
    return x0, x1


def fold_in(k0, k1, data) -> tuple[np.ndarray, np.ndarray]:
    """``jax.random.fold_in`` of raw threefry keys (k0, k1) with uint32 data, all (S,)
    or broadcastable: the key's Threefry of the count (0, data). Returns (S,) words."""
    data = np.asarray(data, np.uint32)
    return threefry2x32(k0, k1, np.zeros_like(data), data)


def node_edge_keys(search_key, lo: int, hi: int) -> np.ndarray:
    """(hi - lo, 8, 2) uint32 edge keys of nodes lo..hi-1 and every action (numpy);
    search_key: (2,) uint32 raw (threefry) key."""
    k = np.asarray(search_key, np.uint32)
    n0, n1 = fold_in(k[0], k[1], np.arange(lo, hi, dtype=np.uint32))
    a = np.arange(N_ACTIONS, dtype=np.uint32)[None, :]
    o0, o1 = fold_in(n0[:, None], n1[:, None], a)
    return np.stack([o0, o1], axis=-1)


def edge_keys(search_key, node_ids, actions, fold=None) -> np.ndarray:
    """(B, 2) uint32 keys ``fold_in(fold_in(search_key, node_id), action)``.

    search_key: (2,) uint32 raw (threefry) key; node_ids, actions: (B,) ints. fold: a
    held ``jax.jit(fold_edge_keys)`` to compute them with JAX (batches padded to a power
    of two so it compiles for few sizes); None computes them in numpy (the same bits,
    `threefry2x32`), without a JAX call.
    """
    n = np.asarray(node_ids, np.uint32)
    a = np.asarray(actions, np.uint32)
    if fold is None:
        k = np.asarray(search_key, np.uint32)
        n0, n1 = fold_in(k[0], k[1], n)
        return np.stack(fold_in(n0, n1, a), axis=-1)
    import jax.numpy as jnp

    B = len(n)
    P = padded_batch(B)
    npad = np.zeros(P, np.uint32)
    apad = np.zeros(P, np.uint32)
    npad[:B], apad[:B] = n, a
    out = fold(jnp.asarray(np.asarray(search_key, np.uint32)), npad, apad)
    return np.asarray(out, np.uint32)[:B]
