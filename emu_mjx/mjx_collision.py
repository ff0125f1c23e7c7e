"""An exact sphere-box contact for MJX, cheaper than MJX's general sphere-convex routine.

MJX collides a sphere with a box through `sphere_convex`, which treats the box as a
convex mesh: a support test over its six faces, then the closest point on the best
face's polygon. Every robot-step of an MJX rollout evaluates it for all 63 wheel and
belly pairs with their block windows, touching or not. For a box the closest point has
a closed form: clamp the sphere centre, in the box frame, to the box's half sizes. That
is what native MuJoCo's own sphere-box routine does, so it is also the closer match to
the reference backend.

`traced_physics()` is the scope every MJX step function of the project is traced in:
`sphere_box_contacts()` below, and float32 matrix products at full precision (on Ampere
and later GPUs JAX's default runs them as TF32, a 10-bit mantissa; docs/decisions.md,
MJX contacts).

`sphere_box_contacts()` is a context manager that puts `sphere_box_contact` in MJX's
collision-function table for (sphere, box) pairs while it is open, and puts MJX's own
routine back when it closes. The table is MJX's (private) module state, read when a step
function is traced, so the scope must be open while the project's step functions are
traced: the MJX backend opens it inside its rollout function's Python body, which runs
only while JAX traces it (on every retrace too). MJX scenes of other code in the same
process, traced outside the scope or in another thread, keep MJX's own routine. The patch
also puts `hfield_sphere_contacts` in for (height field, sphere) pairs: one contact per
penetrating prism, as native MuJoCo's `mjc_ConvexHField` makes them (MJX's own keeps 4
manifold points of its prism tests; docs/decisions.md, Fine terrain). The patch
is written against one mujoco-mjx version (`PINNED_MJX_VERSION`, the pin in
pyproject.toml); any other version, or a table not shaped as expected, is refused
(docs/decisions.md, MJX contacts).

`mjx_own_sphere_box()` is the opposite scope, for comparisons (benchmarks/rollouts.py's
``generic`` variants): the project's step functions traced inside it collide spheres with
boxes through MJX's own routine.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import threading

import jax
import jax.numpy as jnp

__all__ = [
    "HFIELD_CONTACTS",
    "PINNED_MJX_VERSION",
    "UnsupportedMjxError",
    "hfield_sphere_contacts",
    "mjx_own_sphere_box",
    "require_pinned_mjx",
    "sphere_box_contact",
    "sphere_box_contacts",
    "traced_physics",
    "sphere_prism_contact",
]

PINNED_MJX_VERSION = "3.17.0"  # as pinned in constraints.txt (pyproject.toml: a range holding it)
# Contacts kept per (height field, sphere) pair, the deepest: native MuJoCo keeps every
# penetrating prism (up to 50); on 2 cm rubble a wheel has at most 23, 99 % of steps <= 10.
HFIELD_CONTACTS = 16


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


def _closest_on_segments(p, a, b):
    """Closest points (n, 3) to p (3,) on the segments a[i] - b[i] (n, 3)."""
    ab = b - a
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-30), 0.0, 1.0)
    return a + t[:, None] * ab


def sphere_prism_contact(p, radius, top, bottom):
    """Sphere against one height-field prism: exact distance, as MuJoCo's convex CCD finds it.

    The prism is a triangle of the field's surface and everything below it down to the
    field's base; its closest point to the sphere centre lies on the top triangle (face,
    edges), on a vertical side face, or on a vertical edge.

    Args:
      p (3,), radius (): sphere centre and radius (m), in the field's frame.
      top (3, 3): the top triangle's vertices, counter-clockwise seen from above (m).
      bottom (): z of the field's base (m).
    Returns:
      dist (): signed distance (m, < 0 = penetration); pos (3,): midway between the two
      surfaces; normal (3,): unit normal from the prism towards the sphere (geom1 -> geom2).
    """
    a, b = top, jnp.roll(top, -1, axis=0)  # edges a[i] -> b[i]
    nt = jnp.cross(top[1] - top[0], top[2] - top[0])
    nt = nt / jnp.linalg.norm(nt)
    e = b - a
    m = jnp.stack([e[:, 1], -e[:, 0], jnp.zeros_like(e[:, 0])], -1)
    m = m / jnp.linalg.norm(m, axis=-1, keepdims=True)  # outward side normals
    side = jnp.sum((p - a) * m, -1)  # (3,) > 0: outside that side
    inside_xy = jnp.all(side <= 0)
    sd_top = jnp.dot(p - top[0], nt)
    # candidates: top face, top edges, side faces, vertical edges
    q_top = p - sd_top * nt
    q_edges = _closest_on_segments(p, a, b)
    q_side = p - side[:, None] * m
    t = jnp.sum((q_side - a)[:, :2] * e[:, :2], -1) / jnp.sum(e[:, :2] * e[:, :2], -1)
    side_ok = (t >= 0) & (t <= 1) & (q_side[:, 2] >= bottom) & (q_side[:, 2] <= a[:, 2] + t * e[:, 2])
    q_vert = jnp.concatenate([a[:, :2], jnp.clip(p[2], bottom, a[:, 2])[:, None]], -1)
    q = jnp.concatenate([q_top[None], q_edges, q_side, q_vert])
    top_ok = jnp.all(jnp.sum((q_top - a) * m, -1) <= 0)  # the projection lies on the triangle
    ok = jnp.concatenate([top_ok[None], jnp.ones(3, bool), side_ok, jnp.ones(3, bool)])
    d2 = jnp.where(ok, jnp.sum((q - p) ** 2, -1), jnp.inf)
    best = jnp.argmin(d2)
    d_out = jnp.sqrt(jnp.maximum(d2[best], 1e-30))
    n_out = (p - q[best]) / d_out
    # centre inside the prism: leave through the nearest face
    inside = inside_xy & (sd_top <= 0) & (p[2] >= bottom)
    face_d = jnp.concatenate([-sd_top[None], -side, (p[2] - bottom)[None]])
    face_n = jnp.concatenate([nt[None], m, jnp.array([[0.0, 0.0, -1.0]], p.dtype)])
    f = jnp.argmin(face_d)
    dist = jnp.where(inside, -face_d[f], d_out) - radius
    normal = jnp.where(inside, face_n[f], n_out)
    q_best = jnp.where(inside, p + face_d[f] * face_n[f], q[best])
    return dist, q_best + 0.5 * dist * normal, normal


def hfield_sphere_contacts(h, sphere, subgrid_size, ncon: int = HFIELD_CONTACTS):
    """The `ncon` deepest sphere-prism contacts of a sphere on a MuJoCo height field.

    Every prism of the cells under the sphere's bounding box (MJX's `subgrid_size`, from
    the sphere's radius) is tested with `sphere_prism_contact`; cells off the field are
    none. Each cell is cut into two triangles along the diagonal from vertex (r, c) to
    (r + 1, c + 1), as MuJoCo cuts it.

    Args:
      h: MJX `HFieldInfo` (pos, mat, size (4,), nrow, ncol, data (ncol, nrow)).
      sphere: MJX `GeomInfo` (pos (3,), mat, size (radius, ...)).
      subgrid_size: (cells along x, cells along y).
    Returns:
      dist (ncon,), pos (ncon, 3), normal (ncon, 3), world frame; unused slots dist 1.
    """
    r = sphere.size[0]
    p = h.mat.T @ (sphere.pos - h.pos)
    sx, sy, sz, base = (h.size[i] for i in range(4))
    dx, dy = 2.0 * sx / (h.ncol - 1), 2.0 * sy / (h.nrow - 1)
    cmin = jnp.floor((p[0] - r + sx) / dx).astype(jnp.int32)
    rmin = jnp.floor((p[1] - r + sy) / dy).astype(jnp.int32)
    nx, ny = subgrid_size
    cs = cmin + jnp.tile(jnp.arange(nx), ny)
    rs = rmin + jnp.repeat(jnp.arange(ny), nx)
    valid = (cs >= 0) & (cs <= h.ncol - 2) & (rs >= 0) & (rs <= h.nrow - 2)
    c0, r0 = jnp.clip(cs, 0, h.ncol - 2), jnp.clip(rs, 0, h.nrow - 2)

    def vert(c, rr):
        return jnp.stack([dx * c - sx, dy * rr - sy, h.data[c, rr] * sz], -1)

    v00, v10, v01, v11 = vert(c0, r0), vert(c0 + 1, r0), vert(c0, r0 + 1), vert(c0 + 1, r0 + 1)
    tris = jnp.concatenate([jnp.stack([v00, v11, v01], 1), jnp.stack([v00, v10, v11], 1)])
    dist, pos, n = jax.vmap(sphere_prism_contact, in_axes=(None, None, 0, None))(p, r, tris, -base)
    dist = jnp.where(jnp.concatenate([valid, valid]), dist, 1.0)
    k = min(int(ncon), dist.shape[0])
    _, idx = jax.lax.top_k(-dist, k)
    dist, pos, n = dist[idx], pos[idx], n[idx]
    if k < ncon:
        dist = jnp.concatenate([dist, jnp.ones(ncon - k, dist.dtype)])
        pos = jnp.concatenate([pos, jnp.zeros((ncon - k, 3), pos.dtype)])
        n = jnp.concatenate([n, jnp.tile(jnp.array([[0.0, 0.0, 1.0]], n.dtype), (ncon - k, 1))])
    pos = pos @ h.mat.T + h.pos
    return dist, pos, n @ h.mat.T


def _make_collider():
    from mujoco.mjx._src import math as mjx_math
    from mujoco.mjx._src.collision_convex import collider

    @collider(ncon=1)
    def sphere_box(sphere, box):
        dist, pos, n = sphere_box_contact(sphere.pos, sphere.size[0], box.pos, box.mat, box.size)
        return dist, pos, mjx_math.make_frame(n)

    @collider(ncon=HFIELD_CONTACTS)
    def hfield_sphere(h, sphere, subgrid_size):
        dist, pos, n = hfield_sphere_contacts(h, sphere, subgrid_size)
        return dist, pos, jax.vmap(mjx_math.make_frame)(n)

    return sphere_box, hfield_sphere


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
            f"Install it: pip install 'mujoco=={PINNED_MJX_VERSION}' 'mujoco-mjx=={PINNED_MJX_VERSION}' "
            f"(the exact pins of constraints.txt; the native backend runs on any mujoco of emu's range).")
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


def _hfield_entry(table):
    """(key, MJX's own routine) of the (height field, sphere) entry, or UnsupportedMjxError."""
    from mujoco.mjx._src.collision_convex import hfield_sphere
    from mujoco.mjx._src.types import GeomType

    key = (GeomType.HFIELD, GeomType.SPHERE)
    if key not in table or getattr(hfield_sphere, "ncon", None) != 4:
        raise UnsupportedMjxError(f"mujoco-mjx {_installed_mjx_version()}: collision_driver._COLLISION_FUNC has no "
                                  "(hfield, sphere) entry of 4 contacts; the height-field patch does not fit it")
    return key, hfield_sphere


class _ThreadScoped:
    """A table entry that runs `exact` for pairs traced in the owning thread, `original` in
    others (its `ncon`, which MJX reads to size the contacts, follows the same rule)."""

    def __init__(self, exact, original):
        self._owner = threading.get_ident()
        self._exact, self._original = exact, original

    def _fn(self):
        return self._exact if threading.get_ident() == self._owner else self._original

    @property
    def ncon(self):
        return self._fn().ncon

    def __call__(self, m, d, key, geom):
        return self._fn()(m, d, key, geom)


_LOCK = threading.RLock()
_OPEN = []  # one list of (key, original) per open scope of the thread holding _LOCK


@contextlib.contextmanager
def sphere_box_contacts():
    """While open, MJX functions traced in this thread collide spheres with boxes through
    `sphere_box_contact` and spheres with height fields through `hfield_sphere_contacts`;
    on leaving (also on an exception) MJX's own routines are back.

    Re-entrant (nested scopes patch once, restore at the outermost exit); a scope held by
    one thread makes other threads' scopes wait. Raises `UnsupportedMjxError` (before
    touching the table) unless mujoco-mjx is the pinned version with the expected table.
    """
    with _LOCK:
        if not _OPEN:
            table, key, original = require_pinned_mjx()
            hkey, horiginal = _hfield_entry(table)
            for k, orig in ((key, original), (hkey, horiginal)):
                if table[k] is not orig:
                    raise UnsupportedMjxError(f"MJX's {k} collision function is {table[k]!r}, not its own "
                                              f"{orig.__name__}: something else patched it; not patching over it")
            box, field = _make_collider()
            table[key], table[hkey] = _ThreadScoped(box, original), _ThreadScoped(field, horiginal)
            _OPEN.append((table, ((key, original), (hkey, horiginal))))
        else:
            _OPEN.append(_OPEN[-1])
        try:
            yield
        finally:
            table, entries = _OPEN.pop()
            if not _OPEN:
                for k, orig in entries:
                    table[k] = orig


@contextlib.contextmanager
def mjx_own_sphere_box():
    """While open, MJX functions traced in this thread collide spheres with boxes through
    MJX's own `sphere_convex`, also inside the project's `traced_physics()` scopes (which
    then patch nothing: they nest in this one); height fields keep `hfield_sphere_contacts`.
    On leaving (also on an exception) MJX's own table is back. For comparing the exact
    contact with MJX's routine: open it before the project's rollout is first traced."""
    with sphere_box_contacts():
        table, entries = _OPEN[-1]
        (key, original), _ = entries
        exact, table[key] = table[key], original
        try:
            yield
        finally:
            table[key] = exact  # the outer scope's exit restores MJX's own table


@contextlib.contextmanager
def traced_physics():
    """The scope the project's MJX step functions are traced in (module docstring):
    `sphere_box_contacts()` and ``jax.default_matmul_precision("highest")`` (no TF32 in the
    contact solver, its Cholesky factorisations or forward-mode tangents through them)."""
    with sphere_box_contacts(), jax.default_matmul_precision("highest"):
        yield
