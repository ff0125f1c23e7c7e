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
