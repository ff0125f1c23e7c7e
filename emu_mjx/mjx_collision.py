"""An exact sphere-box contact for MJX, cheaper than MJX's general sphere-convex routine.

MJX collides a sphere with a box through `sphere_convex`, which treats the box as a
convex mesh: a support test over its six faces, then the closest point on the best
face's polygon. Every robot-step of an MJX rollout evaluates it for all 63 wheel and
belly pairs with their block windows, touching or not. For a box the closest point has
a closed form: clamp the sphere centre, in the box frame, to the box's half sizes. That
is what native MuJoCo's own sphere-box routine does, so it is also the closer match to
the reference backend.

`sphere_box_contacts()` is a context manager that puts `sphere_box_contact` in MJX's
collision-function table for (sphere, box) pairs while it is open, and puts MJX's own
routine back when it closes. The table is MJX's (private) module state, read when a step
function is traced, so the scope must be open while the project's step functions are
traced: the MJX backend opens it inside its rollout function's Python body, which runs
only while JAX traces it (on every retrace too). MJX scenes of other code in the same
process, traced outside the scope or in another thread, keep MJX's own routine. The patch
is written against one mujoco-mjx version (`PINNED_MJX_VERSION`, the pin in
pyproject.toml); any other version, or a table not shaped as expected, is refused
(docs/decisions.md, MJX contacts).
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import threading

import jax
import jax.numpy as jnp

__all__ = ["PINNED_MJX_VERSION", "UnsupportedMjxError", "require_pinned_mjx", "sphere_box_contact", "sphere_box_contacts"]

PINNED_MJX_VERSION = "3.17.0"  # as pinned in pyproject.toml and constraints.txt


class UnsupportedMjxError(RuntimeError):
    """The installed mujoco-mjx is not the one the sphere-box patch is written against."""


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


def _installed_mjx_version() -> str:
    """The installed mujoco-mjx distribution's version ("not installed" without one)."""
    try:
        return importlib.metadata.version("mujoco-mjx")
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def require_pinned_mjx():
    """MJX's collision table, the (sphere, box) key and MJX's own routine for it, once
    checked to be what the patch is written against; else `UnsupportedMjxError`.

    Returns:
      (table, key, original): collision_driver._COLLISION_FUNC, (SPHERE, BOX), sphere_convex.
    """
    found = _installed_mjx_version()
    if found != PINNED_MJX_VERSION:
        raise UnsupportedMjxError(
            f"the exact sphere-box contact (emu_mjx.mjx_collision) patches MJX's private collision table "
            f"of mujoco-mjx=={PINNED_MJX_VERSION}; found mujoco-mjx {found}. "
            f"Install the pinned version (constraints.txt).")
    try:
        from mujoco.mjx._src import collision_driver
        from mujoco.mjx._src.collision_convex import sphere_convex
        from mujoco.mjx._src.types import GeomType
    except ImportError as e:
        raise UnsupportedMjxError(f"mujoco-mjx {found} lacks a module the sphere-box patch needs: {e}") from e
    table = getattr(collision_driver, "_COLLISION_FUNC", None)
    key = (GeomType.SPHERE, GeomType.BOX)
    if not isinstance(table, dict) or key not in table or getattr(sphere_convex, "ncon", None) != 1:
        raise UnsupportedMjxError(f"mujoco-mjx {found}: collision_driver._COLLISION_FUNC has no (sphere, box) "
                                  "entry of one contact; the sphere-box patch does not fit it")
    return table, key, sphere_convex


def _thread_scoped(exact, original):
    """A table entry that runs `exact` for pairs traced in this thread, `original` in others."""
    owner = threading.get_ident()

    def collide(m, d, key, geom):
        fn = exact if threading.get_ident() == owner else original
        return fn(m, d, key, geom)

    collide.ncon = exact.ncon
    return collide


_LOCK = threading.RLock()
_OPEN = []  # one (table, key, original) per open scope of the thread holding _LOCK


@contextlib.contextmanager
def sphere_box_contacts():
    """While open, MJX functions traced in this thread collide spheres with boxes through
    `sphere_box_contact`; on leaving (also on an exception) MJX's own routine is back.

    Re-entrant (nested scopes patch once, restore at the outermost exit); a scope held by
    one thread makes other threads' scopes wait. Raises `UnsupportedMjxError` (before
    touching the table) unless mujoco-mjx is the pinned version with the expected table.
    """
    with _LOCK:
        if not _OPEN:
            table, key, original = require_pinned_mjx()
            if table[key] is not original:
                raise UnsupportedMjxError(f"MJX's (sphere, box) collision function is {table[key]!r}, not its own "
                                          "sphere_convex: something else patched it; not patching over it")
            table[key] = _thread_scoped(_make_collider(), original)
            _OPEN.append((table, key, original))
        else:
            _OPEN.append(_OPEN[-1])
        try:
            yield
        finally:
            table, key, original = _OPEN.pop()
            if not _OPEN:
                table[key] = original
