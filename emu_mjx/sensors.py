"""Simulated sensors of Emu: SR-3100-like range imager, heading-attitude unit, position tracker.

Frames and conventions
----------------------
- World: x = desired direction of travel (along the corridor), y left, z up. Metres, radians.
- Body: x forward, y left, z up; origin at the chassis centre (about 0.10 m above flat ground).
- Orientation: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` maps body to world. With y pointing
  left, **positive pitch is nose down** and positive roll is left side up.
- Terrain: a height grid ``heights`` (my, mx) in metres (block tops), cell size ``cell`` and
  ``origin`` = (x0, y0) of cell [0, 0]'s corner; cell [i, j] covers
  x in [x0 + j*cell, x0 + (j+1)*cell), y in [y0 + i*cell, ...). Flat z = 0 outside the grid.
  The surface is piecewise constant (vertical walls between cells), like wooden blocks.

Two implementations of the imager:

- :func:`render_range` (JAX): fixed-step ray march over the grid plus bisection, batched with
  ``vmap`` over robots and terrains of the same grid shape. MJX cannot ray-cast height fields.
- :func:`render_range_numpy` (numpy): exact analytic caster (every grid-line crossing of every
  ray), the CPU reference. ``tests/emu_mjx/test_sensors.py`` holds the two together.

Only numpy is imported at module level; JAX is imported inside the JAX functions, so the
camera geometry (:func:`pixel_rays_body`) is usable with numpy alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------


# m, the height-grid cell the range imager casts against unless a caller names one: the
# one default of every "sensor_cell" (the dataset replay, the episode loops, recordings)
SENSOR_CELL = 0.01

@dataclass(frozen=True)
class SensorParams:
    """Static sensor settings (hashable, usable as a jit static argument).

    Geometry: the imager sits on a pole near the rear centre of the chassis, 0.50 m above
    the chassis centre (about 0.60 m above flat ground). Its optical axis points forward and
    ``tilt_deg`` down. With the default tilt the *top* image row meets flat ground about
    1.0 m ahead of the robot centre and the bottom row about 0.1 m ahead, so the ground it
    sees reaches 0.5 m (nose down) to 1 m (level) ahead, as in the paper. (A 39.6 deg tall
    view from a 0.6 m pole cannot see *only* 0.5-1.0 m: that band spans ~15 deg.)

    Noise (1 sigma, independent per frame):
      range: ``range_sigma_abs + range_sigma_rel * r`` (SR-3100: ~1 % of range absolute
      accuracy; repeatability a few mm at 1 m - we use 3 mm + 0.5 %);
      reflectance: additive ``reflect_sigma``;
      attitude (XSens MTx-like): roll/pitch ``attitude_sigma_deg[0:2]``, yaw ``[2]``;
      position tracker (SLAM): x, y ``tracker_sigma_xy`` m, yaw ``tracker_sigma_yaw_deg``.
    """

    mount: tuple[float, float, float] = (-0.15, 0.0, 0.50)  # body frame, m
    tilt_deg: float = 47.4  # optical axis below body x
    width: int = 176  # pixels (columns)
    height: int = 144  # pixels (rows)
    hfov_deg: float = 47.5
    vfov_deg: float = 39.6
    max_range: float = 7.5  # m; no return (NaN) beyond
    min_range: float = 0.05  # m; no return (NaN) closer
    range_sigma_abs: float = 0.003  # m
    range_sigma_rel: float = 0.005  # fraction of range
    albedo: float = 0.7  # reflectance of the blocks at normal incidence and ref_range
    ref_range: float = 0.8  # m
    reflect_sigma: float = 0.02
    attitude_sigma_deg: tuple[float, float, float] = (0.2, 0.2, 1.0)  # roll, pitch, yaw
    tracker_sigma_xy: float = 0.005  # m
    tracker_sigma_yaw_deg: float = 0.3
    march_steps: int = 160  # JAX imager: samples along the ray's height band
    bisect_steps: int = 12  # JAX imager: bisection refinements (step / 4096)

    def noiseless(self) -> "SensorParams":
        """Same geometry, all noise sigmas zero (for tests and ground truth)."""
        from dataclasses import replace

        return replace(
            self,
            range_sigma_abs=0.0,
            range_sigma_rel=0.0,
            reflect_sigma=0.0,
            attitude_sigma_deg=(0.0, 0.0, 0.0),
            tracker_sigma_xy=0.0,
            tracker_sigma_yaw_deg=0.0,
        )


class Frame(NamedTuple):
    """One sensor frame, as the controller sees it (a NamedTuple, hence a JAX pytree).

    Fields (leading batch axes allowed):
      range: (144, 176) float32 m, radial distance along each pixel ray; NaN = no return.
      reflectance: (144, 176) float32 in [0, 1]; 0 where no return.
      attitude: (3,) float32 (roll, pitch, yaw) rad as measured by the heading-attitude unit.
      pose: (3,) float32 (x, y, yaw) m, m, rad as measured by the position tracker.
      goal: (3,) float32 corridor (y_min, y_max, desired heading) m, m, rad (world frame).
    """

    range: object
    reflectance: object
    attitude: object
    pose: object
    goal: object


# --------------------------------------------------------------------------------------
# Rotations (xp = numpy or jax.numpy)
# --------------------------------------------------------------------------------------


def rpy_to_matrix(roll, pitch, yaw, xp=np):
    """Rotation body->world ``Rz(yaw) Ry(pitch) Rx(roll)``; scalars in rad -> (3, 3)."""
    cr, sr = xp.cos(roll), xp.sin(roll)
    cp, sp = xp.cos(pitch), xp.sin(pitch)
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    return xp.stack(
        [
            xp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr]),
            xp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr]),
            xp.stack([-sp, cp * sr, cp * cr]),
        ]
    )


def matrix_to_rpy(R, xp=np):
    """Inverse of :func:`rpy_to_matrix` (away from pitch = +-90 deg): (3, 3) -> (3,) rad."""
    roll = xp.arctan2(R[2, 1], R[2, 2])
    pitch = -xp.arcsin(xp.clip(R[2, 0], -1.0, 1.0))
    yaw = xp.arctan2(R[1, 0], R[0, 0])
    return xp.stack([roll, pitch, yaw])


def pose_sigmas(sensors: SensorParams = SensorParams()) -> tuple[float, ...]:
    """Noise (1 sigma) of logged x, y, z (m), roll, pitch, yaw (rad): the tracker's and the attitude unit's."""
    a = sensors.attitude_sigma_deg
    return (sensors.tracker_sigma_xy,) * 3 + (math.radians(a[0]), math.radians(a[1]),
                                              math.radians(sensors.tracker_sigma_yaw_deg))


def wrap_angle(a, xp=np):
    """Wrap angle(s) to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------------------
# Camera geometry (numpy only, shared with the world model through plain arrays)
# --------------------------------------------------------------------------------------


def pixel_rays_body(params: SensorParams = SensorParams()) -> np.ndarray:
    """Unit ray direction of every pixel in the body frame: (height, width, 3) float32.

    Pinhole model: row 0 is the top of the image, column 0 its left edge (+y side).
    """
    H, W = params.height, params.width
    fx = (W / 2) / np.tan(np.deg2rad(params.hfov_deg) / 2)
    fy = (H / 2) / np.tan(np.deg2rad(params.vfov_deg) / 2)
    t = np.deg2rad(params.tilt_deg)
    fwd = np.array([np.cos(t), 0.0, -np.sin(t)])
    up = np.array([np.sin(t), 0.0, np.cos(t)])
    left = np.array([0.0, 1.0, 0.0])
    v = ((H - 1) / 2 - np.arange(H))[:, None, None] / fy
    u = ((W - 1) / 2 - np.arange(W))[None, :, None] / fx
    d = fwd + v * up + u * left
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return d.astype(np.float32)


def camera_arrays(params: SensorParams = SensorParams()):
    """What the world model needs about the imager, as plain arrays/floats.

    Returns (rays_body (H, W, 3) float32, mount (3,) float32 m, max_range float m).
    """
    return pixel_rays_body(params), np.asarray(params.mount, np.float32), float(params.max_range)


def ground_footprint(params: SensorParams = SensorParams(), base_height: float = 0.10):
    """Where the image meets flat ground for a level robot: (near, far) m ahead of the centre
    along the centre column (np.inf when the top row does not meet the ground)."""
    rays = pixel_rays_body(params)[:, params.width // 2]
    z0 = params.mount[2] + base_height
    dz = rays[:, 2]
    t = np.where(dz < 0, z0 / np.maximum(-dz, 1e-9), np.inf)
    x = params.mount[0] + t * rays[:, 0]
    return float(np.min(x)), float(np.max(x))


# --------------------------------------------------------------------------------------
# Height lookups
# --------------------------------------------------------------------------------------


def _cell_index(x, y, cell, origin, shape, xp):
    """Integer cell (i, j) for world (x, y) and whether it lies in the grid."""
    j = xp.floor((x - origin[0]) / cell).astype(xp.int32)
    i = xp.floor((y - origin[1]) / cell).astype(xp.int32)
    inside = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
    return i, j, inside


def grid_height_at(heights, x, y, cell, origin, xp):
    """Terrain height at world (x, y) (any shape), 0 outside the grid."""
    i, j, inside = _cell_index(x, y, cell, origin, heights.shape, xp)
    ic = xp.clip(i, 0, heights.shape[0] - 1)
    jc = xp.clip(j, 0, heights.shape[1] - 1)
    return xp.where(inside, heights[ic, jc], 0.0)


# --------------------------------------------------------------------------------------
# JAX imager (ray march + bisection)
# --------------------------------------------------------------------------------------


def _camera_world(p, R, params: SensorParams, xp):
    """Camera origin (3,) and pixel rays (H*W, 3) in the world frame."""
    rays_b = xp.asarray(pixel_rays_body(params)).reshape(-1, 3)
    m = xp.asarray(params.mount, dtype=xp.float32)
    # elementwise products, not matmul: GPU matmuls default to TF32 (~1e-3 relative error)
    o = p + xp.sum(R * m[None, :], axis=1)
    d = xp.sum(rays_b[:, None, :] * R[None, :, :], axis=2)
    return o, d


def render_range(heights, cell, origin, p, R, params: SensorParams = SensorParams()):
    """Noise-free range and incidence cosine for one robot (JAX; vmap for batches).

    Args:
      heights: (my, mx) float32 m. cell: scalar m. origin: (2,) m.
      p: (3,) chassis centre, world m. R: (3, 3) body->world.
    Returns:
      range (H, W) float32 m (NaN = no return), cos_incidence (H, W) float32 in [0, 1].

    Method: the ray can only meet the terrain while its height is inside
    [min(0, min h), max(0, max h)]; that parameter interval (clipped to max_range) is
    sampled at ``march_steps + 1`` points, the first sample below the surface is found, and
    ``bisect_steps`` bisections between it and the previous sample locate the crossing.
    Features thinner than one step (interval / march_steps) can be missed.
    """
    import jax
    import jax.numpy as jnp

    heights = jnp.asarray(heights, jnp.float32)
    cell = jnp.asarray(cell, jnp.float32)
    origin = jnp.asarray(origin, jnp.float32)
    p = jnp.asarray(p, jnp.float32)
    R = jnp.asarray(R, jnp.float32)
    o, d = _camera_world(p, R, params, jnp)
    hmax = jnp.maximum(jnp.max(heights), 0.0)
    hmin = jnp.minimum(jnp.min(heights), 0.0)
    dz = d[:, 2]
    down = dz < -1e-6
    inv = 1.0 / jnp.where(down, -dz, 1.0)
    t0 = jnp.where(down, jnp.maximum((o[2] - hmax) * inv, 0.0), 0.0)
    t1 = jnp.where(down, (o[2] - hmin + 1e-3) * inv, params.max_range)
    t1 = jnp.minimum(t1, params.max_range)
    can_hit = (t1 > t0) & (down | (o[2] <= hmax))
    n = params.march_steps
    dt = (t1 - t0) / n

    def below(t):
        q = o[None, :] + t[:, None] * d
        return q[:, 2] <= grid_height_at(heights, q[:, 0], q[:, 1], cell, origin, jnp)

    def march(k, carry):
        k_hit = carry
        t = t0 + k * dt
        hit = below(t) & (k_hit < 0)
        return jnp.where(hit, k, k_hit)

    k_hit = jax.lax.fori_loop(0, n + 1, march, jnp.full(t0.shape, -1, jnp.int32))
    found = (k_hit >= 0) & can_hit
    hi = t0 + jnp.maximum(k_hit, 0) * dt
    lo = jnp.where(k_hit > 0, hi - dt, hi)

    def bisect(_, carry):
        lo, hi = carry
        mid = 0.5 * (lo + hi)
        b = below(mid)
        return jnp.where(b, lo, mid), jnp.where(b, mid, hi)

    lo, hi = jax.lax.fori_loop(0, params.bisect_steps, bisect, (lo, hi))
    rng = jnp.where(found & (hi >= params.min_range), hi, jnp.nan)
    cos_inc = _incidence(heights, cell, origin, o, d, lo, hi, jnp)
    H, W = params.height, params.width
    return rng.reshape(H, W), jnp.where(found, cos_inc, 0.0).reshape(H, W)


def _incidence(heights, cell, origin, o, d, t_lo, t_hi, xp):
    """|cos| of the angle between ray and surface normal at the hit (top face or wall)."""
    q_hi = o[None, :] + t_hi[:, None] * d
    q_lo = o[None, :] + t_lo[:, None] * d
    i_hi, j_hi, _ = _cell_index(q_hi[:, 0], q_hi[:, 1], cell, origin, heights.shape, xp)
    i_lo, j_lo, _ = _cell_index(q_lo[:, 0], q_lo[:, 1], cell, origin, heights.shape, xp)
    h_hi = grid_height_at(heights, q_hi[:, 0], q_hi[:, 1], cell, origin, xp)
    top = (q_hi[:, 2] >= h_hi - 2e-3) | ((i_hi == i_lo) & (j_hi == j_lo))
    wall_y = i_hi != i_lo
    c = xp.where(top, xp.abs(d[:, 2]), xp.where(wall_y, xp.abs(d[:, 1]), xp.abs(d[:, 0])))
    return c


def sense(key, heights, cell, origin, p, R, goal, params: SensorParams = SensorParams()) -> Frame:
    """One noisy :class:`Frame` for one robot (JAX; ``vmap`` over robots/terrains).

    Args:
      key: jax PRNG key. heights (my, mx), cell, origin (2,): terrain (see module doc).
      p (3,) m, R (3, 3): true chassis pose. goal (3,): (y_min, y_max, desired heading).
    """
    import jax
    import jax.numpy as jnp

    k_r, k_f, k_a, k_t = jax.random.split(key, 4)
    p = jnp.asarray(p, jnp.float32)
    rng, cos_inc = render_range(heights, cell, origin, p, R, params)
    sig = params.range_sigma_abs + params.range_sigma_rel * jnp.nan_to_num(rng)
    rng_n = rng + sig * jax.random.normal(k_r, rng.shape)
    rng_n = jnp.where((rng_n > params.max_range) | (rng_n < params.min_range), jnp.nan, rng_n)
    refl = _reflectance(rng_n, cos_inc, params, jnp)
    refl = refl + params.reflect_sigma * jax.random.normal(k_f, refl.shape)
    refl = jnp.where(jnp.isnan(rng_n), 0.0, jnp.clip(refl, 0.0, 1.0))
    rpy = matrix_to_rpy(jnp.asarray(R, jnp.float32), jnp)
    att = rpy + jnp.deg2rad(jnp.asarray(params.attitude_sigma_deg)) * jax.random.normal(k_a, (3,))
    att = att.at[2].set(wrap_angle(att[2], jnp))
    sig_t = jnp.asarray(
        [params.tracker_sigma_xy, params.tracker_sigma_xy, np.deg2rad(params.tracker_sigma_yaw_deg)]
    )
    pose = jnp.stack([p[0], p[1], rpy[2]]) + sig_t * jax.random.normal(k_t, (3,))
    pose = pose.at[2].set(wrap_angle(pose[2], jnp))
    f32 = jnp.float32
    return Frame(
        rng_n.astype(f32),
        refl.astype(f32),
        att.astype(f32),
        pose.astype(f32),
        jnp.asarray(goal, f32),
    )


def _reflectance(rng, cos_inc, params: SensorParams, xp):
    """Noise-free amplitude: albedo * cos(incidence) * (ref_range / r)^2, clipped to [0, 1]."""
    r = xp.maximum(xp.nan_to_num(rng, nan=params.max_range), 0.2)
    return xp.clip(params.albedo * cos_inc * (params.ref_range / r) ** 2, 0.0, 1.0)


# --------------------------------------------------------------------------------------
# numpy reference imager (exact for the piecewise-constant grid)
# --------------------------------------------------------------------------------------


def render_range_numpy(heights, cell, origin, p, R, params: SensorParams = SensorParams(), chunk=1024):
    """Exact range and incidence cosine (numpy reference for :func:`render_range`).

    Every crossing of a ray with the grid lines inside its height band splits it into
    segments of constant terrain height; the first segment whose exit point is below that
    height is the hit (entry point if already below = a wall, else the top face).
    Returns (range (H, W) NaN = no return, cos_incidence (H, W)).
    """
    heights = np.asarray(heights, np.float64)
    origin = np.asarray(origin, np.float64)
    R = np.asarray(R, np.float64)
    p = np.asarray(p, np.float64)
    rays = pixel_rays_body(params).reshape(-1, 3).astype(np.float64)
    o = p + R @ np.asarray(params.mount, np.float64)
    d = rays @ R.T
    hmax = max(float(heights.max()), 0.0)
    hmin = min(float(heights.min()), 0.0)
    out_r = np.full(len(d), np.nan)
    out_c = np.zeros(len(d))
    for s in range(0, len(d), chunk):
        r, c = _exact_chunk(heights, float(cell), origin, o, d[s : s + chunk], hmin, hmax, params)
        out_r[s : s + chunk] = r
        out_c[s : s + chunk] = c
    H, W = params.height, params.width
    return out_r.reshape(H, W).astype(np.float32), out_c.reshape(H, W).astype(np.float32)


def _exact_chunk(heights, cell, origin, o, d, hmin, hmax, params):
    dz = d[:, 2]
    down = dz < -1e-9
    inv = 1.0 / np.where(down, -dz, 1.0)
    t0 = np.where(down, np.maximum((o[2] - hmax) * inv, 0.0), 0.0)
    t1 = np.minimum(np.where(down, (o[2] - hmin + 1e-3) * inv, params.max_range), params.max_range)
    can = (t1 > t0) & (down | (o[2] <= hmax))
    t1 = np.where(can, t1, t0)
    ts = [t0[:, None], t1[:, None]]
    for ax in (0, 1):
        da = d[:, ax]
        a0 = o[ax] + t0 * da
        a1 = o[ax] + t1 * da
        lo_k = np.floor((np.minimum(a0, a1) - origin[ax]) / cell)
        hi_k = np.floor((np.maximum(a0, a1) - origin[ax]) / cell)
        n = int(np.max(hi_k - lo_k)) + 1 if len(d) else 1
        k = lo_k[:, None] + 1 + np.arange(n)[None, :]
        line = origin[ax] + k * cell
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (line - o[ax]) / da[:, None]
        ok = (k <= hi_k[:, None]) & np.isfinite(t) & (t > t0[:, None]) & (t < t1[:, None])
        ts.append(np.where(ok, t, t1[:, None]))
    T = np.sort(np.concatenate(ts, axis=1), axis=1)
    t_in, t_out = T[:, :-1], T[:, 1:]
    mid = 0.5 * (t_in + t_out)
    qx = o[0] + mid * d[:, 0:1]
    qy = o[1] + mid * d[:, 1:2]
    h = grid_height_at(heights, qx, qy, cell, origin, np)
    z_in = o[2] + t_in * dz[:, None]
    z_out = o[2] + t_out * dz[:, None]
    seg = t_out > t_in
    wall = seg & (z_in < h - 1e-6)  # entered the segment below its top: a wall
    top = seg & ~wall & (z_out <= h)
    hit = wall | top
    first = np.argmax(hit, axis=1)
    rows = np.arange(len(d))
    any_hit = hit[rows, first] & can
    is_wall = wall[rows, first]
    t_top = (o[2] - h[rows, first]) / np.where(down, -dz, 1.0)
    t_hit = np.where(is_wall, t_in[rows, first], t_top)
    rng = np.where(any_hit & (t_hit >= params.min_range), t_hit, np.nan)
    # wall orientation: which grid line was crossed at t_in
    xa = o[0] + t_in[rows, first] * d[:, 0]
    frac = np.abs((xa - origin[0]) / cell - np.round((xa - origin[0]) / cell))
    wall_x = frac < 1e-6
    cos = np.where(is_wall, np.where(wall_x, np.abs(d[:, 0]), np.abs(d[:, 1])), np.abs(dz))
    return rng, np.where(any_hit, cos, 0.0)


def sense_numpy(rng_gen: np.random.Generator, heights, cell, origin, p, R, goal,
                params: SensorParams = SensorParams()) -> Frame:
    """numpy twin of :func:`sense` (exact caster, ``numpy.random.Generator`` noise)."""
    r, cos_inc = render_range_numpy(heights, cell, origin, p, R, params)
    r = r.astype(np.float64)
    sig = params.range_sigma_abs + params.range_sigma_rel * np.nan_to_num(r)
    r = r + sig * rng_gen.standard_normal(r.shape)
    r = np.where((r > params.max_range) | (r < params.min_range), np.nan, r)
    refl = _reflectance(r, cos_inc, params, np) + params.reflect_sigma * rng_gen.standard_normal(r.shape)
    refl = np.where(np.isnan(r), 0.0, np.clip(refl, 0.0, 1.0))
    rpy = matrix_to_rpy(np.asarray(R, np.float64))
    att = rpy + np.deg2rad(np.asarray(params.attitude_sigma_deg)) * rng_gen.standard_normal(3)
    att[2] = wrap_angle(att[2])
    sig_t = np.array([params.tracker_sigma_xy, params.tracker_sigma_xy, np.deg2rad(params.tracker_sigma_yaw_deg)])
    pose = np.array([p[0], p[1], rpy[2]]) + sig_t * rng_gen.standard_normal(3)
    pose[2] = wrap_angle(pose[2])
    f32 = np.float32
    return Frame(r.astype(f32), refl.astype(f32), att.astype(f32), pose.astype(f32), np.asarray(goal, f32))


def sensing_grid(terrain, cell: float | None = None):
    """The height grid the range imager casts against for one `Terrain`.

    Args:
      terrain: an `emu_mjx.Terrain` (its `blocks` at its own `block_width`).
      cell: m, the sensing cell asked for (e.g. 0.01), or None for the terrain's own.
    Returns:
      (heights (my, mx) float32 m, origin (x0, y0) m, cell m): the terrain sampled at
      `cell` when `cell` divides its block width into whole cells (a 10 cm block field at
      1 cm), else the terrain's own grid at its own cell (a user's 5 mm or 1.5 cm scan is
      never resampled, so no detail is lost or invented).
    """
    own = float(terrain.block_width)
    if cell is not None:
        ratio = own / float(cell)
        if round(ratio) >= 1 and abs(ratio - round(ratio)) <= 1e-6 * max(1.0, ratio):
            heights, origin = terrain.height_grid(cell)
            return heights, origin, float(cell)
    heights, origin = terrain.height_grid(own)
    return heights, origin, own


def render_batch_fn(params: SensorParams = SensorParams()):
    """Jitted ``sense`` vmapped over a batch: (keys (B,), heights (B, my, mx), cell (B,),
    origin (B, 2), p (B, 3), R (B, 3, 3), goal (B, 3)) -> Frame with leading axis B.
    Terrains of one grid shape are stacked; pass the same terrain B times to share it."""
    import jax

    f = jax.vmap(lambda k, h, c, o, p, R, g: sense(k, h, c, o, p, R, g, params))
    return jax.jit(f)
