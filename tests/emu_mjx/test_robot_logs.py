"""Robot logs (emu_mjx.robot_logs): Parquet round trip, CSV import, clear refusals."""

import csv

import numpy as np
import pytest

from emu_mjx import flat_spec, sequence_spec
from emu_mjx.robot_logs import (
    REQUIRED_COLUMNS,
    RobotLog,
    import_csv,
    pose6_from_qpos,
    qpos_from_pose6,
    read_log,
    read_log_dir,
    write_log,
)
from emu_mjx.scene import quat_to_matrix
from emu_mjx.sensors import rpy_to_matrix


def _log(n=5, k=2):
    rng = np.random.default_rng(0)
    start = np.column_stack([rng.uniform(0, 4, (n, 3)), rng.uniform(-0.3, 0.3, (n, 3))])
    end = start + 0.05
    mid_t = np.tile(np.linspace(0.3, 0.9, k), (n, 1))
    mid_t[0, 1:] = np.nan
    mid_pose = np.repeat(start[:, None], k, 1)
    mid_pose[0, 1:] = np.nan
    return RobotLog((flat_spec(), sequence_spec(seed=3)), np.arange(n) % 2, rng.integers(0, 8, n).astype(np.int32),
                    start, end, np.arange(n, dtype=float), mid_t, mid_pose, "robot", {"who": "test"})


def test_poses_convert_like_the_sensors_rotation():
    pose = np.array([[1.0, 2.0, 0.1, 0.2, -0.3, 2.9]])
    R = quat_to_matrix(qpos_from_pose6(pose)[:, 3:7])[0]
    np.testing.assert_allclose(R, rpy_to_matrix(0.2, -0.3, 2.9), atol=1e-12)
    np.testing.assert_allclose(pose6_from_qpos(qpos_from_pose6(pose)), pose, atol=1e-12)


def test_parquet_round_trip(tmp_path):
    log = _log()
    back = read_log(write_log(tmp_path / "a.parquet", log))
    for f in ("terrain_id", "action", "start", "end", "time", "mid_t", "mid_pose"):
        np.testing.assert_array_equal(getattr(back, f), getattr(log, f))
    assert back.terrains == log.terrains and back.extra == {"who": "test"}


def _write_csv(path, log, drop=None, change=None):
    cols = list(REQUIRED_COLUMNS)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([c for c in cols if c != drop])
        for i in range(len(log)):
            row = {"terrain_id": log.terrain_id[i], "action": int(log.action[i]),
                   **{c: v for c, v in zip(cols[2:], np.concatenate([log.start[i], log.end[i]]))}}
            if change and i == change[0]:
                row[change[1]] = change[2]
            w.writerow([row[c] for c in cols if c != drop])


def test_csv_import_and_a_log_folder(tmp_path):
    import json

    log = _log()
    _write_csv(tmp_path / "run.csv", log)
    (tmp_path / "terrains.json").write_text(json.dumps([t.to_dict() for t in log.terrains]))
    write_log(tmp_path / "b.parquet", log)
    both = read_log_dir(tmp_path)
    assert len(both) == 2 * len(log) and len(both.terrains) == 4
    np.testing.assert_allclose(both.end[len(log):], log.end)
    np.testing.assert_array_equal(both.terrain_id[len(log):], log.terrain_id + 2)


@pytest.mark.parametrize("drop, change, message", [
    ("end_yaw", None, "missing column(s) 'end_yaw'"),
    (None, (2, "start_x", "nan"), "row 2: start_x: expected a finite pose"),
    (None, (1, "action", "jump"), "row 1: action: unknown atomic action 'jump'"),
    (None, (3, "action", "9"), "row 3: action: unknown atomic action 9"),
    (None, (0, "terrain_id", "7"), "row 0: terrain_id 7 is outside the log's 2 terrains"),
    (None, (4, "end_pitch", "45"), "row 4: end_pitch: expected an angle in [-pi, pi] rad"),
])
def test_bad_csv_logs_are_refused_clearly(tmp_path, drop, change, message):
    log = _log()
    _write_csv(tmp_path / "bad.csv", log, drop, change)
    with pytest.raises(ValueError) as e:
        import_csv(tmp_path / "bad.csv", log.terrains)
    assert message in str(e.value) and "bad.csv" in str(e.value)


def test_bad_parquet_logs_are_refused_clearly(tmp_path):
    import pyarrow.parquet as pq

    path = write_log(tmp_path / "a.parquet", _log())
    t = pq.read_table(path)
    pq.write_table(t.drop(["start_z"]), tmp_path / "c.parquet")
    with pytest.raises(ValueError, match="missing column.*'start_z'"):
        read_log(tmp_path / "c.parquet")
    pq.write_table(t.replace_schema_metadata({}), tmp_path / "d.parquet")
    with pytest.raises(ValueError, match="expected format 'emu-robot-log'"):
        read_log(tmp_path / "d.parquet")
    mid = _log()
    bad_t = mid.mid_t.copy()
    bad_t[1] = [0.9, 0.3]
    with pytest.raises(ValueError, match=r"row 1: mid_t\[1\] = 0.3: expected increasing times"):
        RobotLog(mid.terrains, mid.terrain_id, mid.action, mid.start, mid.end, mid.time, bad_t, mid.mid_pose)
