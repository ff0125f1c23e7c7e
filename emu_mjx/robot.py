"""The Emu robot: physical parameters, the eight atomic actions, and its MJCF body.

Emu is a four-wheel-drive skid-steer robot about the size of a RoboCup Rescue robot.
The simulated body is a free-floating chassis with four driven wheels. The parts that
touch the terrain are spheres: one per wheel and a row of "belly" spheres under the
chassis, so that high-centring on a block is possible. Spheres are used because MJX's
JAX backend collides spheres with planes and boxes cheaply and exactly, it has no
cylinder-height-field collider, and a sphere emits one contact per pair in both MuJoCo
and MJX, which keeps the two backends in agreement (docs/decisions.md).

Frames: body x forward, y left, z up; world x is the corridor's desired direction.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

__all__ = ["RobotParams", "AtomicAction", "ATOMIC_ACTIONS", "ACTION_NAMES", "wheel_speeds"]


@dataclasses.dataclass(frozen=True)
class RobotParams:
    """Physical parameters of the simulated Emu (SI units: m, kg, s, rad, N m).

    Attributes:
      chassis_size: full length, width, height of the chassis box (m).
      chassis_mass: chassis mass without wheels (kg).
      wheel_radius: wheel radius (m); also the radius of the wheel's contact sphere.
      wheel_width: wheel width (m); used for the wheel's inertia and drawing only.
      wheel_mass: mass of one wheel (kg).
      wheelbase: distance between front and rear axles (m).
      track: distance between left and right wheel centres (m).
      axle_height: height of the axles above the chassis bottom (m); negative puts the
        axles below the belly, which sets the ground clearance.
      belly_spheres: (x, y) positions in the body frame of the belly contact spheres (m).
      belly_radius: radius of each belly sphere (m).
      max_wheel_speed: wheel angular speed at full command (rad/s).
      motor_torque: stall torque of each wheel motor (N m). The motor is a DC motor at
        full voltage: torque = motor_torque * (target - speed) / max_wheel_speed, a
        velocity servo whose gain follows from the stall torque and free speed.
      wheel_armature: reflected rotor inertia of each geared wheel motor (kg m^2); it
        also keeps the stiff velocity servo stable at a 10 ms time step.
      friction: sliding friction coefficient between wheels/belly and the terrain.
      sensor_pole_height: height of the range imager above the chassis top (m).
      sensor_pole_x: position of the pole along the body x axis (m).
      sensor_tilt: downward tilt of the range imager (rad, positive looks down).
    """

    chassis_size: tuple[float, float, float] = (0.40, 0.26, 0.10)
    chassis_mass: float = 8.0
    wheel_radius: float = 0.075
    wheel_width: float = 0.05
    wheel_mass: float = 0.4
    wheelbase: float = 0.26
    track: float = 0.34
    axle_height: float = 0.01
    belly_spheres: tuple[tuple[float, float], ...] = ((-0.10, 0.0), (0.0, 0.0), (0.10, 0.0))
    belly_radius: float = 0.04
    max_wheel_speed: float = 3.0
    motor_torque: float = 8.0
    wheel_armature: float = 0.02
    friction: float = 1.0
    sensor_pole_height: float = 0.45
    sensor_pole_x: float = -0.15
    sensor_tilt: float = math.radians(47.4)

    def __post_init__(self):
        _positive = {
            "chassis_mass": self.chassis_mass,
            "wheel_radius": self.wheel_radius,
            "wheel_width": self.wheel_width,
            "wheel_mass": self.wheel_mass,
            "wheelbase": self.wheelbase,
            "track": self.track,
            "belly_radius": self.belly_radius,
            "max_wheel_speed": self.max_wheel_speed,
            "motor_torque": self.motor_torque,
            "wheel_armature": self.wheel_armature,
            "friction": self.friction,
        }
        for name, value in _positive.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"RobotParams.{name}: expected a finite number > 0, got {value!r}")
        if len(self.chassis_size) != 3 or not all(s > 0 for s in self.chassis_size):
            raise ValueError(f"RobotParams.chassis_size: expected 3 lengths > 0 m, got {self.chassis_size!r}")
        if self.track / 2 - self.wheel_width / 2 < self.chassis_size[1] / 2:
            raise ValueError(
                "RobotParams.track: wheels would intersect the chassis "
                f"(track {self.track} m, chassis width {self.chassis_size[1]} m)"
            )
        if not self.belly_spheres:
            raise ValueError("RobotParams.belly_spheres: expected at least one (x, y) position")

    @property
    def ground_clearance(self) -> float:
        """Height of the lowest belly point above flat ground at rest (m)."""
        return self.wheel_radius - self.axle_height

    @property
    def motor_kv(self) -> float:
        """Velocity gain of each wheel motor (N m s / rad): stall torque / free speed."""
        return self.motor_torque / self.max_wheel_speed

    @property
    def rest_height(self) -> float:
        """Height of the chassis centre above flat ground at rest (m)."""
        return self.wheel_radius - self.axle_height + self.chassis_size[2] / 2

    @property
    def footprint(self) -> tuple[float, float]:
        """Outline of the whole robot seen from above, wheels included: (length along the
        heading, width) in m, for drawings and recordings."""
        length = max(self.chassis_size[0], self.wheelbase + 2 * self.wheel_radius)
        return (length, self.track + self.wheel_width)

    @property
    def collider_radii(self) -> tuple[float, ...]:
        """Radii of the terrain colliders: four wheels, then the belly spheres (m)."""
        return (self.wheel_radius,) * 4 + (self.belly_radius,) * len(self.belly_spheres)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RobotParams":
        d = dict(d)
        d["chassis_size"] = tuple(d["chassis_size"])
        d["belly_spheres"] = tuple(tuple(p) for p in d["belly_spheres"])
        return cls(**d)


class AtomicAction(NamedTuple):
    """One stop-and-go atomic action: left and right wheel commands in [-1, 1] of full speed."""

    name: str
    left: float
    right: float


# The paper's eight actions in its order (Section I-B). Turns drive the inner side at a
# quarter of full speed.
# Backward turns are named like a car reversing with the wheel turned: backward-left moves
# the rear to the left, so the heading turns clockwise.
ATOMIC_ACTIONS: tuple[AtomicAction, ...] = (
    AtomicAction("forward_left", 0.25, 1.0),
    AtomicAction("forward", 1.0, 1.0),
    AtomicAction("forward_right", 1.0, 0.25),
    AtomicAction("spin_left", -1.0, 1.0),
    AtomicAction("spin_right", 1.0, -1.0),
    AtomicAction("backward_left", -0.25, -1.0),
    AtomicAction("backward", -1.0, -1.0),
    AtomicAction("backward_right", -1.0, -0.25),
)
ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in ATOMIC_ACTIONS)


def wheel_speeds(action, params: RobotParams) -> tuple[float, float]:
    """Left and right wheel speed targets (rad/s) of an atomic action given by index or name."""
    if isinstance(action, str):
        if action not in ACTION_NAMES:
            raise ValueError(f"action: unknown atomic action {action!r}; expected one of {ACTION_NAMES}")
        action = ACTION_NAMES.index(action)
    if not isinstance(action, (int,)) or isinstance(action, bool) or not 0 <= action < len(ATOMIC_ACTIONS):
        raise ValueError(f"action: expected an index 0..7 or a name, got {action!r}")
    a = ATOMIC_ACTIONS[action]
    return a.left * params.max_wheel_speed, a.right * params.max_wheel_speed
