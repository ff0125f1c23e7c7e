"""Cloned controllers in the evaluation harness: exactly the exported package, batched.

`ClonedController` loads a model file written by `cloning.deploy.export.export_controller` with
the exported package's own runtime (`emu_controller.runtime.Controller`, imported from that
package's folder by `load_runtime`), one stateful instance per episode, so what is
evaluated is what ships to the robot: the same world model, feature extractor, tree
evaluator (or network: `model_kind`) and Robot Stuck rule, with numpy alone. Beside the runtime, the evaluation-side
state (`ClonedState`) keeps each robot's last action without the rule (argmax P(a|s)),
which the harness records as `EpisodeResults.plain_actions`.

`make_sensor` gives the harness its sensing function: the simulated range imager,
attitude unit and position tracker (`emu_mjx.sensors.sense_numpy`, with noise drawn from
the episode's seed and step), on each terrain's height grid.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sys

import numpy as np

from cloning.core.stuck import override_settings
from cloning.deploy.export import import_package, verify_package_code
from emu_mjx.sensors import SENSOR_CELL

__all__ = ["ClonedController", "ClonedState", "make_sensor", "load_runtime"]


def load_runtime(package_dir: str):
    """The `emu_controller.runtime` module of the exported package in `package_dir`, run
    from that folder's own files.

    Its .py files are first checked against its export.json (`cloning.deploy.export.
    verify_package_code`): code that is not what the export shipped is refused before it
    runs. The package is imported under a name of its own, ``emu_controller_<digest>``, the
    digest of the folder's path and of its Python files: two packages in one process each
    run their own code (and `Controller.load()` finds each its own model file), and a
    folder loaded again unchanged gives the module imported before.
    """
    package_dir = os.path.abspath(package_dir)
    pkg = os.path.join(package_dir, "emu_controller")
    if not os.path.isfile(os.path.join(pkg, "model.json")):
        raise FileNotFoundError(f"package_dir: no emu_controller/model.json under {package_dir!r}")
    if not verify_package_code(package_dir):  # ValueError naming a file that is not the exported code
        print(f"[emu] {package_dir}: no export.json to check its code against; running it unverified",
              file=sys.stderr, flush=True)
    digest = hashlib.sha256(package_dir.encode())
    for fn in sorted(f for f in os.listdir(pkg) if f.endswith(".py")):
        with open(os.path.join(pkg, fn), "rb") as f:
            digest.update(fn.encode() + b"\0" + f.read())
    name = "emu_controller_" + digest.hexdigest()[:16]
    if name + ".runtime" not in sys.modules:
        import_package(pkg, name)
    return sys.modules[name + ".runtime"]


@dataclasses.dataclass(frozen=True)
class ClonedState:
    """The evaluation-side state of B robots.

    Attributes:
      controllers: B stateful runtime `Controller`s of the exported package, one per episode.
      plain: (B,) int32 the action each robot's last decision would have been without the
        Robot Stuck rule (the first maximum of the Decision's P(a|s)); -1 where the robot had
        no frame (or before the first `act`).
    """

    controllers: tuple
    plain: np.ndarray


@dataclasses.dataclass(frozen=True)
class ClonedController:
    """A learned controller from an exported package (see module docstring).

    Attributes:
      package_dir: folder written by `export_controller`.
      name: label in reports, e.g. "Autonomous / Planes and Deviations / Robot Stuck".
      stuck_override: (name, value) pairs of the Robot Stuck rule's settings to run the
        package with instead of its own, e.g. (("pf", 0.5),) or (("radius", 0.12),), for
        experiments on the rule (`cloning.core.stuck.override_settings`; names of
        `OVERRIDABLE`); () runs the package as it ships. Its files are not changed.
    """

    package_dir: str
    name: str
    needs_frames: bool = True
    stuck_override: tuple[tuple[str, float], ...] = ()

    def _model_file(self) -> str:
        return os.path.join(os.path.abspath(self.package_dir), "emu_controller", "model.json")

    @property
    def model_kind(self) -> str:
        """The kind of model the package holds: "tree" or "mlp" (its runtime's `model_kind`; a
        package exported before the network kind existed holds a tree)."""
        runtime = load_runtime(self.package_dir)
        return getattr(runtime, "model_kind", lambda payload: "tree")(runtime.load_model_file(self._model_file()))

    def reset(self, batch: int) -> ClonedState:
        runtime = load_runtime(self.package_dir)
        payload = runtime.load_model_file(self._model_file())
        payload = {**payload, "stuck": override_settings(payload["stuck"], self.stuck_override)}
        return ClonedState(tuple(runtime.Controller(payload) for _ in range(batch)), np.full(batch, -1, np.int32))

    def act(self, state: ClonedState, obs):
        """(actions (B,) int32, the new state): each robot's runtime decision for its frame;
        forward (1) for a robot without a frame."""
        actions = np.ones(len(state.controllers), np.int32)
        plain = np.full(len(state.controllers), -1, np.int32)
        for i, fr in enumerate(obs.frames):
            if fr is not None:
                d = state.controllers[i].act(fr, explain=False)
                actions[i], plain[i] = d.action, int(np.argmax(d.proba))  # as the runtime picks without the rule
        return actions, ClonedState(state.controllers, plain)

    def plain_actions(self, state: ClonedState) -> np.ndarray:
        """(B,) int32: the actions of the last `act` without the Robot Stuck rule (-1: no frame)."""
        return state.plain


def make_sensor(terrains, cell: float = SENSOR_CELL, seed: int = 0, params=None, rng=None):
    """A sensing function for `run_episodes`: (terrain_index (B,), qpos (B, 11), step,
    active (n,)) -> list of B frames (None where not active).

    Args:
      terrains: the `Terrain`s the backend was built from (same order).
      cell: height-grid cell the imager casts against (m); a terrain whose block width
        it does not divide is cast at its own cell (`emu_mjx.sensors.sensing_grid`).
      seed: noise seed; episode b's frame at step t draws from SeedSequence([seed, b, t]).
      params: `emu_mjx.sensors.SensorParams` (default: the paper-like defaults).
      rng: instead of `seed`, a function (episode b, step t) -> `numpy.random.Generator`
        of that frame's noise (DAgger draws the dataset replay's, `learn.dataset.frame_rng`).
    """
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import SensorParams, sense_numpy, sensing_grid

    params = params or SensorParams()
    grids = {}

    def grid(k: int):
        if k not in grids:
            t = terrains[k]
            h, origin, c = sensing_grid(t, cell)
            goal = np.array([t.corridor.y_min, t.corridor.y_max, 0.0])
            grids[k] = (h, origin, c, goal)
        return grids[k]

    def sense(terrain_index, qpos, step: int, active):
        frames = [None] * len(qpos)
        R = quat_to_matrix(np.asarray(qpos, np.float64)[:, 3:7], np)
        for b in active:
            h, origin, c, goal = grid(int(terrain_index[b]))
            g = (np.random.default_rng(np.random.SeedSequence([seed, int(b), int(step)])) if rng is None
                 else rng(int(b), int(step)))
            frames[b] = sense_numpy(g, h, c, origin, qpos[b, :3], R[b], goal, params)
        return frames

    return sense
