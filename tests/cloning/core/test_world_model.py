"""World model: fused map accuracy, memory, NaN for unseen cells, bad frames, numpy/JAX parity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloning.core import features as F
from cloning.core import world_model as W
from emu_mjx import sensors as S

P = S.SensorParams()
FP = F.FeatureParams()
WP = FP.world
CAM = W.Camera(*S.camera_arrays(P))
CELL = 0.01
ORIGIN = np.array([-0.5, -0.6])
GOAL = (-0.5, 0.5, 0.0)


def stepfield(seed=0):
    rng = np.random.default_rng(seed)
    b = rng.integers(0, 5, (12, 31)) * 0.025  # 1.2 m x 3.1 m of 10 cm blocks, k * 2.5 cm
    return np.kron(b, np.ones((10, 10))).astype(np.float32)


# A short drive: forward 0.2 m per step, climbing and rolling a little (poses are placed,
# not simulated: sensing only needs them).
POSES = [
    ((0.00, 0.00, 0.100), (0.02, 0.00, 0.00)),
    ((0.20, 0.02, 0.125), (-0.02, -0.03, 0.05)),
    ((0.40, 0.04, 0.150), (0.02, -0.06, 0.10)),
    ((0.60, 0.06, 0.125), (-0.02, -0.09, 0.15)),
    ((0.80, 0.08, 0.100), (0.02, -0.12, 0.20)),
]


@pytest.fixture(scope="module")
def terrain():
    return stepfield(0)


@pytest.fixture(scope="module")
def drive(terrain):
    g = np.random.default_rng(1)
    return [S.sense_numpy(g, terrain, CELL, ORIGIN, np.array(p), S.rpy_to_matrix(*rpy), GOAL, P)
            for p, rpy in POSES]


@pytest.fixture(scope="module")
def np_run(drive):
    st = W.init_state(WP)
    out = []
    for f in drive:
        st, grid, bp, pd = F.step_checked(st, f, CAM, FP)
        out.append((st, grid, bp, pd))
    return out


@pytest.fixture(scope="module")
def jax_step():
    return F.jax_step_fn(CAM, FP, batched=False)


def truth_store(terrain, st, z_chassis):
    """True base-relative heights on the store's cells (world order)."""
    n = WP.window
    h, x0, y0 = W.store_heights(st, WP)
    xc = float(x0) + (np.arange(n) + 0.5) * WP.world_cell
    yc = float(y0) + (np.arange(n) + 0.5) * WP.world_cell
    X, Y = np.meshgrid(xc, yc, indexing="ij")
    tr = S.grid_height_at(terrain, X, Y, CELL, ORIGIN, np) - (z_chassis - WP.base_height)
    a = np.arange(n)
    cnt = st.cnt[(st.lo[0] + a) % n][:, (st.lo[1] + a) % n]
    return h, tr, cnt


def test_fused_map_accuracy_on_stepfield(terrain, np_run):
    """Median |error| < 5 mm in well-observed cells (>= 3 points), for every step of a drive
    that climbs 5 cm and comes down again; unobserved cells are NaN, never 0."""
    for k, (st, *_rest) in enumerate(np_run):
        h, tr, cnt = truth_store(terrain, st, POSES[k][0][2])
        well = cnt >= 3
        assert well.sum() > 300
        err = np.abs(h - tr)[well]
        assert np.median(err) < 0.005, (k, np.median(err))
        assert np.isnan(h[cnt == 0]).all() and np.isfinite(h[cnt > 0]).all()


def test_never_observed_cells_are_nan(np_run):
    st, grid, _, _ = np_run[0]
    # first frame: nothing behind the robot can have been seen
    gx, _ = WP.grid_centres()
    behind = gx < -0.2
    assert np.isnan(grid.height[behind]).all() and (grid.observed[behind] == 0).all()
    assert np.isfinite(grid.height[grid.observed > 0]).all()


def test_memory_keeps_ground_under_robot(drive, np_run):
    """Ground seen two steps ago and now under the robot is still known; a map built from
    the current frame alone does not know it."""
    gx, gy = WP.grid_centres()
    under = (np.abs(gx)[:, None] < 0.15) & (np.abs(gy)[None, :] < 0.15)
    _, grid, _, _ = np_run[2]
    assert grid.observed[under].mean() > 0.7
    only_now = W.robot_grid(W.update(W.init_state(WP), drive[2], CAM, WP), WP)
    assert only_now.observed[under].mean() < 0.1


def test_bad_frames_numpy_raise(drive, np_run):
    st = np_run[1][0]
    f = drive[2]
    with pytest.raises(ValueError, match="range has shape"):
        W.check_frame(f._replace(range=f.range[:-1]), CAM, st, WP)
    with pytest.raises(ValueError, match="attitude has shape"):
        F.step_checked(st, f._replace(attitude=f.attitude[:2]), CAM, FP)
    for bad in (-0.5, np.inf, 9.0):
        r = f.range.copy()
        r[10, 10] = bad
        with pytest.raises(ValueError, match="invalid pixels"):
            F.step_checked(st, f._replace(range=r), CAM, FP)
    with pytest.raises(ValueError, match="pose must be finite"):
        F.step_checked(st, f._replace(pose=np.array([np.nan, 0, 0], np.float32)), CAM, FP)
    with pytest.raises(ValueError, match="pose jumped"):
        F.step_checked(st, f._replace(pose=f.pose + np.array([1.0, 0, 0], np.float32)), CAM, FP)
    # NaN pixels are legal ("no return")
    r = f.range.copy()
    r[:5] = np.nan
    F.step_checked(st, f._replace(range=r), CAM, FP)


def test_bad_frames_jax_masked(drive, np_run, jax_step):
    """JAX rule: bad range / pose -> frame dropped (store unchanged, features NaN, flag);
    pose jump -> store restarted from this frame (flag); wrong shape -> ValueError."""
    st = jax.tree.map(jnp.asarray, np_run[1][0])
    f = drive[2]
    r = f.range.copy()
    r[3, 4] = -1.0
    s2, _, bp, pd = jax_step(st, f._replace(range=r))
    assert int(s2.flags) == W.FLAG_BAD_RANGE
    assert np.isnan(np.asarray(bp)).all() and np.isnan(np.asarray(pd)).all()
    np.testing.assert_array_equal(np.asarray(s2.cnt), np.asarray(st.cnt))
    s3, _, bp, _ = jax_step(st, f._replace(attitude=np.array([0, np.nan, 0], np.float32)))
    assert int(s3.flags) == W.FLAG_BAD_POSE and np.isnan(np.asarray(bp)).all()
    np.testing.assert_array_equal(np.asarray(s3.hsum), np.asarray(st.hsum))
    s4, _, bp, _ = jax_step(st, f._replace(pose=f.pose + np.array([0, 2.0, 0], np.float32)))
    assert int(s4.flags) == W.FLAG_POSE_JUMP
    fresh = W.update(W.init_state(WP), f._replace(pose=f.pose + np.array([0, 2.0, 0], np.float32)), CAM, WP)
    assert int(np.asarray(s4.cnt).sum()) == int(fresh.cnt.sum())
    with pytest.raises(ValueError, match="range has shape"):
        jax_step(st, f._replace(range=f.range[:, :-2]))


def assert_parity(a, b, tol=1e-5):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=0, atol=tol)


def test_numpy_jax_parity_single_and_batched(drive, np_run, jax_step):
    """Same frames through numpy and jax.numpy: equal within 1e-5, NaN where NaN.

    (A point whose world coordinate lies within ~1e-7 m of a cell boundary can fall into
    the neighbouring cell in one library - roughly once in 10^5 points; these frames do
    not contain such a point.)"""
    sj = W.init_state(WP, jnp)
    for f, (sn, gn, bpn, pdn) in zip(drive, np_run):
        sj, gj, bpj, pdj = jax_step(sj, f)
        assert_parity(gn.height, gj.height)
        assert_parity(gn.observed, gj.observed)
        assert_parity(bpn, bpj)
        assert_parity(pdn, pdj)
    # vmap over robots + scan over time gives the same as the single-robot loop
    frames = jax.tree.map(lambda *x: jnp.stack(x), *drive)  # (T, ...)
    frames = jax.tree.map(lambda a: jnp.stack([a, a], axis=1), frames)  # (T, B=2, ...)
    run = F.jax_scan_fn(CAM, FP)
    s_end, bp_t, pd_t = run(F.batch_state(FP, 2), frames)
    for k in range(len(drive)):
        assert_parity(np_run[k][2], bp_t[k, 1])
        assert_parity(np_run[k][3], pd_t[k, 0])
    np.testing.assert_allclose(np.asarray(s_end.cnt[0]), np_run[-1][0].cnt)
