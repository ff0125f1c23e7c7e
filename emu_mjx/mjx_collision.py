"""An exact sphere-box contact for MJX, cheaper than MJX's general sphere-convex routine.

MJX collides a sphere with a box through `sphere_convex`, which treats the box as a
convex mesh: a support test over its six faces, then the closest point on the best
face's polygon. Every robot-step of an MJX rollout evaluates it for all 63 wheel and
belly pairs with their block windows, touching or not. For a box the closest point has
a closed form: clamp the sphere centre, in the box frame, to the box's half sizes. That
is what native MuJoCo's own sphere-box routine does, so it is also the closer match to
the reference backend.

`install_sphere_box()` puts `sphere_box_contact` in MJX's collision-function table for
(sphere, box) pairs. The table is MJX's (private) module state, read when a step
function is traced: install before the first call of a jitted function. The MJX backend
installs it when it is created; `restore_mjx_sphere_box()` undoes it (for comparisons).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["sphere_box_contact", "install_sphere_box", "restore_mjx_sphere_box"]


def sphere_box_contact(sphere_pos, sphere_radius, box_pos, box_mat, box_half):
    """Sphere-box contact in world coordinates.

    Args:
      sphere_pos (3,), sphere_radius (): sphere centre (m) and radius (m).
      box_pos (3,), box_mat (3, 3), box_half (3,): box centre, orientation (columns =
        box axes in world) and half sizes (m).

    Returns:
      dist (): signed distance between the surfaces (m, < 0 = penetration);
      pos (3,): contact point, midway between the two surfaces (m);
      normal (3,): unit normal from the sphere towards the box (MuJoCo's geom1 -> geom2).
    """
    p = box_mat.T @ (sphere_pos - box_pos)
    closest = jnp.clip(p, -box_half, box_half)
    diff = closest - p
    d2 = diff @ diff
    outside = d2 > 1e-12
    d_out = jnp.sqrt(jnp.where(outside, d2, 1.0))
    # Centre inside the box: leave through the nearest face.
    gap = box_half - jnp.abs(p)
    axis = jnp.argmin(gap)
    e = jax.nn.one_hot(axis, 3, dtype=p.dtype)
    side = jnp.where(p[axis] >= 0, 1.0, -1.0).astype(p.dtype)
    normal = jnp.where(outside, diff / d_out, -side * e)
    closest = jnp.where(outside, closest, jnp.where(e > 0, side * box_half, p))
    dist = jnp.where(outside, d_out, -gap[axis]) - sphere_radius
    on_sphere = p + normal * sphere_radius
    pos = box_mat @ (0.5 * (closest + on_sphere)) + box_pos
    return dist, pos, box_mat @ normal


def _make_collider():
    from mujoco.mjx._src import math as mjx_math
    from mujoco.mjx._src.collision_convex import collider

    @collider(ncon=1)
    def sphere_box(sphere, box):
        dist, pos, n = sphere_box_contact(sphere.pos, sphere.size[0], box.pos, box.mat, box.size)
        return dist, pos, mjx_math.make_frame(n)

    return sphere_box


_ORIGINAL = {}


def _table():
    from mujoco.mjx._src import collision_driver
    from mujoco.mjx._src.types import GeomType

    table = getattr(collision_driver, "_COLLISION_FUNC", None)
    key = (GeomType.SPHERE, GeomType.BOX)
    if not isinstance(table, dict) or key not in table:
        raise RuntimeError("this mujoco-mjx has no (sphere, box) entry in collision_driver._COLLISION_FUNC; "
                           "the exact sphere-box contact needs the version pinned in constraints.txt")
    return table, key


_COLLIDER = []  # the MJX-wrapped collider, made on first install


def install_sphere_box() -> None:
    """Use `sphere_box_contact` for every MJX (sphere, box) pair from now on (idempotent)."""
    table, key = _table()
    if not _COLLIDER:
        _COLLIDER.append(_make_collider())
    if table[key] is not _COLLIDER[0]:
        _ORIGINAL.setdefault(key, table[key])
        table[key] = _COLLIDER[0]


def restore_mjx_sphere_box() -> None:
    """Go back to MJX's own sphere-convex routine for (sphere, box) pairs."""
    table, key = _table()
    if key in _ORIGINAL:
        table[key] = _ORIGINAL.pop(key)
