"""MJX against native MuJoCo: the same start states, actions and keys give the same poses.

Tolerance (docs/decisions.md): with MJX in float64, every run within 1 cm and 1 degree,
on flat ground and on a stepfield (the physics are the same). With MJX in its usual
float32, flat ground holds the same bound; on a stepfield rounding-level differences are
amplified where a wheel scrubs over a block edge, so we ask at least 75 % of runs within
1 cm and 1 degree there (measured: 15 or 16 of 16) and report the rest.
"""

import dataclasses

import jax
import numpy as np
import pytest

from emu_mjx import make_backend
from emu_mjx.scene import window_positions

B = 16


def _take(r, sl):
    return dataclasses.replace(r, state=r.state[sl], pose=r.pose[sl], tilt=r.tilt[sl], outcome=r.outcome[sl],
                               at_rest=r.at_rest[sl])


@pytest.fixture(scope="module", params=["float64", "float32"])
def runs(request, parity_terrains):
    """One batch mixing both terrains (flat: runs 0-15, stepfield: 16-31), both backends."""
    keys = jax.random.split(jax.random.PRNGKey(1), 2 * B)
    poses = np.array([[0.5, 0.55, 0.0]] * 8 + [[1.05, 0.55, 0.0]] * 4 + [[2.0, 0.5, 0.3]] * 4)
    poses = np.concatenate([poses, poses])
    ti = np.repeat([0, 1], B)
    res = {}
    with jax.enable_x64(request.param == "float64"):
        for name in ("native", "mjx"):
            be = make_backend(name, parity_terrains)
            start = be.teleport(ti, poses, keys)
            end = be.run_actions(ti, start.state, np.arange(2 * B) % 8, keys)
            res[name] = (start, end)
    flat = {n: tuple(_take(r, slice(0, B)) for r in v) for n, v in res.items()}
    field = {n: tuple(_take(r, slice(B, 2 * B)) for r in v) for n, v in res.items()}
    return request.param, {0: flat, 1: field}


def _gaps(res, j):
    a, b = res["native"][j], res["mjx"][j]
    dpos = np.hypot(*(a.pose[:, :2] - b.pose[:, :2]).T)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (a.pose[:, 2] - b.pose[:, 2])))))
    return dpos, dyaw


def test_parity_flat_ground(runs):
    _, r = runs
    for j in (0, 1):  # teleport, then the actions
        dpos, dyaw = _gaps(r[0], j)
        assert dpos.max() < 0.01 and dyaw.max() < 1.0, (dpos, dyaw)
    assert np.array_equal(r[0]["native"][1].outcome, r[0]["mjx"][1].outcome)


def test_parity_stepfield(runs):
    precision, r = runs
    dpos, dyaw = _gaps(r[1], 0)
    assert dpos.max() < 0.01 and dyaw.max() < 1.0
    dpos, dyaw = _gaps(r[1], 1)
    close = (dpos < 0.01) & (dyaw < 1.0)
    if precision == "float64":
        assert close.all(), (dpos, dyaw)
    else:
        assert close.mean() >= 0.75, (dpos, dyaw)
    # the runs really met the blocks: some ended tilted
    assert r[1]["native"][1].tilt.max() > np.radians(3)


def test_window_positions_numpy_equals_jax():
    import jax.numpy as jnp

    rng = np.random.default_rng(2)
    blocks = (rng.integers(0, 4, (4, 11, 20)) * 0.025).astype(np.float32)
    centres = np.stack([rng.uniform(-0.3, 2.3, (4, 7)), rng.uniform(-0.3, 1.4, (4, 7)), np.zeros((4, 7))], -1)
    origins = rng.uniform(-0.1, 0.1, (4, 2))
    hw = (1, 1, 1, 1, 2, 1, 3)
    want = window_positions(centres, blocks, origins, 0.1, hw)
    got = jax.jit(lambda c, b, o: window_positions(c, b, o, 0.1, hw, jnp))(centres, blocks, origins)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)
    one = window_positions(centres[1], blocks[1], origins[1], 0.1, hw)
    np.testing.assert_allclose(one, want[1])
