"""The exact sphere-box contact against native MuJoCo's own, and inside MJX steps; its
scope: only functions traced inside `sphere_box_contacts()` (the MJX backend's) get it,
other MJX scenes of the process keep MJX's own routine."""

import threading
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import collision_driver
from mujoco.mjx._src.collision_convex import sphere_convex
from mujoco.mjx._src.types import GeomType

from emu_mjx import build_terrain, flat_spec, make_backend, mjx_collision
from emu_mjx.mjx_collision import PINNED_MJX_VERSION, UnsupportedMjxError, sphere_box_contact, sphere_box_contacts

_KEY = (GeomType.SPHERE, GeomType.BOX)

_XML = """<mujoco><worldbody>
  <geom name="box" type="box" size="{hx} {hy} {hz}" pos="0 0 0" euler="{ex} {ey} {ez}"/>
  <body name="ball" pos="0 0 1"><freejoint/><geom name="ball" type="sphere" size="{r}"/></body>
</worldbody></mujoco>"""


def _native_contact(half, euler, radius, centre):
    m = mujoco.MjModel.from_xml_string(_XML.format(hx=half[0], hy=half[1], hz=half[2], ex=euler[0], ey=euler[1],
                                                   ez=euler[2], r=radius))
    d = mujoco.MjData(m)
    d.qpos[:3] = centre
    mujoco.mj_forward(m, d)
    if d.ncon == 0:
        return None
    c = d.contact[0]
    box_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "box")
    n = c.frame[:3].copy()
    if c.geom1 == box_id:  # MuJoCo's normal points geom1 -> geom2; ours sphere -> box
        n = -n
    return c.dist, c.pos.copy(), n, d.geom_xmat[box_id].reshape(3, 3).copy(), d.geom_xpos[box_id].copy()


def test_sphere_box_contact_matches_native_mujoco():
    rng = np.random.default_rng(0)
    checked = inside = 0
    for _ in range(300):
        half = rng.uniform(0.03, 0.5, 3)
        euler = rng.uniform(-np.pi, np.pi, 3) * (rng.random() < 0.5)  # half the boxes axis-aligned
        radius = rng.uniform(0.02, 0.1)
        centre = rng.uniform(-1.0, 1.0, 3) * (half + radius)
        ref = _native_contact(half, euler, radius, centre)
        if ref is None:
            continue
        dist, pos, n, mat, bpos = ref
        got = sphere_box_contact(jnp.asarray(centre), radius, jnp.asarray(bpos), jnp.asarray(mat), jnp.asarray(half))
        np.testing.assert_allclose(float(got[0]), dist, atol=2e-6)
        np.testing.assert_allclose(np.asarray(got[2]), n, atol=2e-5)
        np.testing.assert_allclose(np.asarray(got[1]), pos, atol=2e-5)
        checked += 1
        inside += bool(np.all(np.abs(mat.T @ (centre - bpos)) < half))
    assert checked > 100 and inside > 5


def test_separated_sphere_has_positive_distance():
    d, _, n = sphere_box_contact(jnp.array([0.0, 0.0, 0.3]), 0.1, jnp.zeros(3), jnp.eye(3), jnp.array([0.1, 0.1, 0.1]))
    assert float(d) == pytest.approx(0.1, abs=1e-6)
    np.testing.assert_allclose(np.asarray(n), [0, 0, -1], atol=1e-6)


def _entry():
    """MJX's (sphere, box) collision function as the table holds it now."""
    return collision_driver._COLLISION_FUNC[_KEY]


def _ball_on_box():
    """A ball dropped onto a rotated box: the MuJoCo model and its start state."""
    m = mujoco.MjModel.from_xml_string(_XML.format(hx=0.2, hy=0.3, hz=0.1, ex=0.2, ey=-0.1, ez=0.7, r=0.05))
    d0 = mujoco.MjData(m)
    d0.qpos[:3] = [0.05, -0.04, 0.16]
    return m, d0


def _drop(m, d0, step=None, n=150):
    """qpos (7,) after n MJX steps; `step` defaults to a new jitted function, traced on its
    first call with the table of that moment."""
    step = step or jax.jit(lambda mx, d: mjx.step(mx, d))
    mx, d = mjx.put_model(m), mjx.put_data(m, d0)
    for _ in range(n):
        d = step(mx, d)
    return np.asarray(d.qpos)


def test_mjx_step_with_exact_sphere_box_matches_mjx_sphere_convex():
    """A few MJX steps traced inside the scope (the exact contact) agree with MJX's own."""
    m, d0 = _ball_on_box()
    assert _entry() is sphere_convex
    generic = _drop(m, d0)
    with sphere_box_contacts():
        assert _entry() is not sphere_convex
        exact = _drop(m, d0)
    assert _entry() is sphere_convex
    assert np.all(np.isfinite(exact))
    np.testing.assert_allclose(exact, generic, atol=1e-4)
    assert not np.array_equal(exact, generic)  # the scope did change the routine
    assert exact[2] < 0.16  # it fell onto the box and rests there, not through it
    assert exact[2] > 0.05


def test_user_mjx_scene_keeps_mjx_own_collision():
    """A user's scene stepped before, inside (already traced, or traced in another thread)
    and after a scope gives bitwise the result of MJX's own, unpatched table."""
    m, d0 = _ball_on_box()
    assert _entry() is sphere_convex
    reference = _drop(m, d0)  # unpatched table
    user_step = jax.jit(lambda mx, d: mjx.step(mx, d))
    mx, d = mjx.put_model(m), mjx.put_data(m, d0)
    d = user_step(mx, d)  # traced here, outside the scope
    with sphere_box_contacts():
        for _ in range(74):
            d = user_step(mx, d)
        with ThreadPoolExecutor(1) as pool:
            other_thread = pool.submit(_drop, m, d0).result()
    assert _entry() is sphere_convex
    for _ in range(75):
        d = user_step(mx, d)
    np.testing.assert_array_equal(np.asarray(d.qpos), reference)
    np.testing.assert_array_equal(other_thread, reference)
    np.testing.assert_array_equal(_drop(m, d0), reference)  # traced after the scope


def test_mjx_backend_traces_with_exact_contact(monkeypatch):
    """Tracing the backend's rollout calls `sphere_box_contact`; the table is MJX's own
    before and after."""
    be = make_backend("mjx", [build_terrain(flat_spec())])
    calls = []

    def counted(*args):
        calls.append(threading.get_ident())
        return sphere_box_contact(*args)

    monkeypatch.setattr(mjx_collision, "sphere_box_contact", counted)
    assert _entry() is sphere_convex
    qpos0 = np.asarray(be.mj_model.qpos0, np.float32)
    jax.make_jaxpr(be.action_fn())(be._blocks[0], be._origins[0], qpos0, np.zeros(10, np.float32),
                                   np.array([3.0, 3.0], np.float32), np.float32(1.0))
    assert calls and set(calls) == {threading.get_ident()}
    assert _entry() is sphere_convex


def _dot_precisions(jaxpr) -> list:
    """The precision of every dot_general in a closed jaxpr and its sub-jaxprs (scan, cond, jit)."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(eqn.params.get("precision"))
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", None)  # a ClosedJaxpr's Jaxpr
                if hasattr(inner, "eqns"):
                    out += _dot_precisions(inner)
    return out


def test_backend_and_sysid_rollouts_trace_full_precision_matmuls():
    """Every matrix product of the MJX backend's step and of the differentiable rollout's
    forward-mode loss is traced at HIGHEST precision (no TF32 on a GPU); a plain MJX step
    traced outside the scope keeps JAX's default."""
    from emu_mjx import PhysicsParams, RobotParams
    from emu_mjx.reality import drive_logs, hidden_reality
    from emu_mjx.sysid import DifferentiableRollout, SysidConfig, log_batch

    highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
    be = make_backend("mjx", [build_terrain(flat_spec())])
    qpos0 = np.asarray(be.mj_model.qpos0, np.float32)
    closed = jax.make_jaxpr(be.action_fn())(be._blocks[0], be._origins[0], qpos0, np.zeros(10, np.float32),
                                            np.array([3.0, 3.0], np.float32), np.float32(1.0))
    backend_dots = _dot_precisions(closed.jaxpr)
    assert backend_dots and all(p == highest for p in backend_dots)

    log = drive_logs(hidden_reality(0, perturb=("motor_torque",)), [flat_spec()], 2, seed=0)
    ro = DifferentiableRollout(log.terrains, RobotParams(), PhysicsParams(), SysidConfig(params=("motor_torque",)))
    batch = log_batch(log, ro.robot, ro.physics)
    loss_dots = _dot_precisions(jax.make_jaxpr(ro.loss)(ro.nominal, batch).jaxpr)
    assert loss_dots and all(p == highest for p in loss_dots)

    plain = jax.make_jaxpr(mjx.step)(be.model, mjx.make_data(be.model)).jaxpr
    assert any(p != highest for p in _dot_precisions(plain))


def test_nested_scopes_patch_once_and_restore_at_the_outermost_exit():
    with sphere_box_contacts():
        patched = _entry()
        assert patched is not sphere_convex and patched.ncon == sphere_convex.ncon
        with sphere_box_contacts():
            assert _entry() is patched
        assert _entry() is patched
    assert _entry() is sphere_convex


def test_table_restored_after_exception_inside_scope():
    with pytest.raises(ValueError, match="inside the scope"):
        with sphere_box_contacts():
            with sphere_box_contacts():
                assert _entry() is not sphere_convex
                raise ValueError("inside the scope")
    assert _entry() is sphere_convex

    def open_scope():
        with sphere_box_contacts():
            return _entry() is not sphere_convex

    with ThreadPoolExecutor(1) as pool:  # the lock was released: another thread opens a scope
        assert pool.submit(open_scope).result(timeout=30)
    assert _entry() is sphere_convex


def test_other_mjx_version_is_refused(monkeypatch):
    monkeypatch.setattr(mjx_collision, "_installed_mjx_version", lambda: "3.99.0")
    with pytest.raises(UnsupportedMjxError, match=r"mujoco-mjx==3\.17\.0; found mujoco-mjx 3\.99\.0"):
        with sphere_box_contacts():
            pass
    assert _entry() is sphere_convex
    with pytest.raises(UnsupportedMjxError, match="3.99.0"):
        make_backend("mjx", [build_terrain(flat_spec())])


def test_unexpected_collision_table_is_refused(monkeypatch):
    monkeypatch.delitem(collision_driver._COLLISION_FUNC, _KEY)
    with pytest.raises(UnsupportedMjxError, match=r"no \(sphere, box\) entry"):
        with sphere_box_contacts():
            pass
    assert _KEY not in collision_driver._COLLISION_FUNC

    def someone_elses(m, d, key, geom):
        raise AssertionError("not called")

    monkeypatch.setitem(collision_driver._COLLISION_FUNC, _KEY, someone_elses)
    with pytest.raises(UnsupportedMjxError, match="something else patched it"):
        with sphere_box_contacts():
            pass
    assert _entry() is someone_elses


def test_pinned_version_is_the_project_pin():
    """constraints.txt pins the version the patch is written against; pyproject's range holds it."""
    from packaging.requirements import Requirement

    root = Path(__file__).resolve().parents[2]
    deps = [Requirement(d) for d in tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]]
    assert [d.specifier.contains(PINNED_MJX_VERSION) for d in deps if d.name in ("mujoco", "mujoco-mjx")] == [True] * 2
    assert f"mujoco-mjx=={PINNED_MJX_VERSION}" in (root / "constraints.txt").read_text().split()
    assert f"mujoco=={PINNED_MJX_VERSION}" in (root / "constraints.txt").read_text().split()
