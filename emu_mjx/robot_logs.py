"""Robot logs: what a (real or proxy) Emu records per atomic action, for system identification.

One row per atomic action: the terrain it drove on, the measured rest pose and attitude
before and after, the action, and optionally intermediate poses with their times. A log
is a Parquet file (pyarrow), format ``emu-robot-log`` version 1 (`LOG_VERSION`); the
schema's metadata holds ``emu.robot_log.format``, ``emu.robot_log.version``,
``emu.robot_log.source`` (who produced it: ``"robot"`` for a real robot, or the proxy's
label `emu_mjx.reality.PROXY_LABEL`), ``emu.robot_log.terrains`` (a JSON list of
`TerrainSpec` dicts; a row's ``terrain_id`` indexes it; a height grid travels as a
``"grid"`` spec) and ``emu.robot_log.extra`` (free JSON).

Columns (one row per action; poses in the world frame of the row's terrain, whose grid
corner is world (0, 0), x along the corridor, z up; attitude as in `emu_mjx.sensors`:
``R = Rz(yaw) Ry(pitch) Rx(roll)``, positive pitch nose down):

==============================  ==================  =========================================
name                            type                meaning
==============================  ==================  =========================================
terrain_id                      int64               index into the terrain list (metadata)
action                          int8                atomic action 0..7 (`ATOMIC_ACTIONS`)
start_x, start_y, start_z       float64             m, chassis centre at rest before the action
start_roll, start_pitch,        float64             rad, attitude before the action
start_yaw
end_x ... end_yaw               float64             the same after the action has settled
time                            float64             s, when the action started (optional; NaN)
mid_t                           list<float64>       s since the action started (optional)
mid_pose                        list<list<f64>[6]>  x, y, z, roll, pitch, yaw at each mid_t; z, roll
                                                    and pitch may be NaN (a tracker of x, y, yaw)
==============================  ==================  =========================================

CSV import (`import_csv`): the same scalar columns by name (``action`` may be an index
or a name such as ``forward``), no intermediate poses; the terrains come as a JSON list
of specs beside it. A log folder (`read_log_dir`) holds any number of ``*.parquet`` logs
and ``*.csv`` logs with one ``terrains.json`` for all the CSV files.

Every reader refuses, naming the file, row and column: a missing column, a NaN or
infinite pose, an unknown action, a terrain id outside the terrain list, an attitude
outside [-pi, pi], intermediate times outside [0, action duration] or not increasing.
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import json
import math
import os

import numpy as np

from emu_mjx.files import atomic_target, read_versioned_table
from emu_mjx.robot import ACTION_NAMES, ATOMIC_ACTIONS
from emu_mjx.terrain_specs import TerrainSpec

__all__ = ["LOG_FORMAT", "LOG_VERSION", "POSE_FIELDS", "RobotLog", "write_log", "read_log", "import_csv",
           "read_log_dir", "concatenate_logs", "pose6_from_qpos", "qpos_from_pose6"]

LOG_FORMAT = "emu-robot-log"
LOG_VERSION = 1
POSE_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")
_PREFIX = "emu.robot_log"
_POSE_COLUMNS = tuple(f"{w}_{f}" for w in ("start", "end") for f in POSE_FIELDS)
REQUIRED_COLUMNS = ("terrain_id", "action", *_POSE_COLUMNS)
MAX_ACTION_TIME = 60.0  # s: intermediate times beyond this are refused as a unit mistake


@dataclasses.dataclass(frozen=True, eq=False)
class RobotLog:
    """N logged atomic actions.

    Attributes:
      terrains: the terrain specs rows refer to.
      terrain_id: (N,) int64 index into `terrains`.
      action: (N,) int32 atomic action index.
      start, end: (N, 6) float64 x, y, z (m), roll, pitch, yaw (rad) at rest before / after.
      time: (N,) float64 s, start time of each action (NaN: not logged).
      mid_t: (N, K) float64 s since the action's start, NaN-padded (K = 0: none logged).
      mid_pose: (N, K, 6) float64 poses at mid_t, NaN where mid_t is NaN.
      source: who produced the log ("robot", or the reality proxy's label).
      extra: free metadata (JSON types).
    """

    terrains: tuple[TerrainSpec, ...]
    terrain_id: np.ndarray
    action: np.ndarray
    start: np.ndarray
    end: np.ndarray
    time: np.ndarray
    mid_t: np.ndarray
    mid_pose: np.ndarray
    source: str = "robot"
    extra: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.action))

    def __post_init__(self):
        _validate(self, "RobotLog")

    def take(self, rows) -> "RobotLog":
        """The log restricted to `rows` (indices or a boolean mask)."""
        r = np.arange(len(self))[rows]
        return dataclasses.replace(self, terrain_id=self.terrain_id[r], action=self.action[r], start=self.start[r],
                                   end=self.end[r], time=self.time[r], mid_t=self.mid_t[r],
                                   mid_pose=self.mid_pose[r])


def pose6_from_qpos(qpos, xp=np):
    """(..., 6) x, y, z (m), roll, pitch, yaw (rad) of free-joint qpos (..., >= 7)."""
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import matrix_to_rpy

    R = quat_to_matrix(qpos[..., 3:7], xp)
    rpy = matrix_to_rpy(xp.moveaxis(xp.moveaxis(R, -2, 0), -1, 1), xp)  # (3, ...)
    return xp.concatenate([qpos[..., :3], xp.moveaxis(rpy, 0, -1)], -1)


def qpos_from_pose6(pose, xp=np):
    """(..., 7) chassis position and quaternion (w, x, y, z) of poses (..., 6), the inverse
    of `pose6_from_qpos` (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    h = [pose[..., k] / 2 for k in (3, 4, 5)]
    (cr, sr), (cp, sp), (cy, sy) = [(xp.cos(a), xp.sin(a)) for a in h]
    q = xp.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)
    return xp.concatenate([pose[..., :3], q], -1)


def _validate(log: RobotLog, where: str) -> None:
    """Clear errors for rows a fit cannot use (see module docstring)."""
    N = len(log.action)
    for name, arr, shape in (("terrain_id", log.terrain_id, (N,)), ("start", log.start, (N, 6)),
                             ("end", log.end, (N, 6)), ("time", log.time, (N,))):
        if np.shape(arr) != shape:
            raise ValueError(f"{where}: {name}: expected shape {shape}, got {np.shape(arr)}")
    bad = (log.action < 0) | (log.action >= len(ATOMIC_ACTIONS))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{where}: row {i}: action: unknown atomic action {int(log.action[i])}; "
                         f"expected 0..{len(ATOMIC_ACTIONS) - 1} ({', '.join(ACTION_NAMES)})")
    bad = (log.terrain_id < 0) | (log.terrain_id >= len(log.terrains))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{where}: row {i}: terrain_id {int(log.terrain_id[i])} is outside the log's "
                         f"{len(log.terrains)} terrains (expected 0..{len(log.terrains) - 1})")
    for w, arr in (("start", log.start), ("end", log.end)):
        bad = ~np.isfinite(arr)
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"{where}: row {i}: {w}_{POSE_FIELDS[j]}: expected a finite pose, got {arr[i, j]}")
        bad = np.abs(arr[:, 3:]) > math.pi + 1e-6
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"{where}: row {i}: {w}_{POSE_FIELDS[3 + j]}: expected an angle in [-pi, pi] rad, "
                             f"got {arr[i, 3 + j]} (degrees?)")
    _validate_mid(log, where)


def _validate_mid(log: RobotLog, where: str) -> None:
    N, K = log.mid_t.shape if log.mid_t.ndim == 2 else (None, None)
    if N != len(log.action) or log.mid_pose.shape != (N, K, 6):
        raise ValueError(f"{where}: mid_t, mid_pose: expected shapes (N, K) and (N, K, 6) with N = {len(log.action)}, "
                         f"got {log.mid_t.shape} and {log.mid_pose.shape}")
    t = log.mid_t
    have = np.isfinite(t)
    bad = have & ((t < 0) | (t > MAX_ACTION_TIME))
    bad |= have & ~np.all(np.isfinite(log.mid_pose[:, :, [0, 1, 5]]), axis=2)
    if K > 1:
        later = np.where(have[:, 1:], t[:, 1:], np.inf)
        bad[:, 1:] |= have[:, 1:] & (later <= np.where(have[:, :-1], t[:, :-1], -np.inf))
        bad[:, 1:] |= have[:, 1:] & ~have[:, :-1]  # padding only at the end
    if bad.any():
        i, k = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(f"{where}: row {i}: mid_t[{k}] = {t[i, k]}: expected increasing times in "
                         f"[0, {MAX_ACTION_TIME}] s, each with a finite mid_pose x, y and yaw")


def _terrains_json(terrains) -> str:
    return json.dumps([t.to_dict() for t in terrains], allow_nan=False)


def _parse_terrains(text, where: str) -> tuple[TerrainSpec, ...]:
    try:
        items = json.loads(text) if isinstance(text, str) else text
    except (ValueError, RecursionError) as e:
        raise ValueError(f"{where}: terrains: expected a JSON list of TerrainSpec objects ({e})") from None
    if not isinstance(items, list) or not items:
        raise ValueError(f"{where}: terrains: expected a non-empty JSON list of TerrainSpec objects")
    out = []
    for k, d in enumerate(items):
        try:
            out.append(TerrainSpec.from_dict(d))
        except ValueError as e:
            raise ValueError(f"{where}: terrains[{k}]: {e}") from None
    return tuple(out)


def write_log(path, log: RobotLog) -> str:
    """Write `log` as a Parquet robot log, atomically; returns the path."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {"terrain_id": pa.array(log.terrain_id, pa.int64()), "action": pa.array(log.action, pa.int8())}
    for w, arr in (("start", log.start), ("end", log.end)):
        for j, f in enumerate(POSE_FIELDS):
            cols[f"{w}_{f}"] = pa.array(arr[:, j], pa.float64())
    cols["time"] = pa.array(log.time, pa.float64())
    mids = [np.flatnonzero(np.isfinite(r)) for r in log.mid_t]
    cols["mid_t"] = pa.array([log.mid_t[i, m].tolist() for i, m in enumerate(mids)], pa.list_(pa.float64()))
    cols["mid_pose"] = pa.array([log.mid_pose[i, m].tolist() for i, m in enumerate(mids)],
                                pa.list_(pa.list_(pa.float64(), 6)))
    meta = {f"{_PREFIX}.format": LOG_FORMAT, f"{_PREFIX}.version": str(LOG_VERSION), f"{_PREFIX}.source": log.source,
            f"{_PREFIX}.terrains": _terrains_json(log.terrains),
            f"{_PREFIX}.extra": json.dumps(log.extra, allow_nan=False)}
    table = pa.table(cols).replace_schema_metadata(meta)
    path = os.fspath(path)
    with atomic_target(path) as tmp:
        pq.write_table(table, tmp)
    return path


def _float_column(values, name: str, where: str) -> np.ndarray:
    try:
        return np.asarray([np.nan if v is None or v == "" else float(v) for v in values], np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: column {name!r}: expected numbers") from None


def _actions(values, where: str) -> np.ndarray:
    out = np.empty(len(values), np.int64)
    for i, v in enumerate(values):
        s = str(v).strip() if v is not None else ""
        if s in ACTION_NAMES:
            out[i] = ACTION_NAMES.index(s)
            continue
        try:
            f = float(s)
        except ValueError:
            f = math.nan
        if not (math.isfinite(f) and f == int(f)):
            raise ValueError(f"{where}: row {i}: action: unknown atomic action {s!r:.40}; expected 0..7 or one of "
                             f"{', '.join(ACTION_NAMES)}")
        out[i] = int(f)
    return out


def _from_columns(cols: dict, terrains, where: str, source: str, extra: dict, mid=None) -> RobotLog:
    missing = [c for c in REQUIRED_COLUMNS if c not in cols]
    if missing:
        raise ValueError(f"{where}: missing column(s) {', '.join(map(repr, missing))}; a robot log needs "
                         f"{', '.join(REQUIRED_COLUMNS)}")
    N = len(cols["action"])
    tid = _float_column(cols["terrain_id"], "terrain_id", where)
    bad = ~np.isfinite(tid) | (tid != np.round(tid))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{where}: row {i}: terrain_id: expected an integer, got {cols['terrain_id'][i]!r}")
    pose = {w: np.stack([_float_column(cols[f"{w}_{f}"], f"{w}_{f}", where) for f in POSE_FIELDS], 1)
            if N else np.zeros((0, 6)) for w in ("start", "end")}
    time = _float_column(cols["time"], "time", where) if "time" in cols else np.full(N, np.nan)
    mid_t, mid_pose = mid if mid is not None else (np.zeros((N, 0)), np.zeros((N, 0, 6)))
    try:
        return RobotLog(terrains, tid.astype(np.int64), _actions(cols["action"], where).astype(np.int32),
                        pose["start"], pose["end"], time, mid_t, mid_pose, source, extra)
    except ValueError as e:  # name the file, not the dataclass
        raise ValueError(f"{where}: {str(e).removeprefix('RobotLog: ')}") from None


def _mid_arrays(t_lists, pose_lists, where: str) -> tuple[np.ndarray, np.ndarray]:
    N = len(t_lists)
    K = max((len(t) for t in t_lists if t is not None), default=0)
    mid_t, mid_pose = np.full((N, K), np.nan), np.full((N, K, 6), np.nan)
    for i, (t, p) in enumerate(zip(t_lists, pose_lists)):
        t, p = t or [], p or []
        if len(t) != len(p):
            raise ValueError(f"{where}: row {i}: mid_t has {len(t)} times but mid_pose {len(p)} poses")
        if t:
            mid_t[i, : len(t)] = np.asarray(t, np.float64)
            mid_pose[i, : len(t)] = np.asarray(p, np.float64).reshape(len(t), 6)
    return mid_t, mid_pose


def read_log(path) -> RobotLog:
    """Read and validate a Parquet robot log (ValueError naming the file, row and column)."""
    path = os.fspath(path)
    where = f"read_log: {path!r}"
    table, meta = read_versioned_table(path, _PREFIX, LOG_FORMAT, LOG_VERSION, "read_log")
    terrains = _parse_terrains(meta.get(f"{_PREFIX}.terrains", ""), where)
    try:
        extra = json.loads(meta.get(f"{_PREFIX}.extra", "{}"))
    except (ValueError, RecursionError) as e:
        raise ValueError(f"{where}: extra metadata is not valid JSON ({e})") from None
    cols = {n: table.column(n).to_pylist() for n in table.schema.names if n not in ("mid_t", "mid_pose")}
    mid = None
    if "mid_t" in table.schema.names or "mid_pose" in table.schema.names:
        if not {"mid_t", "mid_pose"} <= set(table.schema.names):
            raise ValueError(f"{where}: missing column 'mid_t' or 'mid_pose' (intermediate poses need both)")
        mid = _mid_arrays(table.column("mid_t").to_pylist(), table.column("mid_pose").to_pylist(), where)
    return _from_columns(cols, terrains, where, meta.get(f"{_PREFIX}.source", "robot"), extra, mid)


def import_csv(path, terrains, source: str = "robot") -> RobotLog:
    """A robot log from a CSV file with a header row (columns as in the module docstring,
    no intermediate poses); `terrains`: TerrainSpecs, a list of their dicts, or the path of
    a JSON file holding that list."""
    path = os.fspath(path)
    where = f"import_csv: {path!r}"
    if isinstance(terrains, (str, os.PathLike)):
        with open(terrains) as f:
            terrains = _parse_terrains(f.read(), f"import_csv: {os.fspath(terrains)!r}")
    elif terrains and not isinstance(terrains[0], TerrainSpec):
        terrains = _parse_terrains(list(terrains), where)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            raise ValueError(f"{where}: empty file; expected a header row with {', '.join(REQUIRED_COLUMNS)}")
        rows = list(reader)
        names = [n.strip() for n in reader.fieldnames]
    cols = {n: [r.get(raw) for r in rows] for n, raw in zip(names, reader.fieldnames)}
    return _from_columns(cols, tuple(terrains), where, source, {})


def concatenate_logs(logs) -> RobotLog:
    """One log of all rows of `logs` (terrain lists appended, ids shifted)."""
    logs = list(logs)
    if not logs:
        raise ValueError("concatenate_logs: expected at least one log")
    K = max(lg.mid_t.shape[1] for lg in logs)
    pad = lambda a, fill_shape: np.concatenate([a, np.full(fill_shape, np.nan)], 1)  # noqa: E731
    terrains, ids, offset = [], [], 0
    for lg in logs:
        terrains += list(lg.terrains)
        ids.append(lg.terrain_id + offset)
        offset += len(lg.terrains)
    sources = sorted({lg.source for lg in logs})
    return RobotLog(tuple(terrains), np.concatenate(ids), np.concatenate([lg.action for lg in logs]),
                    np.concatenate([lg.start for lg in logs]), np.concatenate([lg.end for lg in logs]),
                    np.concatenate([lg.time for lg in logs]),
                    np.concatenate([pad(lg.mid_t, (len(lg), K - lg.mid_t.shape[1])) for lg in logs]),
                    np.concatenate([pad(lg.mid_pose, (len(lg), K - lg.mid_t.shape[1], 6)) for lg in logs]),
                    " + ".join(sources), {"parts": [lg.extra for lg in logs]} if len(logs) > 1 else logs[0].extra)


def read_log_dir(folder) -> RobotLog:
    """All logs of a folder: every ``*.parquet`` robot log and every ``*.csv`` (with the
    folder's ``terrains.json``), in name order, as one log."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise ValueError(f"--logs {folder!r}: no such folder")
    logs = [read_log(p) for p in sorted(glob.glob(os.path.join(folder, "*.parquet")))]
    csvs = sorted(glob.glob(os.path.join(folder, "*.csv")))
    if csvs:
        tj = os.path.join(folder, "terrains.json")
        if not os.path.isfile(tj):
            raise ValueError(f"--logs {folder!r}: CSV logs need a terrains.json (a JSON list of TerrainSpecs) beside them")
        logs += [import_csv(p, tj) for p in csvs]
    if not logs:
        raise ValueError(f"--logs {folder!r}: no *.parquet or *.csv robot logs in it")
    return concatenate_logs(logs)
