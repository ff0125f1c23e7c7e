"""emu_mjx: the simulated Emu robot and its world (terrain, physics backends, sensors)."""

from emu_mjx.robot import ACTION_NAMES, ATOMIC_ACTIONS, RobotParams
from emu_mjx.robot_logs import RobotLog, read_log_dir
from emu_mjx.scene import PhysicsParams
from emu_mjx.sensors import Frame, SensorParams
from emu_mjx.sim import Outcome, RestState, StepResult, TerrainBatch
from emu_mjx.terrain import (
    Corridor,
    Terrain,
    TerrainSpec,
    build_terrain,
    flat_spec,
    grid_spec_from_file,
    irregular_spec,
    random_sequence_specs,
    rubble_heights,
    sequence_spec,
    stepfield_spec,
)

__all__ = [
    "ACTION_NAMES",
    "ATOMIC_ACTIONS",
    "Corridor",
    "Frame",
    "Outcome",
    "PhysicsParams",
    "RestState",
    "RobotLog",
    "RobotParams",
    "SensorParams",
    "StepResult",
    "Terrain",
    "TerrainBatch",
    "TerrainSpec",
    "build_terrain",
    "flat_spec",
    "grid_spec_from_file",
    "irregular_spec",
    "make_backend",
    "read_log_dir",
    "random_sequence_specs",
    "rubble_heights",
    "sequence_spec",
    "stepfield_spec",
]


def make_backend(name: str, terrains, robot: RobotParams = RobotParams(), physics: PhysicsParams = PhysicsParams(), **kw):
    """A simulation backend by name: "native" (MuJoCo C, threads) or "mjx" (JAX, GPU/CPU).

    MJX is imported only when asked for, so CPU users never pay its start-up.
    """
    if name == "native":
        from emu_mjx.sim_native import NativeBackend

        return NativeBackend(terrains, robot, physics, **kw)
    if name == "mjx":
        from emu_mjx.sim_mjx import MjxBackend

        return MjxBackend(terrains, robot, physics, **kw)
    raise ValueError(f"backend: unknown backend {name!r}; expected 'native' or 'mjx'")
