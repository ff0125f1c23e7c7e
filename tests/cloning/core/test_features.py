"""Feature extractors: flat floor, a single raised block, planes, deviations, coverage, spec, parity."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cloning.core import features as F
from cloning.core import world_model as W
from emu_mjx import sensors as S

FP = F.FeatureParams()
WP = FP.world
CAM = W.Camera(*S.camera_arrays(S.SensorParams()))
BP_SPEC = F.block_patterns_spec(FP)
PD_SPEC = F.planes_deviations_spec(FP)
GOAL = (-0.5, 0.5, 0.0)
CELL = 0.005  # also exercises a 5 mm terrain grid
ORIGIN = np.array([-1.0, -1.0])


def frame_of(att=(0.0, 0.0, 0.0), pose=(0.0, 0.0, 0.0), goal=GOAL):
    f32 = np.float32
    return S.Frame(np.zeros((144, 176), f32), np.zeros((144, 176), f32), np.asarray(att, f32),
                   np.asarray(pose, f32), np.asarray(goal, f32))


def drive_features(heights, poses, params):
    st = W.init_state(WP)
    g = np.random.default_rng(0)
    for x, y in poses:
        f = S.sense_numpy(g, heights, CELL, ORIGIN, np.array([x, y, 0.10]), np.eye(3), GOAL, params)
        st, grid, bp, pd = F.step_checked(st, f, CAM, FP)
    return grid, bp, pd


def bp_grid(bp):
    return bp[:480].reshape(30, 16)


@pytest.fixture(scope="module")
def flat():
    h = np.zeros((400, 500), np.float32)
    return drive_features(h, [(-0.4, 0.0), (-0.2, 0.0), (0.0, 0.0)], S.SensorParams())


def test_spec_names_units_version():
    assert len(BP_SPEC) == 16 * 30 + 4 and len(PD_SPEC) == len(FP.regions) * 6 + 4
    for spec in (BP_SPEC, PD_SPEC):
        assert len(set(spec.names)) == len(spec.names) == len(spec.units) == len(spec.descriptions)
        assert set(spec.units) <= {"m", "rad"}
        d = json.loads(spec.to_json())
        assert d["version"] == spec.version and d["features"][0]["name"] == spec.names[0]
    assert BP_SPEC.names[0] == "bp_x00_y00" and BP_SPEC.names[-4:] == ("pitch", "roll", "heading_error", "corridor_offset")
    assert PD_SPEC.index("a_wheel_fl_height") == 0 and PD_SPEC.version == F.PD_VERSION
    assert {r.set for r in FP.regions} == {"A", "B"}


def test_block_patterns_flat_floor_is_zero(flat):
    grid, bp, pd = flat
    b = bp_grid(bp)
    known = np.isfinite(b)
    assert known[15:].mean() > 0.9  # ground ahead and under the robot is seen
    # noisy sensors (range, attitude 0.2 deg, tracker 5 mm): "about zero"
    assert np.abs(b[known]).max() < 0.01 and np.abs(np.median(b[known])) < 0.003
    heights = pd[: len(FP.regions) * 6].reshape(-1, 6)
    ok = np.isfinite(heights[:, 0])
    assert ok.sum() >= 10 and np.abs(heights[ok, 0]).max() < 0.003
    assert np.nanmax(heights[:, 1]) < np.deg2rad(1.5)  # slopes ~0


def test_block_patterns_single_block_exact_cells():
    """A 10 x 10 x 5 cm block at x in [0.35, 0.45], y in [-0.05, 0.05] (robot at the origin):
    the block's height in exactly the four cells it covers, ~0 in every other known cell."""
    h = np.zeros((400, 500), np.float32)
    j0, i0 = int(round(1.35 / CELL)), int(round(0.95 / CELL))
    h[i0 : i0 + 20, j0 : j0 + 20] = 0.05
    _, bp, pd = drive_features(h, [(0.0, 0.0)], S.SensorParams().noiseless())
    b = bp_grid(bp)
    cover = np.zeros_like(b, bool)
    cover[22:24, 7:9] = True  # x in [0.35, 0.45] -> i = 22, 23; y in [-0.05, 0.05] -> j = 7, 8
    np.testing.assert_allclose(b[cover], 0.05, atol=0.002)
    other = ~cover & np.isfinite(b)
    assert other.sum() > 150 and np.abs(b[other]).max() < 0.002
    assert np.isnan(b[24, 7:9]).all()  # shadow behind the block: unknown, not zero
    # Planes and Deviations sees the block as the greatest deviation ahead
    k = PD_SPEC.index("b_ahead_dev_x")
    dx, dy, dz = pd[k : k + 3]
    assert 0.35 < dx < 0.45 and -0.05 < dy < 0.05 and 0.03 < dz < 0.06


def synthetic_grid(fn, observed=None):
    gx, gy = WP.grid_centres()
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    h = fn(X, Y).astype(np.float32)
    obs = np.ones_like(h) if observed is None else observed.astype(np.float32)
    return W.RobotGrid(np.where(obs > 0, h, np.nan).astype(np.float32), obs)


def test_planes_slope_direction_and_deviation():
    slope = np.deg2rad(8.0)
    ang = np.deg2rad(30.0)  # uphill towards forward-left
    plane = lambda X, Y: 0.02 + np.tan(slope) * (np.cos(ang) * X + np.sin(ang) * Y)  # noqa: E731
    grid = synthetic_grid(plane)
    pd = F.planes_deviations(grid, frame_of(), FP)
    r = PD_SPEC.index("b_ahead_height")
    hgt, s, sd, dx, dy, dz = pd[r : r + 6]
    reg = [q for q in FP.regions if q.name == "b_ahead"][0]
    assert hgt == pytest.approx(plane(0.5 * (reg.x0 + reg.x1), 0.5 * (reg.y0 + reg.y1)), abs=1e-4)
    assert s == pytest.approx(slope, abs=1e-3) and sd == pytest.approx(ang, abs=1e-3)
    assert dz == 0.0  # a perfect plane has no deviation
    # a 3 cm spike in one 2 cm lattice cell
    spike = lambda X, Y: plane(X, Y) + np.where((np.abs(X - 0.50) < 0.01) & (np.abs(Y + 0.11) < 0.01), 0.03, 0.0)  # noqa: E731
    pd = F.planes_deviations(synthetic_grid(spike), frame_of(), FP)
    dx, dy, dz = pd[r + 3 : r + 6]
    assert dx == pytest.approx(0.50, abs=0.011) and dy == pytest.approx(-0.11, abs=0.011)
    assert 0.02 < dz < 0.031


def test_coverage_threshold_makes_unknown():
    gx, gy = WP.grid_centres()
    obs = np.zeros((WP.nx, WP.ny), bool)
    obs[:, :8] = True  # only a 8 cm strip on the right is observed (10 % of 0.8 m)
    grid = synthetic_grid(lambda X, Y: 0 * X, obs)
    bp = F.block_patterns(grid, frame_of(), FP)
    b = bp_grid(bp)
    assert np.isfinite(b[:, 0]).all() and np.isfinite(b[:, 1]).all()  # 100 % and 60 %
    assert np.isnan(b[:, 2:]).all()
    pd = F.planes_deviations(grid, frame_of(), FP)
    for name in ("b_left", "a_left", "a_wheel_fl"):
        k = PD_SPEC.index(f"{name}_height")
        assert np.isnan(pd[k : k + 6]).all()
    k = PD_SPEC.index("b_ahead_height")  # 8 of 80 cm observed: exactly 10 % -> known
    assert np.isfinite(pd[k])


def test_common_features():
    f = frame_of(att=(0.1, -0.2, 3.0), pose=(1.0, 0.3, 3.0), goal=(-0.2, 0.4, -3.0))
    c = F.common_features(f)
    np.testing.assert_allclose(c[:2], [-0.2, 0.1])
    assert c[2] == pytest.approx(2 * np.pi - 6.0, abs=1e-5)  # wrapped, turn left
    assert c[3] == pytest.approx(0.2)


@pytest.fixture(scope="module")
def jax_extract():
    return jax.jit(jax.vmap(lambda g, f: (F.block_patterns(g, f, FP, jnp), F.planes_deviations(g, f, FP, jnp))))


def test_extractors_parity_numpy_jax(jax_extract):
    """Random rough grids with holes: numpy and jax.numpy equal within 1e-5, NaN where NaN."""
    rng = np.random.default_rng(3)
    grids, frames = [], []
    for k in range(4):
        blocks = rng.integers(0, 5, (16, 8)) * 0.025
        hh = np.kron(blocks, np.ones((10, 10)))[: WP.nx, : WP.ny] + 0.002 * rng.standard_normal((WP.nx, WP.ny))
        obs = rng.random((WP.nx, WP.ny)) < (0.02 + 0.3 * k)
        grids.append(W.RobotGrid(np.where(obs, hh, np.nan).astype(np.float32), obs.astype(np.float32)))
        frames.append(frame_of(att=(0.01 * k, -0.02, 0.1), pose=(0.1, 0.05 * k, 0.3), goal=GOAL))
    G = jax.tree.map(lambda *x: jnp.stack(x), *grids)
    Fr = jax.tree.map(lambda *x: jnp.stack(x), *frames)
    bpj, pdj = map(np.asarray, jax_extract(G, Fr))
    for k in range(4):
        for a, b in ((F.block_patterns(grids[k], frames[k], FP), bpj[k]), (F.planes_deviations(grids[k], frames[k], FP), pdj[k])):
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
            np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=0, atol=1e-5)
    assert np.isnan(pdj[0]).mean() > np.isnan(pdj[3]).mean()


def test_views_png_and_rrd(tmp_path, flat):
    """A PNG of a frame and a rerun recording of a (two-step) drive are written."""
    from cloning.evaluate import views as V

    grid, bp, pd = flat
    f = S.sense_numpy(np.random.default_rng(0), np.zeros((400, 500), np.float32), CELL, ORIGIN,
                      np.array([0, 0, 0.1]), np.eye(3), GOAL, S.SensorParams())
    png = V.frame_png(str(tmp_path / "frame.png"), f, grid, bp)
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    terrain = (np.zeros((400, 500), np.float32), CELL, ORIGIN)
    rrd = V.record_drive(str(tmp_path / "drive.rrd"), [f, f], None, terrain, [grid, grid], [bp, bp], [pd, pd])
    assert (tmp_path / "drive.rrd").stat().st_size > 1000 and rrd.endswith(".rrd")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp_")]


def test_onboard_path_needs_no_jax():
    """world_model + features + array_api run with numpy alone (jax made unimportable)."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import sys
        sys.modules["jax"] = None  # any 'import jax' now raises ImportError
        import numpy as np
        from cloning.core import features as F, world_model as W
        rays = np.tile(np.array([0.6, 0.0, -0.8], np.float32), (144, 176, 1))
        cam = W.Camera(rays, np.array([-0.15, 0, 0.5], np.float32), 7.5)
        f32 = np.float32
        frame = type("Frame", (), dict(range=np.full((144, 176), 0.75, f32), attitude=np.zeros(3, f32),
                                       pose=np.zeros(3, f32), goal=np.array([-0.5, 0.5, 0], f32)))()
        st, grid, bp, pd = F.step_checked(W.init_state(), frame, cam)
        assert bp.shape == (484,) and pd.shape == (100,)
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=str(__import__("pathlib").Path(__file__).resolve().parents[3]))
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr


@pytest.mark.parametrize("f", [2, 5, 8])
def test_block_sums_bit_identical_to_reshape_and_sum(f):
    """_pool's strided block sums: the same bits as numpy's reshape-and-sum (incl. -0)."""
    g = np.random.default_rng(f)
    a = (g.normal(size=(30 * f, 16 * f)) * 10.0 ** g.uniform(-3, 3, (30 * f, 16 * f))).astype(np.float32)
    a[g.random(a.shape) < 0.3] = 0.0
    a[g.random(a.shape) < 0.3] *= -0.0
    a[:f, :f] = -0.0  # an all -0 block sums to +0
    nx, ny = a.shape
    want = a.reshape(nx // f, f, ny).sum(axis=1).reshape(nx // f, ny // f, f).sum(axis=2)
    got = F.block_sums(a, f)
    assert got.dtype == want.dtype and np.array_equal(got, want)
    assert np.array_equal(np.signbit(got), np.signbit(want))
