"""Views for people: a PNG of one frame, and a rerun (.rrd) recording of a drive.

Both take plain arrays / the NamedTuples of emu_mjx.sensors and cloning.core.world_model;
matplotlib and rerun-sdk are imported inside the functions (neither is needed onboard).
Robot-relative pictures are drawn as in the paper's Fig. 2: forward is up, left is left.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cloning.core import features as F
from emu_mjx.files import atomic_target


def _forward_up(a):
    """(nx along x, ny along y) robot grid -> image rows = forward (top), cols = left..right."""
    return np.asarray(a)[::-1, ::-1]


def frame_png(path: str, frame, grid=None, bp=None, params: F.FeatureParams = F.FeatureParams(),
              title: str | None = None) -> str:
    """Write a PNG: false-colour range, reflectance, robot-relative height map, Block Patterns.

    frame: emu_mjx.sensors.Frame (single, not batched). grid: RobotGrid or None. bp: Block
    Patterns vector (484,) or None. Written to a temporary name, then renamed. Returns path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from emu_mjx.robot import RobotParams

    w = params.world
    length, width = RobotParams().footprint
    fig, ax = plt.subplots(1, 4, figsize=(16, 4.2), gridspec_kw={"width_ratios": [1.2, 1.2, 0.75, 0.75]})
    r = np.asarray(frame.range)
    im = ax[0].imshow(np.ma.masked_invalid(r), cmap="turbo")
    ax[0].set_title("range (m), white = no return")
    fig.colorbar(im, ax=ax[0], fraction=0.04)
    im = ax[1].imshow(np.asarray(frame.reflectance), cmap="gray", vmin=0, vmax=1)
    ax[1].set_title("reflectance")
    fig.colorbar(im, ax=ax[1], fraction=0.04)
    ext = (w.grid_y[1], w.grid_y[0], w.grid_x[0], w.grid_x[1])  # left is +y
    if grid is not None:
        im = ax[2].imshow(np.ma.masked_invalid(_forward_up(grid.height)), cmap="viridis", extent=ext,
                          vmin=-0.05, vmax=0.15)
        fig.colorbar(im, ax=ax[2], fraction=0.08)
    ax[2].set_title("height map (m, robot-relative)")
    if bp is not None:
        n_cells = len(F.block_patterns_spec(params)) - len(F.COMMON)
        f = params.factor(params.bp_cell)
        b = np.asarray(bp)[:n_cells].reshape(w.nx // f, w.ny // f)
        im = ax[3].imshow(np.ma.masked_invalid(_forward_up(b)), cmap="viridis", extent=ext, vmin=-0.05, vmax=0.15)
        fig.colorbar(im, ax=ax[3], fraction=0.08)
    ax[3].set_title("Block Patterns (m)")
    for a in ax[2:]:
        a.set_xlabel("y (m, left)")
        a.set_ylabel("x (m, forward)")
        a.add_patch(plt.Rectangle((-width / 2, -length / 2), width, length, fill=False, ec="r", lw=1))  # robot
    att = np.rad2deg(np.asarray(frame.attitude))
    pose = np.asarray(frame.pose)
    fig.suptitle(title or f"roll {att[0]:+.1f} deg  pitch {att[1]:+.1f} deg  pose x {pose[0]:+.2f} y {pose[1]:+.2f} m "
                 f"yaw {np.rad2deg(pose[2]):+.1f} deg")
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    return path


def _colour(a, vmin=-0.05, vmax=0.15):
    """Height image -> RGB uint8 (viridis), NaN black."""
    import matplotlib

    cm = matplotlib.colormaps["viridis"]
    a = np.asarray(a, np.float64)
    rgb = cm(np.clip((np.nan_to_num(a, nan=vmin) - vmin) / (vmax - vmin), 0, 1))[..., :3]
    rgb[np.isnan(a)] = 0
    return (rgb * 255).astype(np.uint8)


def terrain_boxes(heights, cell: float, origin, max_boxes: int = 20000):
    """The raised cells of a height grid as boxes standing on the floor, for rerun.

    heights: (ny, nx) block heights (m), row i at y = origin[1] + (i + 0.5) * cell.
    cell: grid cell (m). origin: (x, y) of the grid's corner (m). The grid is max-pooled
    by the smallest integer factor that leaves at most ``max_boxes`` cells.
    Returns centres (M, 3), half sizes (M, 3) (m) and heights (M,) of the raised cells.
    """
    h = np.asarray(heights, np.float32)
    f = 1
    while (h.shape[0] // f) * (h.shape[1] // f) > max_boxes:
        f += 1
    hh = h[: h.shape[0] // f * f, : h.shape[1] // f * f].reshape(h.shape[0] // f, f, h.shape[1] // f, f).max((1, 3))
    i, j = np.nonzero(hh > 0)
    c = float(cell) * f
    centres = np.stack([origin[0] + (j + 0.5) * c, origin[1] + (i + 0.5) * c, hh[i, j] / 2], -1)
    half = np.stack([np.full(len(i), c / 2), np.full(len(i), c / 2), hh[i, j] / 2], -1)
    return centres, half, hh[i, j]


def chassis_half_sizes(robot=None) -> list[float]:
    """Half sizes (m) of the box that stands for the robot in recordings: its footprint
    (`RobotParams.footprint`, wheels included) and its chassis height."""
    from emu_mjx.robot import RobotParams

    robot = RobotParams() if robot is None else robot
    length, width = robot.footprint
    return [length / 2, width / 2, robot.chassis_size[2] / 2]


def drive_blueprint(sensors: bool = True, plots: Sequence[str] = ("features",)):
    """The rerun blueprint (viewer layout) of a drive: the 3-D world left; right, the range
    and reflectance images, the world model's height map and the Block Patterns image
    (``sensors``), then time series of the entities under each of ``plots`` and the text log."""
    import rerun.blueprint as rrb

    right = []
    if sensors:
        right.append(rrb.Grid(rrb.Spatial2DView(origin="sensors/range", name="range (m)"),
                              rrb.Spatial2DView(origin="sensors/reflectance", name="reflectance"),
                              rrb.Spatial2DView(origin="world_model/height_map", name="height map (forward up)"),
                              rrb.Spatial2DView(origin="features/block_patterns", name="Block Patterns")))
    right += [rrb.TimeSeriesView(origin=p, name=p) for p in plots]
    right.append(rrb.TextLogView(origin="log", name="actions"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="world", name="world"), rrb.Vertical(*right),
                                        column_shares=[3, 2]), collapse_panels=True)


def record_drive(path: str, frames, true_poses=None, terrain=None, grids=None, bps=None, pds=None,
                 params: F.FeatureParams = F.FeatureParams(), max_boxes: int = 20000) -> str:
    """Write a rerun recording (.rrd) of a drive on one timeline ``step``, with its
    blueprint (`drive_blueprint`).

    frames: sequence of single Frames. true_poses: sequence of (p (3,), R (3, 3)) or None
    (then the measured pose at z = base height is drawn). terrain: (heights, cell, origin)
    or None (drawn as boxes, downsampled to at most ``max_boxes``). grids, bps, pds:
    sequences aligned with frames, or None. Returns path.
    """
    import rerun as rr

    with atomic_target(path) as tmp:
        rec = rr.RecordingStream("emu_drive")
        rec.save(tmp, default_blueprint=drive_blueprint(sensors=True, plots=("features", "attitude")))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if terrain is not None:
            centres, half, hts = terrain_boxes(*terrain, max_boxes=max_boxes)
            rec.log("world/terrain", rr.Boxes3D(centers=centres, half_sizes=half, colors=_colour(hts, 0, 0.2)),
                    static=True)
        track = []
        for k, fr in enumerate(frames):
            rec.set_time("step", sequence=k)
            if true_poses is not None:
                p, R = (np.asarray(a, np.float64) for a in true_poses[k])
            else:
                pose = np.asarray(fr.pose, np.float64)
                p, R = np.array([pose[0], pose[1], params.world.base_height]), yaw_matrix(pose[2])
            track.append(p)
            log_robot(rec, p, R, track)
            log_sensors(rec, fr)
            log_features(rec, None if grids is None else grids[k], None if bps is None else bps[k],
                          None if pds is None else pds[k], params)
        rec.flush()
        rec.disconnect()
    return path


def yaw_matrix(yaw: float) -> np.ndarray:
    """(3, 3) rotation about z by ``yaw`` rad (no roll, no pitch)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def log_robot(rec, p, R, track) -> None:
    """Log the robot's chassis at position p (3,) m with body-to-world rotation R (3, 3),
    its track so far (list of (3,) positions, p included) and its attitude: roll and
    pitch (deg) under ``attitude/``."""
    import rerun as rr

    from emu_mjx.sensors import matrix_to_rpy

    rec.log("world/robot", rr.Transform3D(translation=np.asarray(p, np.float64), mat3x3=np.asarray(R, np.float64)))
    rec.log("world/robot/chassis", rr.Boxes3D(half_sizes=chassis_half_sizes(), colors=[200, 60, 40]))
    rec.log("world/track", rr.LineStrips3D([np.asarray(track)], colors=[[255, 200, 0]]))
    roll, pitch, _ = np.rad2deg(matrix_to_rpy(np.asarray(R, np.float64)))
    rec.log("attitude/roll_deg", rr.Scalars(float(roll)))
    rec.log("attitude/pitch_deg", rr.Scalars(float(pitch)))


def log_sensors(rec, fr) -> None:
    """Log one sensor frame: the range image (m, 0 = no return), the reflectance image and
    the common features (measured roll, pitch, ...) under ``features/``."""
    import rerun as rr

    r = np.asarray(fr.range, np.float32)
    rec.log("sensors/range", rr.DepthImage(np.nan_to_num(r, nan=0.0), meter=1.0))
    rec.log("sensors/reflectance", rr.Image((np.clip(np.asarray(fr.reflectance), 0, 1) * 255).astype(np.uint8)))
    for (n, _, _), v in zip(F.COMMON, np.asarray(F.common_features(fr))):
        rec.log(f"features/{n}", rr.Scalars(float(v)))


def log_features(rec, grid, bp, pd, params: F.FeatureParams) -> None:
    """Log the world model's height map and both feature sets of one step (each may be None)."""
    import rerun as rr

    if grid is not None:
        rec.log("world_model/height_map", rr.Image(_colour(_forward_up(grid.height))))
    if bp is not None:
        n_cells = len(F.block_patterns_spec(params)) - len(F.COMMON)
        fct = params.factor(params.bp_cell)
        b = np.asarray(bp)[:n_cells].reshape(params.world.nx // fct, params.world.ny // fct)
        rec.log("features/block_patterns", rr.Image(_colour(_forward_up(b))))
    if pd is not None:
        spec = F.planes_deviations_spec(params)
        pdv = np.asarray(pd)
        for q in params.regions:
            v = pdv[spec.index(f"{q.name}_height")]
            if np.isfinite(v):
                rec.log(f"features/pd_height/{q.name}", rr.Scalars(float(v)))
