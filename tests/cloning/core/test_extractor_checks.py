"""Conformance checks every registered feature extractor passes (`features.EXTRACTORS`), in
the manner of scikit-learn's estimator checks: a name, a label and a version; a spec of
unique names with units and descriptions that carries the extractor's name and version;
a float32 vector as long as the spec says; its numpy and jax.numpy versions equal on
random grids with holes (NaN where NaN, else within 1e-5); and `step_extractor`'s vector,
all NaN on a dropped frame and, for the extractors `step` computes, `step`'s. An
extractor registered at test time passes them too and is usable by `LearnerController`."""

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
GOAL = (-0.5, 0.5, 0.0)
CELL, ORIGIN = 0.005, np.array([-1.0, -1.0])


def _frame(att, pose, goal=GOAL, rng=None):
    f32 = np.float32
    r = np.zeros((144, 176), f32) if rng is None else rng
    return S.Frame(r, np.zeros((144, 176), f32), np.asarray(att, f32), np.asarray(pose, f32), np.asarray(goal, f32))


@pytest.fixture(scope="module")
def grids():
    """Four random rough robot grids (10 cm blocks + 2 mm noise), observed 2 % to 92 %, and frames."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(4):
        blocks = rng.integers(0, 5, (16, 8)) * 0.025
        hh = np.kron(blocks, np.ones((10, 10)))[: WP.nx, : WP.ny] + 0.002 * rng.standard_normal((WP.nx, WP.ny))
        obs = rng.random((WP.nx, WP.ny)) < (0.02 + 0.3 * k)
        grid = W.RobotGrid(np.where(obs, hh, np.nan).astype(np.float32), obs.astype(np.float32))
        out.append((grid, _frame((0.01 * k, -0.02, 0.1), (0.1, 0.05 * k, 0.3))))
    return out


@pytest.fixture(scope="module")
def drive():
    """Three noisy frames of a drive over a 5 cm block, then a dropped one (a negative range)."""
    h = np.zeros((400, 500), np.float32)
    h[190:210, 270:290] = 0.05
    g = np.random.default_rng(0)
    frames = [S.sense_numpy(g, h, CELL, ORIGIN, np.array([x, 0.0, 0.10]), np.eye(3), GOAL, S.SensorParams())
              for x in (-0.4, -0.2, 0.0)]
    bad = frames[-1]._replace(range=np.where(np.arange(176) == 5, -1.0, frames[-1].range).astype(np.float32))
    return frames + [bad]


# ------------------------------------------------------------------------------ the checks


def check_names(name: str, grids, drive) -> None:
    """Registered under its own name, with a label and a version, both in its spec."""
    ext = F.extractor(name)
    assert isinstance(ext, F.Extractor) and ext.name == name
    for v in (ext.label, ext.version):
        assert isinstance(v, str) and v.strip()
    spec = ext.spec(FP)
    assert spec.extractor == name and spec.version == ext.version
    assert len(spec) == ext.size(FP) > 0
    assert len(set(spec.names)) == len(spec.names) == len(spec.units) == len(spec.descriptions)
    assert spec.to_dict()["version"] == ext.version


def check_size_and_dtype(name: str, grids, drive) -> None:
    """The numpy vector: (size,) float32 on every grid."""
    ext = F.extractor(name)
    for grid, frame in grids:
        x = ext.extract(grid, frame, FP, np)
        assert x.shape == (ext.size(FP),) and x.dtype == np.float32


def check_numpy_jax_agree(name: str, grids, drive) -> None:
    """jax.numpy under jit and vmap gives the numpy vector: NaN where NaN, else within 1e-5."""
    ext = F.extractor(name)
    G = jax.tree.map(lambda *x: jnp.stack(x), *[g for g, _ in grids])
    Fr = jax.tree.map(lambda *x: jnp.stack(x), *[f for _, f in grids])
    xj = np.asarray(jax.jit(jax.vmap(lambda g, f: ext.extract(g, f, FP, jnp)))(G, Fr))
    assert xj.shape == (len(grids), ext.size(FP)) and xj.dtype == np.float32
    for k, (grid, frame) in enumerate(grids):
        x = ext.extract(grid, frame, FP, np)
        np.testing.assert_array_equal(np.isnan(x), np.isnan(xj[k]))
        np.testing.assert_allclose(x[~np.isnan(x)], xj[k][~np.isnan(xj[k])], rtol=0, atol=1e-5)


def check_step_extractor(name: str, grids, drive) -> None:
    """`step_extractor` fuses the frame and gives the extractor's vector of the fused grid
    (for `STEP_EXTRACTORS`, `step`'s), all NaN on a dropped frame."""
    ext = F.extractor(name)
    st = st1 = W.init_state(WP)
    for frame in drive:
        st, grid, x = F.step_extractor(st, frame, CAM, name, FP, np)
        st1, grid1, *vectors = F.step(st1, frame, CAM, FP, np)
        np.testing.assert_array_equal(grid.height, grid1.height)
        if name in F.STEP_EXTRACTORS:
            np.testing.assert_array_equal(x, vectors[F.STEP_EXTRACTORS.index(name)])
        if st.flags & (W.FLAG_BAD_RANGE | W.FLAG_BAD_POSE):
            assert x.shape == (ext.size(FP),) and np.all(np.isnan(x))
        else:
            np.testing.assert_array_equal(x, ext.extract(grid, frame, FP, np))
    assert st.flags & W.FLAG_BAD_RANGE  # the last frame was dropped


CHECKS = (check_names, check_size_and_dtype, check_numpy_jax_agree, check_step_extractor)


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", list(F.EXTRACTORS))
def test_registered_extractor(name, check, grids, drive):
    check(name, grids, drive)


def test_the_paper_extractors_are_registered_and_stepped():
    assert set(F.STEP_EXTRACTORS) == {"block_patterns", "planes_deviations"} <= set(F.EXTRACTORS)
    assert F.EXTRACTORS["block_patterns"].version == F.BP_VERSION
    assert F.EXTRACTORS["planes_deviations"].version == F.PD_VERSION
    from cloning.learn import dataset

    assert dataset.EXTRACTORS == F.STEP_EXTRACTORS  # the dataset's columns: the extractors step computes


# ------------------------------------------------------------------------------ an extractor of one's own


def _coverage_spec(params: F.FeatureParams = F.FeatureParams()) -> F.FeatureSpec:
    names, units, desc = ["observed_fraction"], ["1"], ["fraction of the robot grid's cells observed"]
    for n, u, d in F.COMMON:
        names.append(n), units.append(u), desc.append(d)
    return F.FeatureSpec("coverage", "cov-0.1", tuple(names), tuple(units), tuple(desc), {})


def _coverage(grid, frame, params: F.FeatureParams = F.FeatureParams(), xp=np):
    frac = xp.mean(grid.observed).reshape(1)
    return xp.concatenate([frac.astype(xp.float32), F.common_features(frame, xp)])


def test_an_extractor_registered_at_test_time_passes_the_checks(grids, drive):
    from cloning.evaluate.learner_controller import LearnerController
    from cloning.learn.learners import fit_learner

    ext = F.Extractor("coverage", "Coverage", "cov-0.1", _coverage_spec, _coverage)
    assert F.register_extractor(ext) is ext
    try:
        with pytest.raises(ValueError, match="registered already"):
            F.register_extractor(ext)
        for check in CHECKS:
            check("coverage", grids, drive)
        model = fit_learner("j48", np.random.default_rng(0).random((20, 5)), np.arange(20) % 8)
        ctl = LearnerController(model, "j48 on coverage", extractor="coverage")
        assert ctl.extractor == "coverage"
    finally:
        assert F.unregister_extractor("coverage") is ext
    assert "coverage" not in F.EXTRACTORS
    with pytest.raises(ValueError, match="extractor"):
        F.extractor("coverage")


def test_bad_extractors_are_refused():
    with pytest.raises(ValueError, match="Extractor.version"):
        F.register_extractor(F.Extractor("x", "X", "", _coverage_spec, _coverage))
    with pytest.raises(ValueError, match="functions"):
        F.register_extractor(F.Extractor("x", "X", "1", _coverage_spec, None))
    with pytest.raises(ValueError, match="expected an Extractor"):
        F.register_extractor(("x", "X", "1", _coverage_spec, _coverage))
    with pytest.raises(ValueError, match="extractor"):
        F.unregister_extractor("no_such_extractor")


# ------------------------------------------------------------------------------ the extractors beside the paper's


def test_paper_both_is_the_two_paper_vectors_together(grids):
    """`paper_both` = Block Patterns (its common features included), then Planes and
    Deviations without them: the dataset's paper columns, in the dataset's order."""
    from cloning.learn.dataset import feature_columns

    for grid, frame in grids:
        bp, pd = F.block_patterns(grid, frame, FP, np), F.planes_deviations(grid, frame, FP, np)
        np.testing.assert_array_equal(F.paper_both(grid, frame, FP, np), np.concatenate([bp, pd[:-len(F.COMMON)]]))
    spec = F.paper_both_spec(FP)
    assert spec.names == feature_columns(FP) and len(spec) == 484 + 100 - 4 and spec.names.count("pitch") == 1
    assert spec.version == F.BP_VERSION + "+" + F.PD_VERSION


def test_height_patch_cells_are_the_direct_means_of_a_hand_made_grid():
    """On a hand-made 1 cm grid: each 10 cm cell's height is the plain mean of its observed
    fine cells (NaN below 10 % observed) and its unknown fraction 1 - observed / 100,
    computed here cell by cell with a loop; the cells run i along x (rear first), j
    across y (right first)."""
    rng = np.random.default_rng(5)
    h = (rng.integers(0, 5, (WP.nx, WP.ny)) * 0.025 + 0.001 * rng.standard_normal((WP.nx, WP.ny))).astype(np.float32)
    obs = rng.random((WP.nx, WP.ny)) < (rng.random((15, 8)) ** 2).repeat(10, 0).repeat(10, 1)  # a coverage per cell
    obs[:10, :10] = True  # cell (0, 0): all seen
    obs[10:20, :10] = False
    obs[10, :5] = True  # cell (1, 0): 5 of 100 seen, unknown
    obs[20:30, :10] = False  # cell (2, 0): never seen
    obs[30:40, :10] = False
    obs[30, :10] = obs[31, :2] = True  # cell (3, 0): 12 of 100 seen, known
    grid = W.RobotGrid(np.where(obs, h, np.nan).astype(np.float32), obs.astype(np.float32))
    frame = _frame((0.01, -0.02, 0.1), (0.1, 0.05, 0.3))
    x = F.height_patch(grid, frame, FP, np)
    spec = F.height_patch_spec(FP)
    assert x.shape == (2 * 15 * 8 + 4,) and len(spec) == len(x)
    for i in range(15):
        for j in range(8):
            seen = obs[10 * i:10 * i + 10, 10 * j:10 * j + 10]
            mean = h[10 * i:10 * i + 10, 10 * j:10 * j + 10][seen].mean() if seen.mean() >= 0.1 else np.nan
            got_h, got_u = x[spec.index(f"hp_x{i:02d}_y{j:02d}_height")], x[spec.index(f"hp_x{i:02d}_y{j:02d}_unknown")]
            np.testing.assert_allclose(got_h, mean, rtol=0, atol=2e-6, err_msg=f"cell ({i}, {j})")
            np.testing.assert_allclose(got_u, 1.0 - seen.mean(), rtol=0, atol=1e-6)
    u = x[120:240].reshape(15, 8)
    assert u[0, 0] == 0 and u[2, 0] == 1 and np.isnan(x[:120].reshape(15, 8)[[1, 2], 0]).all()
    assert np.isfinite(x[3 * 8]) and 0.1 < np.isnan(x[:120]).mean() < 0.9  # known and unknown cells both
    np.testing.assert_array_equal(x[-4:], F.common_features(frame))
    assert spec.units[0] == "m" and spec.units[120] == "" and "x=-0.70, y=-0.35" in spec.descriptions[0]


def test_step_vectors_is_step_for_the_paper_pair_and_extracts_the_others(drive):
    """`step_vectors`: for `STEP_EXTRACTORS` the vectors of `step`; for others each
    extractor's vector of the same fused grid, all NaN on the dropped frame."""
    names = ("height_patch", "planes_deviations", "paper_both")
    st = st1 = st2 = W.init_state(WP)
    for frame in drive:
        st, grid, vs = F.step_vectors(st, frame, CAM, names, FP, np)
        st1, grid1, bp, pd = F.step(st1, frame, CAM, FP, np)
        st2, _, pair = F.step_vectors(st2, frame, CAM, F.STEP_EXTRACTORS, FP, np)
        np.testing.assert_array_equal(grid.height, grid1.height)
        for a, b in zip(pair, (bp, pd)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(vs[1], pd)
        for v, n in zip(vs, names):
            want = F.extractor(n).extract(grid, frame, FP, np)
            np.testing.assert_array_equal(v, np.full_like(want, np.nan) if st.flags & W.FLAG_BAD_RANGE else want)
    assert st.flags & W.FLAG_BAD_RANGE and np.isfinite(vs[0]).sum() == 0
