import math

import mujoco
import pytest

from emu_mjx import ACTION_NAMES, ATOMIC_ACTIONS, RobotParams
from emu_mjx.robot import wheel_speeds
from emu_mjx.scene import PhysicsParams, window_half_width, windowed_scene_xml


def test_actions_in_paper_order():
    assert ACTION_NAMES == (
        "forward_left", "forward", "forward_right", "spin_left",
        "spin_right", "backward_left", "backward", "backward_right",
    )
    # forward turns: inner (turn-side) wheels slower; spins: opposite signs; backward mirrors forward
    for i, j in [(0, 7), (1, 6), (2, 5)]:
        a, b = ATOMIC_ACTIONS[i], ATOMIC_ACTIONS[j]
        assert (a.left, a.right) == (-b.right, -b.left)
    assert ATOMIC_ACTIONS[3].left < 0 < ATOMIC_ACTIONS[3].right
    assert ATOMIC_ACTIONS[4].right < 0 < ATOMIC_ACTIONS[4].left


def test_wheel_speeds_and_unknown_action():
    p = RobotParams()
    assert wheel_speeds("forward", p) == (p.max_wheel_speed, p.max_wheel_speed)
    assert wheel_speeds(3, p) == (-p.max_wheel_speed, p.max_wheel_speed)
    for bad in ("fly", 8, -1, 1.5, True):
        with pytest.raises(ValueError, match="action"):
            wheel_speeds(bad, p)


@pytest.mark.parametrize("field,value", [
    ("chassis_mass", -1.0), ("wheel_radius", 0.0), ("friction", float("nan")), ("motor_torque", float("inf")),
])
def test_robot_params_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"RobotParams.{field}"):
        RobotParams(**{field: value})


def test_robot_params_round_trip_and_geometry():
    p = RobotParams()
    assert RobotParams.from_dict(p.to_dict()) == p
    assert 0.04 < p.ground_clearance < p.wheel_radius
    with pytest.raises(ValueError, match="track"):
        RobotParams(track=0.2)


@pytest.mark.parametrize("xml_fn", ["windowed", "static"])
def test_mjcf_compiles_with_sphere_colliders(xml_fn):
    p, ph = RobotParams(), PhysicsParams()
    xml = windowed_scene_xml(p, ph, 0.1, static=(xml_fn == "static"))
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.nq == 11 and m.nv == 10 and m.nu == 4
    colliders = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)
                 if m.geom_bodyid[g] != 0 and m.geom_conaffinity[g] and not m.body_mocapid[m.geom_bodyid[g]] >= 0]
    assert sorted(colliders) == sorted([f"wheel_{w}" for w in ("fl", "fr", "rl", "rr")] + ["belly0", "belly1", "belly2"])
    for name in colliders:
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
    if xml_fn == "windowed":
        # each collider pairs only with its own window: 9 boxes each at 10 cm blocks
        k = window_half_width(p.wheel_radius, 0.1)
        assert k == 1 and m.nmocap == len(colliders) * (2 * k + 1) ** 2


def test_physics_params_validation():
    with pytest.raises(ValueError, match="timestep"):
        PhysicsParams(timestep=0.0)
    with pytest.raises(ValueError, match="iterations"):
        PhysicsParams(iterations=0)
    ph = PhysicsParams()
    assert ph.drive_steps == 100 and ph.action_steps == 150


def test_sensor_mount_matches_the_robot_body():
    """The imager site in the MJCF and the sensor model agree on where the imager is."""
    from emu_mjx.sensors import SensorParams

    p, s = RobotParams(), SensorParams()
    assert s.mount == pytest.approx((p.sensor_pole_x, 0.0, p.chassis_size[2] / 2 + p.sensor_pole_height))
    assert math.radians(s.tilt_deg) == pytest.approx(p.sensor_tilt)
