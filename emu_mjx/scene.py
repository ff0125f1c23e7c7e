"""MJCF scenes: the robot on a terrain of square blocks, for both simulation backends.

Terrain is a grid of square blocks (posts) standing on flat ground at z = 0. Two scene
layouts hold the same physics:

* **native** (MuJoCo C, the reference): the same per-collider windows as below, as static
  world geoms, wider (k covers the radius plus the farthest the collider can travel in
  a chunk of the rollout) and re-laid between chunks (`sim_native`). One model serves
  every terrain; each run's copy of it gets its window positions and friction.
* **MJX**: MJX checks every candidate geom pair at every step, so a whole
  stepfield of boxes would be slow. Instead each terrain collider of the robot (four
  wheel spheres and the belly spheres) owns a small window of (2k+1) x (2k+1) box geoms
  on mocap bodies, with k = ceil(radius / block_width). Before every step the window is
  re-placed over the blocks around the collider (`window_positions`), with
  contype/conaffinity bits so a collider only pairs with its own window. A sphere
  centred in block (i, j) can only touch blocks i +- k, j +- k, so the contacts are
  exactly those of the native scene.

Blocks of height <= 0 (and cells off the grid) are sunk out of reach; the floor plane
carries the robot there.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from emu_mjx.robot import RobotParams

__all__ = [
    "PhysicsParams",
    "boxes_scene_xml",
    "collider_centres",
    "collider_ids",
    "collider_names",
    "collider_offsets",
    "collider_positions",
    "hfield_scene_xml",
    "quat_to_matrix",
    "robot_mjcf",
    "window_half_width",
    "window_positions",
    "windowed_scene_xml",
]

# Half height of every block box (m). Blocks are posts reaching well below the floor.
BLOCK_HALF_HEIGHT = 0.5
# Where a window box goes when its block is floor or off the grid: top 1 m below the floor.
SUNK_Z = -1.0 - BLOCK_HALF_HEIGHT
MAX_BLOCK_HEIGHT = 2 * BLOCK_HALF_HEIGHT - 0.05
TERRAIN_FRICTION = 0.1  # MuJoCo takes the larger of the two geoms' friction: the robot's.
# Constraint-solver iterations at least on a height field (docs/decisions.md, Fine terrain):
# with 10-30 contacts per step the 4 that block fields need leave the solver unconverged,
# and MJX and native MuJoCo then end an action on rubble apart (7 of 16 within 1 cm and 1
# degree at 4 iterations, 13 at 5, 15 at 6, 16 at 8 and at 30).
HFIELD_SOLVER_ITERATIONS = 8


@dataclasses.dataclass(frozen=True)
class PhysicsParams:
    """Static simulation settings (Python values; changing one recompiles MJX functions).

    Attributes:
      timestep: physics time step (s).
      drive_time: how long an atomic action drives the wheels (s); the paper's 1 s.
      settle_time: how long the robot stands with wheels braked after an action (s).
      iterations: constraint-solver iterations (on a height field at least
        `HFIELD_SOLVER_ITERATIONS`).
      ls_iterations: line-search iterations of the Newton solver.
      friction_jitter: per-run friction is friction * U(1 - j, 1 + j).
      motor_gain_jitter: per-run, per-side wheel-speed gain is U(1 - j, 1 + j).
      pose_jitter: per-teleport (x, y) jitter (m) and yaw jitter (rad), uniform +-.
      max_contacts: MJX only: at most this many contacts per robot-step go to the
        constraint solver, the most penetrating ones (MJX's ``max_contact_points``;
        0 = every candidate pair, 70 with the default robot). The robot touches at most
        8 at once in our rollouts, so 16 changes nothing but the solver's size
        (docs/decisions.md). Native MuJoCo only ever solves the touching pairs.
    """

    timestep: float = 0.01
    drive_time: float = 1.0
    settle_time: float = 0.5
    iterations: int = 4
    ls_iterations: int = 6
    friction_jitter: float = 0.1
    motor_gain_jitter: float = 0.05
    pose_jitter: tuple[float, float] = (0.005, math.radians(0.5))
    max_contacts: int = 16

    def __post_init__(self):
        if not self.timestep > 0 or not math.isfinite(self.timestep):
            raise ValueError(f"PhysicsParams.timestep: expected > 0 s, got {self.timestep!r}")
        for name in ("drive_time", "settle_time"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"PhysicsParams.{name}: expected >= 0 s, got {v!r}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError("PhysicsParams.iterations, ls_iterations: expected >= 1")
        if int(self.max_contacts) != self.max_contacts or self.max_contacts < 0:
            raise ValueError(f"PhysicsParams.max_contacts: expected an integer >= 0, got {self.max_contacts!r}")

    @property
    def drive_steps(self) -> int:
        return int(round(self.drive_time / self.timestep))

    @property
    def action_steps(self) -> int:
        return int(round((self.drive_time + self.settle_time) / self.timestep))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def window_half_width(radius: float, block_width: float) -> int:
    """Blocks on each side of a collider's own block that a sphere of `radius` can touch."""
    return max(1, int(math.ceil(radius / block_width - 1e-9)))


def _f(*xs) -> str:
    return " ".join(f"{x:.6g}" for x in xs)


WHEEL_CORNERS = (("fl", 1, 1), ("fr", 1, -1), ("rl", -1, 1), ("rr", -1, -1))


def collider_positions(params: RobotParams) -> np.ndarray:
    """(n_coll, 3) centres of the terrain colliders in the chassis frame at rest (m): the
    four wheels FL, FR, RL, RR, then the belly spheres (`RobotParams.collider_radii`)."""
    hz = params.chassis_size[2] / 2
    wheels = [(sx * params.wheelbase / 2, sy * params.track / 2, -hz + params.axle_height) for _, sx, sy in WHEEL_CORNERS]
    belly = [(bx, by, -hz + params.belly_radius) for bx, by in params.belly_spheres]
    return np.array(wheels + belly, np.float64)


def robot_mjcf(params: RobotParams, collider_affinity: list[int] | None = None) -> str:
    """The robot's <body> element. `collider_affinity[c]` is the conaffinity of collider c
    (four wheels FL, FR, RL, RR, then the belly spheres); default: floor bit only."""
    p = params
    hx, hy, hz = (s / 2 for s in p.chassis_size)
    n_coll = 4 + len(p.belly_spheres)
    aff = collider_affinity or [1] * n_coll
    centres = collider_positions(p)
    fr = _f(p.friction, 0.005, 0.0001)
    parts = [
        f'<body name="chassis" pos="0 0 {p.rest_height:.6g}">',
        '  <freejoint name="root"/>',
        f'  <geom name="chassis" type="box" size="{_f(hx, hy, hz)}" mass="{p.chassis_mass:.6g}" '
        'contype="0" conaffinity="0" rgba="0.85 0.55 0.1 1"/>',
        f'  <geom name="pole" type="capsule" fromto="{_f(p.sensor_pole_x, 0, hz, p.sensor_pole_x, 0, hz + p.sensor_pole_height)}" '
        'size="0.012" mass="0.3" contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1"/>',
        f'  <site name="imager" pos="{_f(p.sensor_pole_x, 0, hz + p.sensor_pole_height)}" '
        f'euler="0 {p.sensor_tilt:.6g} 0" size="0.02"/>',
    ]
    for b in range(len(p.belly_spheres)):
        parts.append(
            f'  <geom name="belly{b}" type="sphere" size="{p.belly_radius:.6g}" '
            f'pos="{_f(*centres[4 + b])}" mass="0" contype="0" conaffinity="{aff[4 + b]}" '
            f'condim="3" friction="{fr}" rgba="0.5 0.3 0.1 0.4"/>'
        )
    for w, (name, _, _) in enumerate(WHEEL_CORNERS):
        parts += [
            f'  <body name="wheel_{name}" pos="{_f(*centres[w])}">',
            f'    <joint name="wheel_{name}" type="hinge" axis="0 1 0" damping="0.01" armature="{p.wheel_armature:.6g}"/>',
            f'    <geom name="wheel_{name}" type="sphere" size="{p.wheel_radius:.6g}" mass="{p.wheel_mass:.6g}" '
            f'contype="0" conaffinity="{aff[w]}" condim="3" friction="{fr}" rgba="0.1 0.1 0.1 1"/>',
            "  </body>",
        ]
    parts.append("</body>")
    return "\n".join("    " + line for line in parts)


def _actuators(params: RobotParams) -> str:
    # No force clamp: a DC motor's torque falls linearly with speed (RobotParams.motor_torque),
    # and MJX and MuJoCo differ in the implicit derivative of a clamped actuator.
    return "\n".join(
        f'    <velocity name="motor_{n}" joint="wheel_{n}" kv="{params.motor_kv:.6g}"/>'
        for n, _, _ in WHEEL_CORNERS
    )


def _max_contacts(physics: PhysicsParams) -> str:
    if not physics.max_contacts:
        return ""
    return f'\n  <custom><numeric name="max_contact_points" data="{int(physics.max_contacts)}"/></custom>'


def _header(physics: PhysicsParams) -> str:
    return f"""<mujoco model="emu">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics.timestep:.6g}" integrator="implicitfast" iterations="{physics.iterations}"
          ls_iterations="{physics.ls_iterations}" cone="pyramidal"/>
  <size memory="8M"/>{_max_contacts(physics)}
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="0"
          friction="{_f(TERRAIN_FRICTION, 0.005, 0.0001)}" rgba="0.6 0.6 0.6 1"/>
"""


def _window_elems(prefix: str, half_width: int, contype: int, block_width: float, mocap: bool) -> list[str]:
    """(2h+1)^2 block boxes of one window: on mocap bodies (MJX) or static world geoms (native)."""
    return _box_elems(prefix, (2 * half_width + 1) ** 2, contype, block_width, mocap)


def _box_elems(prefix: str, n: int, contype: int, block_width: float, mocap: bool) -> list[str]:
    """n window boxes named prefix_0 ... (sunk, block_width wide until laid)."""
    hb = block_width / 2
    geom = (f'type="box" size="{_f(hb, hb, BLOCK_HALF_HEIGHT)}" contype="{contype}" conaffinity="0" '
            f'friction="{_f(TERRAIN_FRICTION, 0.005, 0.0001)}" rgba="0.75 0.65 0.45 1"')
    if mocap:
        return [f'    <body name="{prefix}_{i}" mocap="true" pos="0 0 {SUNK_Z:.6g}"><geom {geom}/></body>'
                for i in range(n)]
    return [f'    <geom name="{prefix}_{i}" pos="0 0 {SUNK_Z:.6g}" {geom}/>' for i in range(n)]


def _scene(params: RobotParams, physics: PhysicsParams, bodies: list[str], affinity: list[int]) -> str:
    return (
        _header(physics)
        + "\n".join(bodies)
        + "\n"
        + robot_mjcf(params, affinity)
        + "\n  </worldbody>\n  <actuator>\n"
        + _actuators(params)
        + "\n  </actuator>\n</mujoco>\n"
    )


def windowed_scene_xml(params: RobotParams, physics: PhysicsParams, block_width: float,
                       half_widths: tuple[int, ...] | None = None, static: bool = False) -> str:
    """A scene with one window of block boxes per terrain collider (see module docstring).

    Collider c (four wheels FL, FR, RL, RR, then the belly spheres) pairs only with its
    own window (contype/conaffinity bit c + 1) and the floor (bit 0). Windows are
    ordered collider by collider, each row-major over (di, dj) in [-k, k]^2; k defaults
    to `window_half_width(radius, block_width)`.

    static=False: boxes on mocap bodies, re-placed every step (MJX). static=True: static
    world geoms whose geom_pos the native backend lays between chunks of a rollout;
    midphase is then disabled, because its bounding-volume tree of the world body is
    built when the model compiles and would miss boxes that moved since.
    """
    radii = params.collider_radii
    if len(radii) > 30:
        raise ValueError("RobotParams.belly_spheres: at most 26 belly spheres (contype has 32 bits)")
    if half_widths is None:
        half_widths = tuple(window_half_width(r, block_width) for r in radii)
    if len(half_widths) != len(radii):
        raise ValueError(f"half_widths: expected {len(radii)} window half widths, got {len(half_widths)}")
    elems = []
    for c, k in enumerate(half_widths):
        elems += _window_elems(f"win{c}", int(k), 1 << (c + 1), block_width, mocap=not static)
    xml = _scene(params, physics, elems, [1 | (1 << (c + 1)) for c in range(len(radii))])
    if static:
        xml = xml.replace('cone="pyramidal"/>', 'cone="pyramidal">\n    <flag midphase="disable"/>\n  </option>', 1)
    return xml


def boxes_scene_xml(params: RobotParams, physics: PhysicsParams, cell: float, slots: int,
                    static: bool = False) -> str:
    """`windowed_scene_xml` for merged boxes (`emu_mjx.colliders`): `slots` window boxes
    per collider (win{c}_0 ...), whose positions and sizes are laid per run."""
    elems = []
    for c in range(len(params.collider_radii)):
        elems += _box_elems(f"win{c}", int(slots), 1 << (c + 1), cell, mocap=not static)
    xml = _scene(params, physics, elems, [1 | (1 << (c + 1)) for c in range(len(params.collider_radii))])
    return _no_midphase(xml) if static else xml


def hfield_scene_xml(params: RobotParams, physics: PhysicsParams, nrow: int, ncol: int,
                     size: tuple[float, float, float, float]) -> str:
    """The robot over one height field (`emu_mjx.colliders.HFieldLayout`, elevations laid
    per run in hfield_data), named "terrain"; it pairs with every collider (bit 1), the
    floor with none (the field has a flat margin around the grid). The solver runs at least
    `HFIELD_SOLVER_ITERATIONS` iterations, whatever `physics.iterations` says (both
    backends build their height-field scene here)."""
    physics = dataclasses.replace(physics, iterations=max(physics.iterations, HFIELD_SOLVER_ITERATIONS))
    hf = (f'  <asset><hfield name="terrain" nrow="{int(nrow)}" ncol="{int(ncol)}" size="{_f(*size)}"/></asset>\n'
          '  <worldbody>')
    elems = [f'    <geom name="terrain" type="hfield" hfield="terrain" contype="2" conaffinity="0" '
             f'friction="{_f(TERRAIN_FRICTION, 0.005, 0.0001)}" rgba="0.75 0.65 0.45 1"/>']
    xml = _scene(params, physics, elems, [2] * len(params.collider_radii))
    # midphase off: its bounding-volume tree would hold the field where it compiled, not
    # where each run's terrain puts it (geom_pos)
    return _no_midphase(xml.replace("  <worldbody>", hf, 1))


def _no_midphase(xml: str) -> str:
    return xml.replace('cone="pyramidal"/>', 'cone="pyramidal">\n    <flag midphase="disable"/>\n  </option>', 1)


def collider_names(params: RobotParams) -> list[str]:
    """Geom names of the terrain colliders: wheels FL, FR, RL, RR, then the belly spheres."""
    return [f"wheel_{w}" for w, _, _ in WHEEL_CORNERS] + [f"belly{b}" for b in range(len(params.belly_spheres))]


def collider_ids(model, params: RobotParams) -> np.ndarray:
    """Geom ids of the terrain colliders in a compiled scene (order of `collider_names`)."""
    import mujoco

    return np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in collider_names(params)])


def collider_offsets(model, collider_ids) -> np.ndarray:
    """(n_coll, 3) collider centres in the chassis frame (m), from a compiled scene at rest."""
    import mujoco

    d = mujoco.MjData(model)
    d.qpos[:] = 0
    d.qpos[3] = 1.0
    mujoco.mj_kinematics(model, d)
    return np.array(d.geom_xpos[collider_ids])


def quat_to_matrix(q, xp=np):
    """Rotation body -> world (..., 3, 3) from quaternions (..., 4) = (w, x, y, z), normalised."""
    q = q / xp.sqrt(xp.sum(q * q, axis=-1, keepdims=True))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def collider_centres(qpos, offsets, xp=np):
    """World centres (..., n_coll, 3) of the terrain colliders for free-joint qpos (..., >= 7)
    and collider offsets (n_coll, 3) in the chassis frame (m)."""
    R = quat_to_matrix(qpos[..., 3:7], xp)
    return qpos[..., None, :3] + xp.einsum("...ij,cj->...ci", R, offsets)


def window_positions(centres, blocks, origin, block_width: float, half_widths, xp=np):
    """Positions of windows of boxes over the blocks around `centres`, for mocap bodies
    (MJX) or static patch geoms (native). Written once for numpy and jax.numpy.

    Args:
      centres: (n, 3) or batched (B, n, 3) world positions the windows follow (m).
      blocks: (ny, nx) or batched (B, ny, nx) block-top heights (m); 0 = floor.
      origin: (2,) or (B, 2) world (x, y) of block [0, 0]'s corner (m).
      block_width: block side (m).
      half_widths: per centre window half width k (static ints).

    Returns:
      (n_boxes, 3) or (B, n_boxes, 3) box centres; floor and off-grid cells sunk.
    """
    batched = centres.ndim == 3
    if not batched:
        centres, blocks, origin = centres[None], blocks[None], origin[None]
    ny, nx = blocks.shape[-2:]
    B = centres.shape[0]
    b = xp.arange(blocks.shape[0])[:, None, None, None]
    ox, oy = origin[:, 0, None, None, None], origin[:, 1, None, None, None]
    out = []
    # consecutive colliders with the same k at once: (B, colliders, 2k+1, 2k+1)
    start = 0
    while start < len(half_widths):
        k = half_widths[start]
        stop = start
        while stop < len(half_widths) and half_widths[stop] == k:
            stop += 1
        d = xp.arange(-k, k + 1)
        col0 = xp.floor((centres[:, start:stop, 0] - origin[:, None, 0]) / block_width).astype(xp.int32)
        row0 = xp.floor((centres[:, start:stop, 1] - origin[:, None, 1]) / block_width).astype(xp.int32)
        rows = row0[:, :, None, None] + d[None, None, :, None] + 0 * d[None, None, None, :]
        cols = col0[:, :, None, None] + 0 * d[None, None, :, None] + d[None, None, None, :]
        inside = (rows >= 0) & (rows < ny) & (cols >= 0) & (cols < nx)
        h = xp.where(inside, blocks[b, xp.clip(rows, 0, ny - 1), xp.clip(cols, 0, nx - 1)], 0.0)
        x = ox + (cols + 0.5) * block_width
        y = oy + (rows + 0.5) * block_width
        z = xp.where(h > 0, h - BLOCK_HALF_HEIGHT, SUNK_Z)
        out.append(xp.stack([x, y, z], -1).reshape(B, -1, 3))
        start = stop
    pos = xp.concatenate(out, 1)
    return pos if batched else pos[0]
