"""The report's rerun recordings: a few episodes per controller (`pick_recordings`), each
simulated again from its recorded actions with the evaluation's keys (`resimulate`) and
written as an .rrd with its viewer layout (`record_episode`), and the report's section on
them (`recordings_markdown`). `log_terrain` is shared with `emu view`
(`cloning.app.view_commands`). rerun-sdk is imported inside the functions that use it.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from cloning.core import world_model as W
from cloning.evaluate.charts import pyplot
from cloning.evaluate.harness import FAILURES, SUCCESS, EpisodeConfig, EpisodeResults, episode_keys
from cloning.evaluate.views import drive_blueprint, log_features, log_robot, log_sensors, terrain_boxes, yaw_matrix
from emu_mjx.files import atomic_target
from emu_mjx.sensors import SENSOR_CELL

__all__ = [
    "Replay",
    "Recording",
    "pick_recordings",
    "Resimulated",
    "resimulate",
    "record_episode",
    "log_terrain",
    "rerun_version",
    "recordings_markdown",
]


@dataclasses.dataclass(frozen=True)
class Replay:
    """How a recorded episode is simulated again for its recording: the evaluation's
    episode index (its physics and sensor-noise keys), settings and, for a cloned
    controller, its package (whose world model and features are logged).

    Attributes:
      episode: the episode's index in its evaluation batch (`run_episodes` draws episode
        i's keys from i).
      config: the evaluation's `EpisodeConfig` (its seed makes the keys).
      sensor_cell: height-grid cell the range imager casts against (m), as evaluated.
      sensor_seed: seed of the sensor noise (`cloning.evaluate.cloned.make_sensor`).
      package_dir: the exported package of a cloned controller, or None (a controller
        that sees no frames: attitude only).
    """

    episode: int
    config: EpisodeConfig
    sensor_cell: float
    sensor_seed: int
    package_dir: str | None = None


@dataclasses.dataclass(frozen=True)
class Recording:
    """One episode to record.

    Attributes:
      name: file stem and title ("Default MDP, terrain 3").
      terrain: an `emu_mjx.terrain.Terrain` (or any object with blocks (ny, nx) m,
        block_width m, origin (x, y) m).
      poses: (T + 1, 3) x, y (m), yaw (rad) per control cycle (NaN rows after the end).
      actions: (T,) int atomic actions (-1 after the end), or None.
      outcome: the episode's outcome string.
      replay: how to simulate the episode again (`resimulate`) for the robot's full
        attitude and the controller's sensor views, or None (the tracked x, y, yaw only).
    """

    name: str
    terrain: object
    poses: np.ndarray
    actions: np.ndarray | None = None
    outcome: str = ""
    replay: Replay | None = None


def pick_recordings(results: Mapping[str, EpisodeResults], terrains: Sequence,
                    terrain_index: Sequence[int] | Mapping[str, Sequence[int]], per_controller: int = 2, *,
                    episodes: EpisodeConfig | None = None, sensor_cell: float = SENSOR_CELL, sensor_seed: int | None = None,
                    packages: Mapping[str, str] | None = None) -> list[Recording]:
    """A few episodes per controller: its first success, then its first failure of each
    kind, up to ``per_controller`` (with 2: one success and one failure where both exist).

    terrains[terrain_index[i]] is episode i's terrain; terrain_index may be one sequence
    for every controller or a mapping controller name -> its sequence (e.g. the A* oracle
    on the first terrains only). A controller whose number of episodes differs from its
    terrain_index (e.g. the Human Expert, on terrains of its own) is skipped.
    With ``episodes`` (the evaluation's `EpisodeConfig`) each recording carries a `Replay`
    (sensor noise seed ``sensor_seed``, default the episodes' seed; cell ``sensor_cell``
    m; ``packages``: controller name -> its exported package, for the sensor views)."""
    out = []
    for name, r in results.items():
        k = np.asarray(terrain_index.get(name, ()) if isinstance(terrain_index, Mapping) else terrain_index, np.int64)
        if r.n != len(k) or r.n == 0:
            continue
        oc = np.asarray(r.outcome)
        chosen = []
        for kind in (SUCCESS, *FAILURES):
            hit = np.flatnonzero(oc == kind)
            if len(hit) and len(chosen) < per_controller:
                chosen.append(int(hit[0]))
        for i in chosen:
            replay = None if episodes is None else Replay(
                i, episodes, sensor_cell, episodes.seed if sensor_seed is None else sensor_seed,
                (packages or {}).get(name))
            out.append(Recording(f"{name}, episode {i} (terrain {int(k[i])}, {oc[i]})", terrains[int(k[i])],
                                 np.asarray(r.poses[i]), np.asarray(r.actions[i]), str(oc[i]), replay))
    return out


class Resimulated(NamedTuple):
    """A recorded episode simulated again (`resimulate`).

    qpos: (S + 1, 11) the rest state before each cycle and after the last (free joint:
      position m, quaternion w, x, y, z; then the wheels). frames: S sensor frames, or
      None without a package. grids: S `RobotGrid`s of the package's world model, or None.
      features: S (d,) feature vectors of the package's extractor, or None. extractor:
      its name, or None. feature_params: the package's `FeatureParams`, or None.
      decisions: (S,) the package's actions on those frames (-1 without a package).
      deviation: the largest distance (m) of the simulated track from the recorded one.
    """

    qpos: np.ndarray
    frames: list | None
    grids: list | None
    features: list | None
    extractor: str | None
    feature_params: object
    decisions: np.ndarray
    deviation: float


def resimulate(rec: Recording) -> Resimulated:
    """Simulate `rec` again on the native backend: its recorded actions from its start,
    with the physics keys of the evaluation (`Replay.episode` and the episodes' seed, as
    `run_episodes` draws them) and, for a cloned controller, the sensor frames
    (`make_sensor`, same noise) fed to a fresh runtime of its package, which decides on
    each (its decisions are compared with the recorded actions, not used). On the native
    backend the track is the recorded one; an MJX evaluation's differs (another physics
    and sensor noise), by `Resimulated.deviation`."""
    from cloning.evaluate.cloned import ClonedController, make_sensor
    from emu_mjx import make_backend
    from emu_mjx.sim import RestState, poses_from_qpos

    rp = rec.replay
    if rp is None or rec.actions is None:
        raise ValueError(f"Recording {rec.name!r}: resimulate needs its replay settings and actions")
    i, seed = int(rp.episode), int(rp.config.seed)
    actions = np.asarray(rec.actions)
    steps = int(np.argmax(actions < 0)) if (actions < 0).any() else len(actions)
    backend = make_backend("native", [rec.terrain])
    one = np.zeros(1, np.int64)
    state = backend.teleport(one, backend.terrains.starts[:1], episode_keys(seed, 10**6, [i])).state
    qpos = [np.asarray(state.qpos[0])]
    runtime = ClonedController(rp.package_dir, rec.name).reset(1).controllers[0] if rp.package_dir else None
    sense = make_sensor([rec.terrain], cell=rp.sensor_cell, seed=rp.sensor_seed) if runtime else None
    frames, grids, feats, decisions = [], [], [], np.full(steps, -1, np.int32)
    for t in range(steps):
        if runtime is not None:
            # the harness's sensing function, asked for episode i's frame (its noise is keyed by i)
            fr = sense(np.zeros(i + 1, np.int64), np.tile(qpos[-1], (i + 1, 1)), t, [i])[i]
            d = runtime.act(fr, explain=False)
            frames.append(fr)
            grids.append(W.robot_grid(runtime.world, runtime.feature_params.world, np))
            feats.append(np.asarray(d.features))
            decisions[t] = d.action
        res = backend.run_actions(one, RestState(state.qpos, state.qvel), actions[t:t + 1], episode_keys(seed, t, [i]),
                                  goal_x=backend.terrains.x_end[:1])
        state = res.state
        qpos.append(np.asarray(state.qpos[0]))
    qpos = np.stack(qpos)
    recorded = np.asarray(rec.poses, np.float64)[: steps + 1, :2]
    dev = float(np.nanmax(np.hypot(*(poses_from_qpos(qpos)[0][:, :2] - recorded).T))) if steps else 0.0
    return Resimulated(qpos, frames if runtime else None, grids if runtime else None, feats if runtime else None,
                       runtime.extractor if runtime else None, runtime.feature_params if runtime else None,
                       decisions, dev)


def _replay_note(rec: Recording, sim: Resimulated | None) -> str:
    """The recording's text on where its attitude and sensor views come from."""
    if sim is None:
        return ("attitude: not recorded (the robot is drawn at its tracked x, y, yaw on the block under its "
                "centre; no roll, no pitch)")
    note = (f"attitude: the episode simulated again from its recorded actions on the native backend with the "
            f"evaluation's keys; its track is within {100 * sim.deviation:.1f} cm of the recorded one")
    if sim.frames is not None:
        taken = np.asarray(rec.actions)[: len(sim.decisions)]
        agree = int(np.sum(sim.decisions == taken))
        note += (f".\nsensor views: the frames of that simulation, fused by the exported package's own runtime "
                 f"({sim.extractor}); its decisions on them agree with the recorded actions in {agree} of "
                 f"{len(taken)} cycles")
    return note + "."


def record_episode(path: str, rec: Recording, base_height: float = 0.10) -> str:
    """Write one episode as a rerun recording (.rrd) with its blueprint
    (`views.drive_blueprint`): the terrain as boxes, the floor and corridor, and per
    control cycle (timeline ``step``) the robot's chassis, its track so far, roll and
    pitch, the action taken and the outcome at the end. With `Recording.replay` the
    episode is simulated again (`resimulate`): the chassis has its full attitude (the
    simulator's rest state), and a cloned controller's range and reflectance images, world
    model height map and features are logged; the recorded track is drawn beside. Without,
    the chassis stands at its tracked pose (x, y, yaw; z = the block top under its centre
    + base_height m, no roll or pitch)."""
    import rerun as rr

    from emu_mjx.robot import ACTION_NAMES
    from emu_mjx.scene import quat_to_matrix

    poses = np.asarray(rec.poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"Recording.poses: expected shape (T + 1, 3), got {poses.shape}")
    valid = np.all(np.isfinite(poses), axis=1)
    poses = poses[: int(np.flatnonzero(valid)[-1]) + 1] if valid.any() else poses[:0]
    sim = resimulate(rec) if rec.replay is not None and rec.actions is not None else None
    views = sim is not None and sim.frames is not None

    def write(tmp):
        stream = rr.RecordingStream("emu_episode")
        stream.save(tmp, default_blueprint=drive_blueprint(sensors=views, plots=("attitude", "plots")
                                                           + (("features",) if views else ())))
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log_terrain(stream, rec.terrain)
        stream.log("episode", rr.TextDocument(f"{rec.name}\noutcome: {rec.outcome}\n{_replay_note(rec, sim)}"),
                   static=True)
        track, recorded = [], []
        for t, p in enumerate(poses):
            stream.set_time("step", sequence=t)
            ground = float(np.asarray(rec.terrain.height_at(p[0], p[1]))) if hasattr(rec.terrain, "height_at") else 0.0
            if sim is not None and t < len(sim.qpos):
                xyz, R = sim.qpos[t, :3], quat_to_matrix(sim.qpos[t, 3:7], np)
                recorded.append([p[0], p[1], ground + base_height])
                stream.log("world/recorded_track", rr.LineStrips3D([np.asarray(recorded)], colors=[[120, 200, 255]]))
            else:
                xyz, R = np.array([p[0], p[1], ground + base_height]), yaw_matrix(p[2])
            track.append(xyz)
            log_robot(stream, xyz, R, track)
            stream.log("plots/x", rr.Scalars(float(p[0])))
            if views and t < len(sim.frames):
                log_sensors(stream, sim.frames[t])
                f = sim.features[t]
                log_features(stream, sim.grids[t], f if sim.extractor == "block_patterns" else None,
                              f if sim.extractor == "planes_deviations" else None, sim.feature_params)
            if rec.actions is not None and t < len(rec.actions) and rec.actions[t] >= 0:
                stream.log("log", rr.TextLog(f"step {t}: {ACTION_NAMES[int(rec.actions[t])]}"))
        if len(poses):
            stream.log("log", rr.TextLog(f"end: {rec.outcome}"))
        stream.flush()
        stream.disconnect()

    with atomic_target(path) as tmp:
        write(tmp)
    return path


def log_terrain(stream, terrain, static: bool = True) -> None:
    """Log `terrain` (an `emu_mjx.terrain.Terrain`, or any object with blocks (ny, nx) m,
    block_width m, origin (x, y) m and optionally corridor) into the rerun `stream`: its
    raised blocks as boxes coloured by height (``world/terrain``) and the corridor's
    edges and goal line (``world/corridor``). static: for the whole recording; False: at
    the stream's current time, replacing the terrain logged before (a recording of
    several episodes, `emu view`)."""
    import rerun as rr

    centres, half, hts = terrain_boxes(terrain.blocks, terrain.block_width, terrain.origin)
    if len(hts):
        cm = pyplot().get_cmap("viridis")
        col = (np.asarray(cm(np.clip(hts / 0.2, 0, 1)))[:, :3] * 255).astype(np.uint8)
        stream.log("world/terrain", rr.Boxes3D(centers=centres, half_sizes=half, colors=col), static=static)
    corr = getattr(terrain, "corridor", None)
    if corr is not None:
        x0, x1 = 0.0, float(np.asarray(terrain.blocks).shape[1] * terrain.block_width)
        lines = [[[x0, corr.y_min, 0.0], [x1, corr.y_min, 0.0]], [[x0, corr.y_max, 0.0], [x1, corr.y_max, 0.0]],
                 [[corr.x_end, corr.y_min, 0.0], [corr.x_end, corr.y_max, 0.0]]]
        stream.log("world/corridor", rr.LineStrips3D(lines, colors=[[240, 240, 240]]), static=static)


def rerun_version() -> str | None:
    """The installed rerun-sdk's version, or None when it is absent."""
    try:
        import rerun
    except ImportError:
        return None
    return str(rerun.__version__)


def recordings_markdown(paths: Sequence[str], out_dir: str, version: str | None, wanted: int) -> list[str]:
    """The report's section on its rerun recordings: how to open them, what they hold;
    or, without rerun-sdk (``version`` None), that ``wanted`` recordings were skipped."""
    if not wanted:
        return []
    if version is None:
        return ["", "## Recordings", "", f"None written: rerun-sdk is not installed ({wanted} episodes chosen). "
                "Install it with emu's vis extra (`pip install 'emu-stepfield[vis]'`; `./emu` in a checkout has it) "
                "and run the same `emu pipeline` command "
                "again: its finished stages are reused and the report is written with them."]
    out = ["", "## Recordings", "",
           f"Rerun recordings (rerun-sdk {version}), one success and one failure per controller where both "
           "exist. Open one with the viewer of the same version: `rerun recordings/<file>.rrd` (the `rerun` "
           "command comes with `pip install rerun-sdk`). Each has its layout: the 3-D terrain, corridor and "
           "robot, its track, roll and pitch; for a cloned controller also the range and reflectance images, "
           "the fused height map and its features, simulated again from the recorded actions with the "
           "evaluation's keys (the episode's text says how closely the track and the decisions agree).", ""]
    return out + [f"- `rerun {os.path.relpath(p, out_dir)}`" for p in paths]
