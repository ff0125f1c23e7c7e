"""The exact sphere-box contact against native MuJoCo's own, and inside MJX steps."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from emu_mjx.mjx_collision import install_sphere_box, restore_mjx_sphere_box, sphere_box_contact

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


def test_mjx_step_with_exact_sphere_box_matches_mjx_sphere_convex():
    """A ball dropped onto a rotated box: a few MJX steps with either routine agree."""
    from mujoco import mjx

    m = mujoco.MjModel.from_xml_string(_XML.format(hx=0.2, hy=0.3, hz=0.1, ex=0.2, ey=-0.1, ez=0.7, r=0.05))
    d0 = mujoco.MjData(m)
    d0.qpos[:3] = [0.05, -0.04, 0.16]
    mx = mjx.put_model(m)

    def run():
        step = jax.jit(lambda mx, d: mjx.step(mx, d))  # a new function: traced again, with the current table
        d = mjx.put_data(m, d0)
        for _ in range(150):
            d = step(mx, d)
        return np.asarray(d.qpos)

    restore_mjx_sphere_box()
    generic = run()
    install_sphere_box()
    exact = run()
    assert np.all(np.isfinite(exact))
    np.testing.assert_allclose(exact, generic, atol=1e-4)
    assert exact[2] < 0.16  # it fell onto the box and rests there, not through it
    assert exact[2] > 0.05
