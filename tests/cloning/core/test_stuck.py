"""Robot Stuck rule: the paper's behaviour, ring buffer, numpy == jax (also jit / vmap)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloning.core.stuck import StuckParams, stuck_act, stuck_init, stuck_penalty, stuck_update, tries_to_switch

P = StuckParams()


def drive_stuck(proba, n, pose=(0.0, 0.0, 0.0), xp=np, params=P):
    """n cycles at a pose that never changes (every action fails): the actions taken."""
    s = stuck_init(params.capacity, xp)
    out = []
    for _ in range(n):
        a, _, s = stuck_act(s, xp.asarray(pose, xp.float32), xp.asarray(proba, xp.float32), xp, params)
        out.append(int(a))
    return out


def test_very_likely_action_persists_several_cycles():
    proba = np.array([0.0, 0.9, 0.1, 0, 0, 0, 0, 0])
    acts = drive_stuck(proba, 12)
    # 0.9 * 0.8^n > 0.1 for n <= 9: ten tries of the likely action before the next best
    assert acts[:10] == [1] * 10 and acts[10] == 2


def test_equal_alternatives_alternate():
    proba = np.array([0.45, 0.45, 0.1, 0, 0, 0, 0, 0])
    acts = drive_stuck(proba, 6)
    assert acts == [0, 1, 0, 1, 0, 1]


def test_penalty_values_and_fresh_position():
    s = stuck_init(8)
    pose = np.array([1.0, 2.0, 0.3], np.float32)
    for a in (3, 3, 5):
        s = stuck_update(s, pose, a)
    pen = stuck_penalty(s, pose)
    expect = np.ones(8, np.float32)
    expect[3], expect[5] = 0.8 ** 2, 0.8
    np.testing.assert_allclose(pen, expect, rtol=1e-6)
    # within the radius and heading tolerance: same position
    np.testing.assert_allclose(stuck_penalty(s, pose + np.array([0.03, -0.02, np.deg2rad(5)], np.float32)), expect,
                               rtol=1e-6)
    # moved 6 cm, or turned 15 deg: a new position, no penalty
    assert np.all(stuck_penalty(s, pose + np.array([0.06, 0, 0], np.float32)) == 1)
    assert np.all(stuck_penalty(s, pose + np.array([0, 0, np.deg2rad(15)], np.float32)) == 1)
    # pf configurable; heading wraps at +-pi
    s2 = stuck_update(stuck_init(4), np.array([0, 0, np.pi - 0.01], np.float32), 0)
    pen2 = stuck_penalty(s2, np.array([0, 0, -np.pi + 0.01], np.float32), params=StuckParams(pf=0.5))
    assert pen2[0] == pytest.approx(0.5) and np.all(pen2[1:] == 1)


def test_ring_buffer_overwrites_oldest_and_nan_pose_ignored():
    s = stuck_init(3)
    for i in range(4):  # 4 distinct positions into 3 slots
        s = stuck_update(s, np.array([i * 1.0, 0, 0], np.float32), 1)
    assert np.all(stuck_penalty(s, np.array([0, 0, 0], np.float32)) == 1)  # oldest forgotten
    assert stuck_penalty(s, np.array([3, 0, 0], np.float32))[1] == pytest.approx(0.8)
    s2 = stuck_update(s, np.array([np.nan, 0, 0], np.float32), 2)
    for a, b in zip(s, s2):
        np.testing.assert_array_equal(a, b)
    assert np.all(stuck_penalty(s, np.array([np.nan, 0, 0], np.float32)) == 1)


def _random_sequence(seed, T=60):
    g = np.random.default_rng(seed)
    # poses on a coarse lattice so that revisits (and near misses) are frequent
    pose = np.stack([g.integers(0, 3, T) * 0.04 + g.normal(0, 0.004, T),
                     g.integers(0, 2, T) * 0.04 + g.normal(0, 0.004, T),
                     g.integers(-1, 2, T) * np.deg2rad(8)], 1).astype(np.float32)
    proba = g.dirichlet(np.ones(8), T).astype(np.float32)
    return pose, proba


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numpy_equals_jax_on_random_sequences(seed):
    pose, proba = _random_sequence(seed)
    params = StuckParams(capacity=5)
    step = jax.jit(lambda s, p, q: stuck_act(s, p, q, jnp, params))
    sn, sj = stuck_init(5, np), stuck_init(5, jnp)
    for t in range(len(pose)):
        an, pn, sn = stuck_act(sn, pose[t], proba[t], np, params)
        aj, pj, sj = step(sj, jnp.asarray(pose[t]), jnp.asarray(proba[t]))
        assert int(an) == int(aj)
        np.testing.assert_allclose(pn, np.asarray(pj), rtol=1e-6)
    for a, b in zip(sn, sj):
        np.testing.assert_allclose(a, np.asarray(b), rtol=1e-6)


def test_act_is_penalty_choose_update():
    """stuck_act (one pose match) gives what the three functions give in turn."""
    pose, proba = _random_sequence(3)
    params = StuckParams(capacity=5)
    s1 = s2 = stuck_init(5)
    for t in range(len(pose)):
        a1, p1, s1 = stuck_act(s1, pose[t], proba[t], np, params)
        p2 = stuck_penalty(s2, pose[t], np, params)
        a2 = int(np.argmax(proba[t] * p2))
        s2 = stuck_update(s2, pose[t], a2, np, params)
        assert int(a1) == a2 and np.array_equal(p1, p2)
        for u, v in zip(s1, s2):
            assert np.array_equal(u, v)


def test_vmap_scan_batch_matches_numpy():
    B, T = 4, 30
    seqs = [_random_sequence(10 + b, T) for b in range(B)]
    poses = jnp.asarray(np.stack([s[0] for s in seqs], 1))  # (T, B, 3)
    probas = jnp.asarray(np.stack([s[1] for s in seqs], 1))
    one = jax.vmap(lambda s, p, q: stuck_act(s, p, q, jnp, P))

    def body(s, inp):
        a, _, s = one(s, *inp)
        return s, a

    s0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), stuck_init(P.capacity, jnp))
    _, acts = jax.jit(lambda s, x: jax.lax.scan(body, s, x))(s0, (poses, probas))
    for b in range(B):
        s = stuck_init(P.capacity)
        for t in range(T):
            a, _, s = stuck_act(s, seqs[b][0][t], seqs[b][1][t], np, P)
            assert int(a) == int(acts[t, b])


def test_bad_params():
    with pytest.raises(ValueError, match="pf"):
        StuckParams(pf=0.0)
    with pytest.raises(ValueError, match="capacity"):
        StuckParams(capacity=0)


@pytest.mark.parametrize("pf", [0.8, 0.5])
def test_tries_to_switch_matches_the_rule(pf):
    """The closed form equals what stuck_act does at one position, failure after failure."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        p = rng.dirichlet(np.full(8, 0.3))
        if rng.random() < 0.3:  # a leaf where only some actions were seen
            p[rng.choice(8, 5, replace=False)] = 0
            p = p / p.sum()
        params, memory, first, tries = StuckParams(pf=pf), stuck_init(64), None, 0
        while tries < 100:
            a, _, memory = stuck_act(memory, np.zeros(3), p, np, params)
            first = a if first is None else first
            if a != first:
                break
            tries += 1
        expected = tries_to_switch(p, pf)
        assert (tries == 100 and np.isinf(expected)) or tries == expected


def test_tries_to_switch_refuses_a_bad_pf():
    with pytest.raises(ValueError, match="pf: expected a penalty factor"):
        tries_to_switch(np.array([0.6, 0.4]), 0.0)
