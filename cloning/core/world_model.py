"""World model: range frames fused by pose and attitude into a robot-relative height grid.

Written once against an array namespace ``xp`` (``numpy`` or ``jax.numpy``); imports numpy
only. With ``jax.numpy`` the functions are pure and shape-static, so they ``jit``, ``vmap``
over robots and ``lax.scan`` over time; with numpy they run on the robot.

Design (see docs/features.md)
-----------------------------
*Store.* A rolling, world-axis-aligned grid of ``window x window`` cells of ``world_cell``
metres (default 192 x 1 cm = 1.92 m square), re-centred on the robot at every frame.
Absolute world cell (I, J) = (floor(x / c), floor(y / c)) lives in slot (I mod n, J mod n)
(toroidal), so moving the window never copies data; slots whose absolute cell changes are
cleared. Each slot holds the sum of point heights and the number of points. No resampling,
so old observations keep their exact world position (up to the tracker's error).

*Heights.* "Robot-relative height" is the height above the *base plane*: the horizontal
plane ``base_height`` (0.10 m) below the chassis centre, i.e. the ground under the wheels
of a level robot on flat floor (flat floor = 0). A point's height is computed with the
measured roll and pitch only (levelled frame), so robot attitude does not tilt the map.
The position tracker gives x, y, yaw but not z, so when the robot climbs, all stored
heights are re-referenced to the new base plane: the z offset is the robust mean (mean,
then trimmed to +-3 cm, then +-1 cm) of (new point height - stored mean of its slot) over
the new points that land on observed slots; with fewer than ``min_overlap`` such points it
falls back to the odometric guess ``forward_distance * sin(mean pitch)``.

*Robot-relative grid.* ``grid_x`` x ``grid_y`` metres around the robot (default
1.5 m along x = forward, 0.8 m across; 150 x 80 cells of 1 cm), aligned with the measured
heading; each cell takes the store slot its centre falls into (nearest). ``observed`` is
1 where that slot has at least one point, else 0 (height NaN).

*Rays.* The world model uses every ``ray_stride``-th row/column of the image (default
every 2nd: 72 x 88 = 6336 of 25344 rays); at 1 cm cells this still covers the near field
densely, and repeated frames fill the gaps further out.

*Bad frames* (rule, applied identically by both libraries; ``flags`` bits):
  1 ``FLAG_BAD_RANGE``: some pixel is negative, +-inf or beyond max range (NaN is a legal
    "no return") -> the frame is dropped (store unchanged).
  2 ``FLAG_BAD_POSE``: non-finite attitude or pose -> dropped (store unchanged).
  4 ``FLAG_POSE_JUMP``: the pose moved more than ``max_jump_xy`` or turned more than
    ``max_jump_yaw_deg`` since the last accepted frame -> the store is cleared and
    restarted from this frame (the old map cannot be placed any more).
  Wrong shapes raise ``ValueError`` in both paths (shapes are static).
  :func:`check_frame` (numpy path, onboard) raises ``ValueError`` naming the field instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from .array_api import bincount, take

FLAG_BAD_RANGE = 1
FLAG_BAD_POSE = 2
FLAG_POSE_JUMP = 4


@dataclass(frozen=True)
class WorldModelParams:
    """Static world-model settings (hashable)."""

    world_cell: float = 0.01  # m, store cell
    window: int = 192  # store is window x window cells
    grid_cell: float = 0.01  # m, robot-relative grid cell
    grid_x: tuple[float, float] = (-0.75, 0.75)  # m, robot frame, forward
    grid_y: tuple[float, float] = (-0.40, 0.40)  # m, robot frame, left
    base_height: float = 0.10  # m, chassis centre above the base plane
    ray_stride: tuple[int, int] = (2, 2)  # (rows, cols) of the range image used
    max_jump_xy: float = 0.5  # m between accepted frames
    max_jump_yaw_deg: float = 60.0
    min_overlap: int = 30  # points needed to estimate the z offset from data
    wall_deg: float = 50.0  # points on surfaces steeper than this are not fused

    def __post_init__(self):
        half = self.window * self.world_cell / 2 - 2 * self.world_cell
        reach = float(np.hypot(max(map(abs, self.grid_x)), max(map(abs, self.grid_y))))
        if reach > half:
            raise ValueError(f"window {self.window} x {self.world_cell} m cannot hold the robot grid "
                             f"(half-diagonal {reach:.3f} m > {half:.3f} m)")
        for name in ("nx", "ny"):
            span = getattr(self, "grid_" + name[1])
            if abs((span[1] - span[0]) / self.grid_cell - getattr(self, name)) > 1e-6:
                raise ValueError(f"grid_{name[1]} {span} is not a whole number of {self.grid_cell} m cells")

    @property
    def nx(self) -> int:
        return int(round((self.grid_x[1] - self.grid_x[0]) / self.grid_cell))

    @property
    def ny(self) -> int:
        return int(round((self.grid_y[1] - self.grid_y[0]) / self.grid_cell))

    def grid_centres(self):
        """Robot-frame cell centres: x (nx,), y (ny,) float32 m (read-only numpy arrays)."""
        return self._grid_centres

    @cached_property
    def _grid_centres(self):
        # once per params object (kept in its __dict__: not a field, so not compared or hashed)
        gx = self.grid_x[0] + (np.arange(self.nx) + 0.5) * self.grid_cell
        gy = self.grid_y[0] + (np.arange(self.ny) + 0.5) * self.grid_cell
        out = gx.astype(np.float32), gy.astype(np.float32)
        for a in out:
            a.setflags(write=False)
        return out


class Camera(NamedTuple):
    """The imager as plain arrays (from ``emu_mjx.sensors.camera_arrays``).

    rays: (H, W, 3) float32 unit pixel directions, body frame. mount: (3,) float32 m, body
    frame. max_range: float m.
    """

    rays: np.ndarray
    mount: np.ndarray
    max_range: float


class WorldState(NamedTuple):
    """Fused store of one robot (pytree; add a leading axis for batches).

    hsum, cnt: (window, window) float32 - sum of point heights (m, relative to the base plane
    of the last accepted frame) and number of points per slot. lo: (2,) int32 absolute cell
    index of the window's lower corner. pose: (3,) last accepted (x, y, yaw). pitch: ()
    last accepted pitch. started: () bool. flags: () int32 of the last update.
    """

    hsum: object
    cnt: object
    lo: object
    pose: object
    pitch: object
    started: object
    flags: object


class RobotGrid(NamedTuple):
    """Robot-relative height grid: height (nx, ny) m (NaN = unobserved), observed (nx, ny)
    in {0, 1}. Index [i, j]: x = grid_x[0] + (i + .5) * cell forward, y = grid_y[0] + (j + .5)
    * cell left."""

    height: object
    observed: object


def init_state(params: WorldModelParams = WorldModelParams(), xp=np) -> WorldState:
    """An empty store."""
    n = params.window
    f32 = xp.float32
    return WorldState(
        hsum=xp.zeros((n, n), f32),
        cnt=xp.zeros((n, n), f32),
        lo=xp.zeros((2,), xp.int32),
        pose=xp.zeros((3,), f32),
        pitch=xp.zeros((), f32),
        started=xp.zeros((), bool),
        flags=xp.zeros((), xp.int32),
    )


def wrap_angle(a):
    """Angle(s) (rad) wrapped to [-pi, pi): the onboard core's one definition (the stack's
    is `emu_mjx.sensors.wrap_angle`, the same formula; the core cannot import emu_mjx)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def _mod(a, n: int):
    """``a % n`` for an int array ``a`` and int ``n`` > 0 (in [0, n)), as ``a - n * (a // n)``:
    the same values; numpy's floor division by a scalar is several times faster than its
    integer remainder."""
    return a - n * (a // n)


def check_shapes(range_img, attitude, pose, cam: Camera):
    """Raise ValueError unless the frame fields have the camera's static shapes."""
    H, W = cam.rays.shape[:2]
    for name, a, shape in (("range", range_img, (H, W)), ("attitude", attitude, (3,)), ("pose", pose, (3,))):
        if tuple(np.shape(a)) != shape:
            raise ValueError(f"frame.{name} has shape {tuple(np.shape(a))}, expected {shape}")


def check_frame(frame, cam: Camera, state: WorldState | None = None,
                params: WorldModelParams = WorldModelParams()):
    """numpy path: raise ValueError naming the field if ``frame`` is bad (see module doc)."""
    check_shapes(frame.range, frame.attitude, frame.pose, cam)
    r = np.asarray(frame.range)
    bad = (r < 0) | (r > cam.max_range * 1.001)  # NaN compares False; -inf < 0, +inf > max
    if bad.any():
        k = int(np.argmax(bad.reshape(-1)))
        raise ValueError(
            f"frame.range has {int(bad.sum())} invalid pixels (negative, inf or > max_range "
            f"{cam.max_range} m), first at pixel {np.unravel_index(k, r.shape)} = {r.reshape(-1)[k]}; "
            "NaN is the only legal 'no return'"
        )
    for name in ("attitude", "pose"):
        a = np.asarray(getattr(frame, name))
        if not np.isfinite(a).all():
            raise ValueError(f"frame.{name} must be finite, got {a.tolist()}")
    goal = getattr(frame, "goal", None)
    if goal is not None and (np.shape(goal) != (3,) or not np.isfinite(goal).all()):
        raise ValueError(f"frame.goal must be finite (y_min, y_max, heading), got {np.asarray(goal).tolist()}")
    if state is not None and bool(state.started):
        p, q = np.asarray(frame.pose), np.asarray(state.pose)
        dxy = float(np.hypot(*(p[:2] - q[:2])))
        dyaw = float(abs(wrap_angle(p[2] - q[2])))
        if dxy > params.max_jump_xy or dyaw > np.deg2rad(params.max_jump_yaw_deg):
            raise ValueError(
                f"frame.pose jumped {dxy:.3f} m / {np.rad2deg(dyaw):.1f} deg since the last frame "
                f"(limits {params.max_jump_xy} m / {params.max_jump_yaw_deg} deg); call init_state() "
                "to restart the map"
            )


def frame_points(range_img, attitude, pose, cam: Camera, params: WorldModelParams, xp):
    """World (x, y) and base-relative height of the used rays.

    Returns wx, wy, z (N,) float32 and valid (N,) bool, N = rows/stride * cols/stride.
    ``valid`` excludes no-return pixels and points on steep surfaces (block walls, range
    jumps at block edges): a point is kept if the surface normal estimated from its image
    neighbours (either the upper or the lower row neighbour, with the column neighbours) is
    within ``wall_deg`` of vertical, or if its neighbours are not known. Wall points would
    otherwise smear intermediate heights into the cells beside every block edge.
    """
    sr, sc = params.ray_stride
    r = range_img[::sr, ::sc]
    rays = xp.asarray(cam.rays[::sr, ::sc])
    valid = xp.isfinite(r) & (r > 0) & (r <= cam.max_range)
    r = xp.where(valid, r, 0.0)
    m = cam.mount
    bx = m[0] + r * rays[..., 0]
    by = m[1] + r * rays[..., 1]
    bz = m[2] + r * rays[..., 2]
    roll, pitch, yaw = attitude[0], attitude[1], pose[2]
    cr, sr_, cp, sp = xp.cos(roll), xp.sin(roll), xp.cos(pitch), xp.sin(pitch)
    # levelled frame: Ry(pitch) @ Rx(roll) @ b
    ly = cr * by - sr_ * bz
    lz0 = sr_ * by + cr * bz
    lx = cp * bx + sp * lz0
    lz = -sp * bx + cp * lz0
    flat = _not_steep(lx, ly, lz, valid, np.cos(np.deg2rad(params.wall_deg)), xp)
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    wx = pose[0] + cy * lx - sy * ly
    wy = pose[1] + sy * lx + cy * ly
    z = lz + params.base_height
    return wx.reshape(-1), wy.reshape(-1), z.reshape(-1), (valid & flat).reshape(-1)


def _not_steep(lx, ly, lz, valid, cos_max, xp):
    """(Hs, Ws) bool: surface at each image point is not steeper than acos(cos_max).

    lx, ly, lz (Hs, Ws): levelled points; rows are image rows (range grows upwards in the
    image). Works on the three components separately: contiguous (Hs, Ws) arrays are
    several times cheaper in numpy than strided views of one (Hs, Ws, 3) array.
    """
    nan = np.float32(np.nan)
    P = [xp.where(valid, c, nan) for c in (lx, ly, lz)]
    pad_r = xp.full((1,) + P[0].shape[1:], nan, P[0].dtype)
    pad_c = xp.full((P[0].shape[0], 1), nan, P[0].dtype)
    up = [xp.concatenate([pad_r, c[:-1]], 0) - c for c in P]  # previous row minus this
    dn = [xp.concatenate([c[1:], pad_r], 0) - c for c in P]  # next row minus this
    lf = [xp.concatenate([pad_c, c[:, :-1]], 1) for c in P]
    rt = [xp.concatenate([c[:, 1:], pad_c], 1) for c in P]
    # a point's three components are NaN together, so one component's mask serves all
    has_l, has_r = xp.isfinite(lf[0]), xp.isfinite(rt[0])
    col = [xp.where(has_l & has_r, r - l, xp.where(has_r, r - c, l - c)) for c, l, r in zip(P, lf, rt)]

    def flat_with(a):
        nx = a[1] * col[2] - a[2] * col[1]
        ny = a[2] * col[0] - a[0] * col[2]
        nz = a[0] * col[1] - a[1] * col[0]
        n2 = nx * nx + ny * ny + nz * nz
        known = xp.isfinite(n2) & (n2 > 0)
        return known & (nz * nz >= cos_max * cos_max * n2), known

    f_up, k_up = flat_with(up)
    f_dn, k_dn = flat_with(dn)
    return f_up | f_dn | ~(k_up | k_dn)


def _slot_keep(lo_old, lo_new, n, xp):
    """(n,) bool: slot a keeps its absolute cell when the window moves lo_old -> lo_new."""
    a = xp.arange(n, dtype=xp.int32)
    i_old = lo_old + _mod(a - lo_old, n)
    i_new = lo_new + _mod(a - lo_new, n)
    return i_old == i_new


def update(state: WorldState, frame, cam: Camera, params: WorldModelParams = WorldModelParams(),
           xp=np) -> WorldState:
    """Fuse one frame (fields ``range``, ``attitude``, ``pose``) into the store.

    Pure; shapes static. Bad frames follow the rule in the module doc (``flags``).
    """
    check_shapes(frame.range, frame.attitude, frame.pose, cam)
    f32 = xp.float32
    n = params.window
    c = params.world_cell
    rimg = xp.asarray(frame.range, f32)
    att = xp.asarray(frame.attitude, f32)
    pose = xp.asarray(frame.pose, f32)

    bad_range = xp.any((rimg < 0) | (rimg > cam.max_range * 1.001))  # NaN compares False; +-inf caught
    bad_pose = ~(xp.all(xp.isfinite(att)) & xp.all(xp.isfinite(pose)))
    use = ~(bad_range | bad_pose)
    att = xp.where(xp.isfinite(att), att, 0.0)
    pose = xp.where(xp.isfinite(pose), pose, state.pose)
    dxy = xp.sqrt(xp.sum((pose[:2] - state.pose[:2]) ** 2))
    dyaw = xp.abs(wrap_angle(pose[2] - state.pose[2]))
    jump = use & state.started & ((dxy > params.max_jump_xy) | (dyaw > np.deg2rad(params.max_jump_yaw_deg)))
    reset = jump | ~state.started

    wx, wy, z, valid = frame_points(rimg, att, pose, cam, params, xp)
    lo_new = (xp.floor(pose[:2] / c).astype(xp.int32) - n // 2).astype(xp.int32)
    lo_new = xp.where(use, lo_new, state.lo).astype(xp.int32)
    keep_x = _slot_keep(state.lo[0], lo_new[0], n, xp) & ~(reset & use)  # a dropped frame keeps everything
    keep = keep_x[:, None] & _slot_keep(state.lo[1], lo_new[1], n, xp)[None, :]
    cnt_old = xp.where(keep, state.cnt, 0.0).reshape(-1)
    sum_old = xp.where(keep, state.hsum, 0.0).reshape(-1)

    I = xp.floor(wx / c).astype(xp.int32)
    J = xp.floor(wy / c).astype(xp.int32)
    inwin = use & valid & (I >= lo_new[0]) & (I < lo_new[0] + n) & (J >= lo_new[1]) & (J < lo_new[1] + n)
    flat = _mod(I, n) * n + _mod(J, n)
    w = xp.where(inwin, 1.0, 0.0).astype(f32)

    # z offset that re-references the store to the new base plane: robust mean over the
    # new points that land on already-observed slots of (point height - slot mean)
    c_at = take(xp, cnt_old, flat)
    ov = inwin & (c_at > 0)
    d = xp.where(ov, z - take(xp, sum_old, flat) / xp.maximum(c_at, 1.0), 0.0)
    # count_nonzero: the same count as a sum over the mask, several times faster in numpy
    m = xp.sum(d) / xp.maximum(xp.count_nonzero(ov), 1)
    for tol in (0.03, 0.01):
        sel = ov & (xp.abs(d - m) < tol)
        n_sel = xp.count_nonzero(sel)
        m = xp.sum(xp.where(sel, d, 0.0)) / xp.maximum(n_sel, 1)
    fwd = xp.cos(state.pose[2]) * (pose[0] - state.pose[0]) + xp.sin(state.pose[2]) * (pose[1] - state.pose[1])
    prior = fwd * xp.sin(0.5 * (att[1] + state.pitch))
    offset = xp.where(n_sel >= params.min_overlap, m, prior)
    offset = xp.where(reset | ~use, 0.0, offset).astype(f32)

    cnt = cnt_old + bincount(xp, flat, w, n * n)
    hsum = sum_old + cnt_old * offset + bincount(xp, flat, w * z, n * n)
    flags = (xp.where(bad_range, FLAG_BAD_RANGE, 0) + xp.where(bad_pose, FLAG_BAD_POSE, 0)
             + xp.where(jump, FLAG_POSE_JUMP, 0)).astype(xp.int32)
    return WorldState(
        hsum=hsum.reshape(n, n),  # float32 already (no copy on the numpy path)
        cnt=cnt.reshape(n, n),
        lo=lo_new,
        pose=xp.where(use, pose, state.pose).astype(f32),
        pitch=xp.where(use, att[1], state.pitch).astype(f32),
        started=state.started | use,
        flags=flags,
    )


def robot_grid(state: WorldState, params: WorldModelParams = WorldModelParams(), xp=np) -> RobotGrid:
    """Robot-relative grid around the last accepted pose (see module doc). NaN = unobserved."""
    n = params.window
    c = params.world_cell
    gx, gy = params.grid_centres()
    gx = xp.asarray(gx)[:, None]
    gy = xp.asarray(gy)[None, :]
    cy, sy = xp.cos(state.pose[2]), xp.sin(state.pose[2])
    wx = state.pose[0] + cy * gx - sy * gy
    wy = state.pose[1] + sy * gx + cy * gy
    I = xp.floor(wx / c).astype(xp.int32)
    J = xp.floor(wy / c).astype(xp.int32)
    # the window is centred on this pose and holds the grid's half-diagonal (checked in
    # WorldModelParams), so every grid cell lies inside it: no in-window test needed
    flat = _mod(I, n) * n + _mod(J, n)
    cnt = take(xp, state.cnt.reshape(-1), flat)  # (nx, ny)
    hs = take(xp, state.hsum.reshape(-1), flat)
    obs = (cnt > 0) & state.started
    height = xp.where(obs, hs / xp.maximum(cnt, 1.0), np.nan).astype(xp.float32)
    return RobotGrid(height=height, observed=obs.astype(xp.float32))


def store_heights(state: WorldState, params: WorldModelParams = WorldModelParams(), xp=np):
    """The store unrolled to world order: (heights (n, n) NaN = unobserved, x0, y0) where
    heights[a, b] is the cell with corner x = x0 + a*c, y = y0 + b*c (first axis x)."""
    n = params.window
    a = xp.arange(n)
    sx = (state.lo[0] + a) % n
    sy = (state.lo[1] + a) % n
    cnt = state.cnt[sx][:, sy]
    hs = state.hsum[sx][:, sy]
    h = xp.where(cnt > 0, hs / xp.maximum(cnt, 1.0), np.nan)
    return h, state.lo[0] * params.world_cell, state.lo[1] * params.world_cell
