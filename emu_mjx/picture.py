"""Pictures of a terrain: a top-down map of the stepfield blocks and an elevation strip.

``draw_terrain`` writes a PNG with matplotlib's Agg renderer (no display, no pyplot
global state): block heights in cm, the navigation corridor, the start line and an
optional goal line, the robot footprint and a trajectory of poses; below it the
terrain profile along the corridor centreline.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Rectangle

from emu_mjx.files import atomic_target
from emu_mjx.robot import RobotParams
from emu_mjx.terrain import Terrain


def robot_footprint(pose: Any, size: tuple[float, float] | None = None) -> np.ndarray:
    """Corners of the robot's footprint rectangle.

    Args:
        pose: (x m, y m, yaw rad) of the robot centre; yaw 0 faces +x.
        size: (length along the heading, width) in m; None: `RobotParams().footprint`.
    Returns:
        (4, 2) world (x, y) corners, counter-clockwise from rear right.
    """
    x, y, yaw = (float(v) for v in pose)
    size = RobotParams().footprint if size is None else size
    hl, hw = size[0] / 2.0, size[1] / 2.0
    local = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([x, y])


def _pose_array(v: Any, name: str, *, single: bool) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"draw_terrain.{name}: expected numbers, got {e}")
    want = (3,) if single else None
    if single and a.shape != want:
        raise ValueError(f"draw_terrain.{name}: expected shape (3,) = (x, y, yaw), got {a.shape}")
    if not single and (a.ndim != 2 or a.shape[1] != 3):
        raise ValueError(f"draw_terrain.{name}: expected shape (N, 3) = (x, y, yaw), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"draw_terrain.{name}: expected finite values")
    return a


def draw_terrain(
    terrain: Terrain,
    path: str | os.PathLike,
    *,
    poses: Any = None,
    robot_pose: Any = None,
    robot_size: tuple[float, float] | None = None,
    title: str | None = None,
    goal_x: float | None = None,
) -> str:
    """Write a PNG picture of a terrain (top-down map plus centreline elevation strip).

    Args:
        terrain: the built terrain.
        path: where to write the PNG (written to a temporary name, then renamed).
        poses: optional (N, 3) trajectory of (x m, y m, yaw rad), drawn as a line with
            markers (start marker green, end marker red).
        robot_pose: optional (3,) pose (x, y, yaw) at which to draw the robot footprint.
        robot_size: (length, width) of the footprint in m; None: `RobotParams().footprint`.
        title: optional figure title.
        goal_x: optional world x of a goal line.
    Returns:
        the path written, as a string.
    """
    path = os.fspath(path)
    traj = None if poses is None else _pose_array(poses, "poses", single=False)
    robot = None if robot_pose is None else _pose_array(robot_pose, "robot_pose", single=True)
    robot_size = RobotParams().footprint if robot_size is None else robot_size
    view = _view(terrain, traj, robot, robot_size, goal_x)
    fig, top, side, cax = _figure(view, title)
    vmax = _draw_map(fig, top, cax, terrain, view, traj, robot, robot_size, goal_x, title)
    _draw_strip(side, terrain, view, robot, goal_x, vmax)
    with atomic_target(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _view(terrain: Terrain, traj, robot, robot_size, goal_x) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) m shown: the grid, the corridor and everything drawn on them, with
    a margin of flat ground."""
    x_min, x_max, y_min, y_max = terrain.extent
    cor = terrain.corridor
    xs = [x_min, x_max, cor.x_start, cor.x_end]
    ys = [y_min, y_max, cor.y_min, cor.y_max]
    if traj is not None and len(traj):
        xs += [traj[:, 0].min(), traj[:, 0].max()]
        ys += [traj[:, 1].min(), traj[:, 1].max()]
    if robot is not None:
        fp = robot_footprint(robot, robot_size)
        xs += list(fp[:, 0])
        ys += list(fp[:, 1])
    if goal_x is not None:
        xs.append(float(goal_x))
    return (min(xs) - 0.15, max(xs) + 0.15, min(ys) - 0.15, max(ys) + 0.15)


def _figure(view, title):
    """The figure and its axes (map, elevation strip, colour bar) in a fixed layout in
    inches: the map keeps an equal aspect and the strip below spans the same x range."""
    fig_w, left, right = 12.0, 0.8, 1.2
    ax_w = fig_w - left - right
    map_h = ax_w * (view[3] - view[2]) / (view[1] - view[0])
    title_h, gap_h, side_h, bottom = (0.45 if title else 0.15), 0.75, 1.3, 0.55
    fig_h = title_h + map_h + gap_h + side_h + bottom
    fig = Figure(figsize=(fig_w, fig_h), dpi=110)

    def _axes_rect(y_in: float, h_in: float, x_in: float = left, w_in: float = ax_w) -> list[float]:
        return [x_in / fig_w, y_in / fig_h, w_in / fig_w, h_in / fig_h]

    side = fig.add_axes(_axes_rect(bottom, side_h))
    top = fig.add_axes(_axes_rect(bottom + side_h + gap_h, map_h))
    cax = fig.add_axes(_axes_rect(bottom + side_h + gap_h, map_h, left + ax_w + 0.15, 0.15))
    return fig, top, side, cax


def _draw_map(fig, top, cax, terrain: Terrain, view, traj, robot, robot_size, goal_x, title) -> float:
    """The top-down map: block heights, fields, corridor, lines, trajectory and robot.
    Returns the colour scale's top (cm)."""
    x_min, x_max, y_min, y_max = terrain.extent
    cor = terrain.corridor
    heights_cm = terrain.blocks * 100.0
    vmax = max(float(heights_cm.max()), 1.0)
    im = top.imshow(
        heights_cm, origin="lower", extent=(x_min, x_max, y_min, y_max),
        cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest",
    )
    fig.colorbar(im, cax=cax, label="block height (cm)")
    for x0, x1 in terrain.fields_x:
        top.add_patch(Rectangle((x0, y_min), x1 - x0, y_max - y_min, fill=False,
                                edgecolor="0.85", linewidth=0.8, linestyle=":"))
    top.add_patch(Rectangle((cor.x_start, cor.y_min), cor.x_end - cor.x_start,
                            cor.y_max - cor.y_min, fill=False, edgecolor="orange",
                            linewidth=2.0, label="corridor"))
    top.axvline(cor.x_start, color="limegreen", linewidth=2.0, label="start line")
    top.axvline(cor.x_end, color="orange", linewidth=1.0, linestyle="--", label="far end")
    if goal_x is not None:
        top.axvline(float(goal_x), color="red", linewidth=2.0, label="goal line")
    if traj is not None and len(traj):
        top.plot(traj[:, 0], traj[:, 1], "-o", color="white", markeredgecolor="black",
                 markersize=3.5, linewidth=1.5, label="trajectory")
        top.plot(traj[0, 0], traj[0, 1], "o", color="limegreen", markeredgecolor="black", markersize=6)
        top.plot(traj[-1, 0], traj[-1, 1], "o", color="red", markeredgecolor="black", markersize=6)
    if robot is not None:
        top.add_patch(Polygon(robot_footprint(robot, robot_size), closed=True,
                              facecolor=(1, 0.2, 0.2, 0.35), edgecolor="red", linewidth=1.8,
                              label="robot"))
        hl = robot_size[0] / 2.0
        top.annotate("", xy=(robot[0] + hl * np.cos(robot[2]), robot[1] + hl * np.sin(robot[2])),
                     xytext=(robot[0], robot[1]),
                     arrowprops=dict(arrowstyle="->", color="red", linewidth=1.8))
    top.set_xlim(view[0], view[1])
    top.set_ylim(view[2], view[3])
    top.set_aspect("equal")
    top.set_ylabel("y (m)")
    top.legend(loc="upper left", bbox_to_anchor=(0.0, -0.12), ncol=7, fontsize=8, frameon=False)
    if title:
        top.set_title(title)
    return vmax


def _draw_strip(side, terrain: Terrain, view, robot, goal_x, vmax: float) -> None:
    """Elevation strip along the corridor centreline (and the highest block across it)."""
    cor = terrain.corridor
    yc = 0.5 * (cor.y_min + cor.y_max)
    sx = np.linspace(view[0], view[1], 2000)
    centre = terrain.height_at(sx, yc) * 100.0
    across = np.linspace(cor.y_min, cor.y_max, 41)
    highest = terrain.height_at(sx[:, None], across[None, :]).max(axis=1) * 100.0
    side.fill_between(sx, 0.0, centre, step=None, color="tab:brown", alpha=0.6,
                      label=f"centreline y = {yc:.2f} m")
    side.plot(sx, highest, color="0.4", linewidth=0.8, label="highest across corridor")
    side.axvline(cor.x_start, color="limegreen", linewidth=2.0)
    if goal_x is not None:
        side.axvline(float(goal_x), color="red", linewidth=2.0)
    if robot is not None:
        side.axvline(robot[0], color="red", linewidth=1.0, linestyle="--")
    side.set_xlim(view[0], view[1])
    side.set_ylim(0.0, vmax * 1.25 + 0.5)
    side.set_xlabel("x (m), direction of travel")
    side.set_ylabel("height (cm)")
    side.legend(loc="upper right", fontsize=8, frameon=False)
