"""Sensors: camera geometry, JAX imager vs the exact numpy reference, noise, batching."""

import jax
import numpy as np
import pytest

from emu_mjx import sensors as S
from emu_mjx.scene import quat_to_matrix

P = S.SensorParams()
CELL = 0.01
ORIGIN = np.array([-0.5, -0.6], np.float32)


def stepfield(seed=0, nby=12, nbx=11, block=10):
    """Random stepfield of 10 cm blocks with heights k * 2.5 cm, 1 cm cells."""
    rng = np.random.default_rng(seed)
    b = rng.integers(0, 5, (nby, nbx)) * 0.025
    return np.kron(b, np.ones((block, block))).astype(np.float32)


@pytest.fixture(scope="module")
def render_j():
    return jax.jit(lambda h, c, o, p, R: S.render_range(h, c, o, p, R, P))


@pytest.fixture(scope="module")
def sense_batch():
    return S.render_batch_fn(P)


def test_geometry_footprint_and_rays():
    rays = S.pixel_rays_body(P)
    assert rays.shape == (144, 176, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    near, far = S.ground_footprint(P)
    assert 0.05 < near < 0.2 and 0.9 < far < 1.1  # sees flat ground to ~1 m ahead
    R = S.rpy_to_matrix(0.1, -0.2, 0.3)
    np.testing.assert_allclose(S.matrix_to_rpy(R), [0.1, -0.2, 0.3], atol=1e-6)
    # positive pitch = nose down: body x points below the horizon
    assert S.rpy_to_matrix(0.0, 0.2, 0.0)[2, 0] < 0


def test_flat_floor_matches_plane_intersection(render_j):
    h = np.zeros((120, 110), np.float32)
    p = np.array([0.0, 0.0, 0.10])
    R = S.rpy_to_matrix(0.0, 0.0, 0.0)
    rays = S.pixel_rays_body(P)
    z0 = P.mount[2] + 0.10
    truth = z0 / -rays[..., 2]
    r_np, _ = S.render_range_numpy(h, CELL, ORIGIN, p, R, P)
    r_j, _ = render_j(h, CELL, ORIGIN, p, R)
    np.testing.assert_allclose(r_np, truth, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(r_j), truth, rtol=1e-4, atol=1e-4)


def test_jax_imager_matches_numpy_reference_on_stepfield(render_j):
    """Tolerance: median |dr| < 1 mm, 99th percentile < 5 mm, no-return masks differ on
    < 0.5 % of pixels (silhouette edges: a ray grazing a block corner)."""
    h = stepfield(1)
    for rpy, p in [((0.03, -0.05, 0.1), (0.0, 0.0, 0.10)), ((-0.1, -0.25, -0.4), (0.1, 0.05, 0.17))]:
        R = S.rpy_to_matrix(*rpy)
        r_np, c_np = S.render_range_numpy(h, CELL, ORIGIN, np.array(p), R, P)
        r_j, c_j = map(np.asarray, render_j(h, CELL, ORIGIN, np.array(p), R))
        fin_np, fin_j = np.isfinite(r_np), np.isfinite(r_j)
        assert np.mean(fin_np != fin_j) < 0.005
        d = np.abs(r_np - r_j)[fin_np & fin_j]
        assert np.median(d) < 1e-3 and np.percentile(d, 99) < 5e-3
        assert np.mean(np.abs(c_np - c_j)[fin_np & fin_j] > 0.05) < 0.02


def test_no_return_when_looking_up():
    """Nose up 35 deg: the top rows look above the horizon -> NaN (no return)."""
    h = np.zeros((50, 50), np.float32)
    R = S.rpy_to_matrix(0.0, -0.6, 0.0)
    r, _ = S.render_range_numpy(h, CELL, ORIGIN, np.array([0, 0, 0.1]), R, P)
    assert np.isnan(r[0]).all() and np.isfinite(r[-1]).all()
    assert np.nanmax(r) <= P.max_range


def test_sense_batched_noise_reproducible(sense_batch, render_j):
    hs = np.stack([stepfield(2), stepfield(3)])
    B = 4
    H = np.stack([hs[0], hs[1], hs[0], hs[1]])
    cells = np.full(B, CELL, np.float32)
    origins = np.tile(ORIGIN, (B, 1))
    ps = np.array([[0, 0, 0.1], [0.05, 0.0, 0.12], [0, 0.1, 0.1], [0.1, -0.1, 0.1]], np.float32)
    Rs = np.stack([S.rpy_to_matrix(0.0, 0.02 * i, 0.1 * i) for i in range(B)]).astype(np.float32)
    goal = np.tile(np.array([-0.3, 0.3, 0.0], np.float32), (B, 1))
    keys = jax.random.split(jax.random.key(7), B)
    f1 = sense_batch(keys, H, cells, origins, ps, Rs, goal)
    f2 = sense_batch(keys, H, cells, origins, ps, Rs, goal)
    assert f1.range.shape == (B, 144, 176) and f1.attitude.shape == (B, 3) and f1.goal.shape == (B, 3)
    np.testing.assert_array_equal(np.asarray(f1.range), np.asarray(f2.range))
    f3 = sense_batch(jax.random.split(jax.random.key(8), B), H, cells, origins, ps, Rs, goal)
    assert not np.allclose(np.asarray(f1.range), np.asarray(f3.range), equal_nan=True)
    refl = np.asarray(f1.reflectance)
    assert refl.min() >= 0 and refl.max() <= 1 and refl.mean() > 0.05
    # noisy range close to the noise-free render of the same robot
    r_true, _ = render_j(H[1], CELL, ORIGIN, ps[1], Rs[1])
    d = np.asarray(f1.range[1]) - np.asarray(r_true)
    assert np.nanmedian(np.abs(d)) < 0.01
    # reflectance falls off with range (upper rows are farther)
    assert refl[:, :20].mean() < refl[:, -20:].mean()
    # measured attitude / pose close to truth
    rpy = S.matrix_to_rpy(Rs[2].astype(np.float64))
    assert np.abs(np.asarray(f1.attitude[2]) - rpy).max() < np.deg2rad(5)
    assert np.abs(np.asarray(f1.pose[2, :2]) - ps[2, :2]).max() < 0.05


def test_sense_numpy_twin():
    g = np.random.default_rng(0)
    f = S.sense_numpy(g, stepfield(4), CELL, ORIGIN, np.array([0, 0, 0.1]), np.eye(3), (-0.3, 0.3, 0.0), P)
    assert f.range.shape == (144, 176) and f.range.dtype == np.float32
    assert f.reflectance.min() >= 0 and f.reflectance.max() <= 1
    assert np.isfinite(f.attitude).all() and np.isfinite(f.pose).all()


def test_quat_to_matrix_matches_rpy():
    R = S.rpy_to_matrix(0.1, -0.2, 0.7)
    # quaternion from the matrix (w > 0 branch)
    w = np.sqrt(1 + np.trace(R)) / 2
    q = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
    np.testing.assert_allclose(quat_to_matrix(q, np), R, atol=1e-12)
