"""How the physics sees a terrain grid: block windows, merged boxes or a height field.

A `TerrainBatch` is a grid of cells (`block_width` a side). Three collider
representations hold it for the physics, chosen by the data (`choose_representation`,
docs/decisions.md "Fine terrain (issue 17)"):

* ``"blocks"``: every cell a box; each robot collider sees a (2k+1)^2 window of them
  (`emu_mjx.scene.window_positions`). Right for the generated 10 cm fields, quadratic
  in 1 / cell for fine grids.
* ``"boxes"``: runs of equal height merged into as few axis-aligned boxes as cover the
  grid exactly (`merge_boxes`: row runs stacked down while identical), so a stepfield
  drawn at 1 cm is again its posts. Each collider sees the `slots` boxes that come
  within its reach of the cell it is in (`box_table`, `box_windows`); boxes vary in size,
  so the window boxes carry per-run sizes as well as positions.
* ``"hfield"``: a MuJoCo height field through the cell centres (both MuJoCo and MJX
  collide it with spheres), for terrain that is not blocky (rubble, scans); under a grid
  finer than HFIELD_PHYSICS_CELL its cells are about that size (`hfield_stride`).

Everything here is numpy at build time except `box_windows`, written once for numpy and
jax.numpy (the native backend lays windows per chunk, MJX per step).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "REPRESENTATIONS",
    "BoxWindows",
    "HFIELD_PHYSICS_CELL",
    "HFieldLayout",
    "box_table",
    "box_windows",
    "build_box_windows",
    "choose_representation",
    "hfield_layout",
    "hfield_stride",
    "merge_boxes",
    "row_runs",
    "require_box_windows",
    "unpin_geom_frame",
]

REPRESENTATIONS = ("auto", "blocks", "boxes", "hfield")
# Auto: the most window boxes per collider a representation may need (the 10 cm block
# fields' native windows are 5 x 5 = 25).
MAX_WINDOW_BOXES = 25
MAX_BOX_PAIRS = 20_000_000  # (box, cell) candidates box_table may enumerate
MAX_RUNS = 200_000  # row runs beyond which a grid is not blocky (no merge tried)
HFIELD_MARGIN = 0.5  # m of flat height field around the grid (no floor pairs there)
HFIELD_BASE = 0.1  # m, the height field's base below z = 0
BOX_HALF_HEIGHT = 0.5  # m, as scene.BLOCK_HALF_HEIGHT: posts reach 1 m down
SUNK_Z = -1.0 - BOX_HALF_HEIGHT
HFIELD_PHYSICS_CELL = 0.02
"""m: the height field's cell under a finer grid when none is asked for (`hfield_stride`).

A 1 cm rest pose on rubble is not a reproducible reference: native MuJoCo against itself
with the field raised 0.1 mm keeps only half the teleports and a fifth of the actions
within 1 cm and 1 degree, while a 2 cm field under the 1 cm grid is as close to the 1 cm
field as that, gives the same outcome codes, is far less chaotic, throws dropped robots
a third as often and runs at twice the 1 cm field's rate (docs/decisions.md, Fine
terrain). Coarser grids keep their own cells.
"""


def merge_boxes(heights: np.ndarray) -> np.ndarray:
    """Cover a grid's raised cells exactly with axis-aligned boxes of one height each.

    Greedy: each row is cut into runs of equal height; a run continues the box of the
    row below when that box has the same columns and height, else it starts a box. A
    stepfield drawn at any resolution gives at most one box per run of equal posts.

    Args:
      heights: (ny, nx) cell top heights (m); cells <= 0 are floor and get no box.
    Returns:
      (R, 5) float64 boxes: row0, row1, col0, col1 (cells, half-open), top (m).
    """
    h = np.asarray(heights)
    ny, nx = h.shape
    out: list[list[float]] = []
    open_: dict = {}
    for i in range(ny):
        row = h[i]
        cuts = np.flatnonzero(row[1:] != row[:-1]) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [nx]])
        raised = row[starts] > 0
        nxt = {}
        for s, e, top in zip(starts[raised].tolist(), ends[raised].tolist(), row[starts[raised]].tolist()):
            key = (s, e, top)
            b = open_.get(key)
            if b is None:
                out.append([i, i + 1, s, e, top])
                b = len(out) - 1
            else:
                out[b][1] = i + 1
            nxt[key] = b
        open_ = nxt
    return np.array(out, np.float64).reshape(-1, 5)


def row_runs(heights: np.ndarray) -> int:
    """Number of row runs of equal height (an upper bound of `merge_boxes`' count)."""
    h = np.asarray(heights)
    return int(h.shape[0] + np.count_nonzero(h[:, 1:] != h[:, :-1]))


def box_table(boxes: np.ndarray, shape: tuple[int, int], cell: float, reach: float,
              max_slots: int | None = None) -> np.ndarray | None:
    """Which boxes a collider centred in each cell can reach.

    Args:
      boxes: (R, 5) from `merge_boxes` (cell units, top m).
      shape: (ny, nx) cells of the grid.
      cell: m, cell side. reach: m, the farthest a collider surface gets from its centre
        while the window stands (radius, plus travel for the native chunks).
    Returns:
      (ny, nx, S) int32 box indices, -1 padded, S the most any cell needs (>= 1): every
      box within `reach` of some point of the cell is listed. None when more than
      MAX_BOX_PAIRS (box, cell) candidates would be enumerated, or (with `max_slots`)
      when the cells average over 2 x max_slots candidates: the disc's share of a
      box's square neighbourhood is at least pi / 4, so S would exceed max_slots.
    """
    ny, nx = shape
    rr = reach / cell
    k = int(math.ceil(rr - 1e-9))
    r0, r1, c0, c1 = (boxes[:, n].astype(np.int64) for n in range(4))
    i_lo, i_hi = np.maximum(r0 - k, 0), np.minimum(r1 + k, ny)
    j_lo, j_hi = np.maximum(c0 - k, 0), np.minimum(c1 + k, nx)
    ni, nj = np.maximum(i_hi - i_lo, 0), np.maximum(j_hi - j_lo, 0)
    counts = ni * nj
    total = int(counts.sum())
    if total > MAX_BOX_PAIRS or (max_slots is not None and total > 2 * max_slots * ny * nx):
        return None
    box = np.repeat(np.arange(len(boxes)), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(len(box)) - first
    i = i_lo[box] + local // nj[box]
    j = j_lo[box] + local % nj[box]
    # gap between cell [i, i+1) x [j, j+1) and the box, in cells
    gi = np.maximum(np.maximum(r0[box] - (i + 1), i - r1[box]), 0)
    gj = np.maximum(np.maximum(c0[box] - (j + 1), j - c1[box]), 0)
    keep = gi * gi + gj * gj <= rr * rr + 1e-9
    box, flat = box[keep], (i * nx + j)[keep]
    order = np.argsort(flat, kind="stable")
    box, flat = box[order], flat[order]
    starts = np.searchsorted(flat, flat, side="left")
    rank = np.arange(len(flat)) - starts
    slots = max(1, int(rank.max()) + 1) if len(flat) else 1
    table = np.full((ny * nx, slots), -1, np.int32)
    table[flat, rank] = box
    return table.reshape(ny, nx, slots)


@dataclasses.dataclass(frozen=True, eq=False)
class BoxWindows:
    """Merged boxes of a terrain batch and their per-cell window tables.

    Attributes:
      geoms: (T, R + 1, 6) float64 box centre x, y, z and half sizes (m), world frame;
        row R (and every row past a terrain's own boxes) is a sunk filler box.
      table: (T, ny, nx, S) int32 indices into geoms (R = filler) of the boxes a collider
        centred in each cell can reach.
      slots: S, window boxes per collider.
      counts: (T,) boxes per terrain.
    """

    geoms: np.ndarray
    table: np.ndarray
    slots: int
    counts: np.ndarray


def build_box_windows(blocks: np.ndarray, origins: np.ndarray, cell: float, reach: float,
                      max_slots: int | None = None) -> BoxWindows | None:
    """`BoxWindows` of a stacked batch (blocks (T, ny, nx) m, origins (T, 2) m), or None
    when a terrain is too finely varied for boxes (too many runs or candidates, or more
    than `max_slots` window boxes per collider)."""
    T, ny, nx = blocks.shape
    per = []
    for t in range(T):
        if row_runs(blocks[t]) > MAX_RUNS:
            return None
        boxes = merge_boxes(blocks[t])
        table = box_table(boxes, (ny, nx), cell, reach, max_slots)
        if table is None or (max_slots is not None and table.shape[2] > max_slots):
            return None
        per.append((boxes, table))
    R = max(len(b) for b, _ in per)
    S = max(tb.shape[2] for _, tb in per)
    geoms = np.zeros((T, R + 1, 6))
    geoms[:, :, 2] = SUNK_Z
    geoms[:, :, 3:5] = cell / 2
    geoms[:, :, 5] = BOX_HALF_HEIGHT
    table = np.full((T, ny, nx, S), R, np.int32)
    for t, (boxes, tb) in enumerate(per):
        n = len(boxes)
        x0, y0 = origins[t]
        g = geoms[t, :n]
        g[:, 0] = x0 + (boxes[:, 2] + boxes[:, 3]) * cell / 2
        g[:, 1] = y0 + (boxes[:, 0] + boxes[:, 1]) * cell / 2
        g[:, 2] = boxes[:, 4] - BOX_HALF_HEIGHT
        g[:, 3] = (boxes[:, 3] - boxes[:, 2]) * cell / 2
        g[:, 4] = (boxes[:, 1] - boxes[:, 0]) * cell / 2
        table[t, :, :, : tb.shape[2]] = np.where(tb >= 0, tb, R)
    return BoxWindows(geoms, table, S, np.array([len(b) for b, _ in per]))


def box_windows(centres, geoms, table, origins, terrain_index, cell: float, xp=np):
    """Box centres and half sizes of every collider's window (numpy or jax.numpy).

    Args:
      centres: (B, n, 3) collider centres of B runs (m).
      geoms: (T, R + 1, 6) and table: (T, ny, nx, S), from `BoxWindows`.
      origins: (T, 2) world (x, y) of each grid's cell [0, 0] corner (m).
      terrain_index: (B,) which terrain each run is on (the tables are not copied).
    Returns:
      (pos, size): each (B, n * S, 3), collider by collider. A centre off the grid uses
      the nearest cell's window (a superset of what it can reach).
    """
    B, n = centres.shape[:2]
    ny, nx, S = table.shape[1:]
    k = terrain_index[:, None]
    o = origins[terrain_index]
    col = xp.clip(xp.floor((centres[..., 0] - o[:, None, 0]) / cell), 0, nx - 1).astype(xp.int32)
    row = xp.clip(xp.floor((centres[..., 1] - o[:, None, 1]) / cell), 0, ny - 1).astype(xp.int32)
    idx = table[k, row, col]  # (B, n, S)
    g = geoms[k[:, :, None], idx].reshape(B, n * S, 6)
    return g[..., :3], g[..., 3:]


@dataclasses.dataclass(frozen=True, eq=False)
class HFieldLayout:
    """A batch's grids as tiles of one MuJoCo height field, vertices at the cell centres.

    The T grids lie side by side along the field's y, each inside HFIELD_MARGIN m of flat
    field; a run on terrain k puts the field geom at ``pos[k]``, which brings tile k over
    its grid's world position. One field serves every run, so no run copies elevations.

    Attributes:
      nrow, ncol: vertices along y and x.
      size: (4,) MuJoCo hfield size: x and y half extents, top height, base (m).
      pos: (T, 3) world position of the field geom for a run on each terrain (m).
      data: (nrow * ncol,) float32 elevations in [0, 1] (x top height), row-major, rows
        along y.
    """

    nrow: int
    ncol: int
    size: tuple[float, float, float, float]
    pos: np.ndarray
    data: np.ndarray


def hfield_layout(blocks: np.ndarray, origins: np.ndarray, cell: float, stride: int = 1) -> HFieldLayout:
    """The `HFieldLayout` of a stacked batch (blocks (T, ny, nx) m, origins (T, 2) m).

    stride: grid cells per physics cell along each axis; the field's vertices sit at the
    centres of stride x stride blocks of cells, at their mean height (1: at every cell
    centre, the grid itself; a grid whose size is not a multiple repeats its last row and
    column). The flat margin stands in for the floor (colliders get no floor pairs): a
    robot more than HFIELD_MARGIN m off its grid would meet the neighbouring tile.
    """
    s = int(stride)
    if s < 1 or s != stride:
        raise ValueError(f"hfield_layout.stride: expected an integer >= 1, got {stride!r}")
    T, ny, nx = blocks.shape
    if s > 1:
        my, mx = -(-ny // s), -(-nx // s)
        padded = np.pad(blocks, ((0, 0), (0, my * s - ny), (0, mx * s - nx)), mode="edge")
        blocks = padded.reshape(T, my, s, mx, s).mean(axis=(2, 4))
        T, ny, nx = blocks.shape
    pcell = s * cell
    pad = int(math.ceil(HFIELD_MARGIN / pcell - 1e-9))
    tile = ny + 2 * pad
    nrow, ncol = T * tile, nx + 2 * pad
    top = max(float(blocks.max()), 1e-3)
    data = np.zeros((T, tile, ncol), np.float32)
    data[:, pad : pad + ny, pad : pad + nx] = blocks / top
    sx, sy = (ncol - 1) * pcell / 2, (nrow - 1) * pcell / 2
    pos = np.zeros((T, 3))
    pos[:, 0] = origins[:, 0] + pcell / 2 + sx - pad * pcell
    pos[:, 1] = origins[:, 1] + pcell / 2 + sy - (np.arange(T) * tile + pad) * pcell
    return HFieldLayout(nrow, ncol, (sx, sy, top, HFIELD_BASE), pos, data.reshape(-1))


def hfield_stride(cell: float, hfield_cell: float | None = None) -> int:
    """Grid cells per height-field cell (`hfield_layout`'s stride) for a grid of `cell` m.

    hfield_cell: m, the physics cell asked for, rounded to a whole number of grid cells
    (at least one): the grid's own `cell` gives its exact field. None ("auto", both
    backends' default): about HFIELD_PHYSICS_CELL, ``max(1, round(0.02 / cell))`` (2 under
    a 1 cm grid, 4 under 5 mm; 1 from about 1.35 cm up: those grids keep their cells).
    The sensors never see this: they cast against the user's grid (`emu_mjx.sensors`).
    """
    if hfield_cell is None:
        return max(1, int(round(HFIELD_PHYSICS_CELL / cell)))
    if not (hfield_cell > 0 and math.isfinite(hfield_cell)):
        raise ValueError(f"hfield_cell: expected a cell size > 0 m, got {hfield_cell!r}")
    return max(1, int(round(hfield_cell / cell)))


def unpin_geom_frame(model, name: str) -> None:
    """Let a world geom compiled at its body's frame follow later geom_pos writes: the
    compiler marks such a geom "same frame" and MuJoCo then ignores its geom_pos."""
    import mujoco

    model.geom_sameframe[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)] = 0


def choose_representation(blocks: np.ndarray, origins: np.ndarray, cell: float, radius: float,
                          override: str = "auto") -> str:
    """The collider representation of a batch (blocks (T, ny, nx) m, origins (T, 2) m).

    "auto" decides on the data alone, the same for both backends: "blocks" while a block
    window needs at most MAX_WINDOW_BOXES boxes per collider of the largest `radius` (m)
    (every grid of cells >= 3.75 cm: the generated 10 cm fields keep their exact physics),
    else "boxes" while the merged boxes need at most that many, else "hfield". Any other
    value of `override` is returned as it is.
    """
    if override not in REPRESENTATIONS:
        raise ValueError(f"representation: expected one of {REPRESENTATIONS}, got {override!r:.60}")
    if override != "auto":
        return override
    if (2 * math.ceil(radius / cell - 1e-9) + 1) ** 2 <= MAX_WINDOW_BOXES:
        return "blocks"
    if build_box_windows(blocks, origins, cell, radius, MAX_WINDOW_BOXES) is not None:
        return "boxes"
    return "hfield"


def require_box_windows(blocks: np.ndarray, origins: np.ndarray, cell: float, reach: float) -> BoxWindows:
    """`build_box_windows`, or a ValueError naming the representation when the grid is not blocky."""
    windows = build_box_windows(blocks, origins, cell, reach)
    if windows is None:
        raise ValueError(f"representation: 'boxes' needs a blocky grid; this one has over {MAX_RUNS} row runs of "
                         f"equal height or over {MAX_BOX_PAIRS} (box, cell) candidates; use 'hfield'")
    return windows
