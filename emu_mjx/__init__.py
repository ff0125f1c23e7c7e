"""emu_mjx: the simulated Emu robot and its world (terrain, physics backends, sensors)."""

from emu_mjx.height_files import grid_spec_from_file
from emu_mjx.robot import ACTION_NAMES, ATOMIC_ACTIONS, RobotParams
from emu_mjx.robot_logs import RobotLog, read_log_dir
from emu_mjx.scene import PhysicsParams
from emu_mjx.sensors import Frame, SensorParams
from emu_mjx.sim import Outcome, RestState, StepResult, TerrainBatch
from emu_mjx.stepfields import (
    flat_spec,
    irregular_spec,
    random_sequence_specs,
    rubble_heights,
    sequence_spec,
    stepfield_spec,
)
from emu_mjx.terrain import Terrain, build_terrain
from emu_mjx.terrain_specs import (
    TERRAIN_KINDS,
    Corridor,
    TerrainKind,
    TerrainSpec,
    draw_terrain_specs,
    register_terrain_kind,
    unregister_terrain_kind,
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
    "TERRAIN_KINDS",
    "Terrain",
    "TerrainBatch",
    "TerrainKind",
    "TerrainSpec",
    "build_terrain",
    "draw_terrain_specs",
    "flat_spec",
    "grid_spec_from_file",
    "irregular_spec",
    "make_backend",
    "read_log_dir",
    "random_sequence_specs",
    "register_terrain_kind",
    "rubble_heights",
    "sequence_spec",
    "stepfield_spec",
    "unregister_terrain_kind",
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
