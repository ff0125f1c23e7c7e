"""Instructor along a sequence, trace format round trip, and the kill-and-resume batch run."""

import dataclasses
import glob
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_cli

import emu_mjx
from emu_mjx import build_terrain, flat_spec
from search.instructor import footprint_mask, instructor_key, replay, run_instructor
from search.traces import TRACE_VERSION, Episode, read_traces, table_to_episodes, write_traces

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def flat_demo():
    t = build_terrain(flat_spec(length=3.3))  # start x 0.5, far end x 2.8: three 1 m runs
    be = emu_mjx.make_backend("native", [t])
    return be, t, run_instructor(be, 0, t, instructor_key(0, 0))


def test_successive_runs_reach_the_far_end(flat_demo):
    be, t, d = flat_demo
    assert d.solved and d.stats["end_x"] >= t.corridor.x_end and d.instructor == "autonomous"
    assert len(d.runs) == 3 and list(np.unique(d.run)) == [0, 1, 2]
    for r in d.runs[:-1]:  # each run's goal line is 1 m ahead of where it started
        assert r.goal_x == pytest.approx(r.poses[0, 0] + 1.0)
    assert d.runs[-1].goal_x == pytest.approx(t.corridor.x_end)
    assert np.all(d.action == 1)  # flat ground: forward all the way
    assert np.all(d.outcome[np.r_[np.diff(d.run) != 0, True]] == emu_mjx.Outcome.GOAL)
    np.testing.assert_allclose(d.pose[1:], d.next_pose[:-1])  # one path, step to step
    assert footprint_mask(d.footprint).sum() >= 3  # the paper's 0.5-1 m examples exist


def test_replay_reproduces_the_search(flat_demo):
    be, t, d = flat_demo
    dev = replay(be, 0, d)
    assert dev.shape == (d.steps,) and dev.max() <= 0.01 + 1e-9


def test_trace_round_trip(flat_demo, tmp_path):
    be, t, d = flat_demo
    e = dataclasses.replace(d, terrain_id=7)
    human = Episode(8, "human", t.spec.to_json(), 0, 5, "quit", d.qpos[:2], d.qvel[:2], d.pose[:2], d.next_pose[:2],
                    d.action[:2], d.outcome[:2], np.full(2, np.nan), np.zeros(2), d.goal_x[:2], d.key[:2])
    p = write_traces(tmp_path / "t.parquet", [e, human])
    tf = read_traces(p)
    assert tf.table.num_rows == d.steps + 2 and [m["terrain_id"] for m in tf.episodes] == [7, 8]
    e2, h2 = table_to_episodes(tf)
    np.testing.assert_array_equal(e2.qpos, d.qpos)
    np.testing.assert_array_equal(e2.key, d.key)
    assert e2.stats == d.stats and e2.runs == () and h2.instructor == "human"
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]  # no temporary left
    import pyarrow.parquet as pq

    bad = tf.table.replace_schema_metadata({**{k.decode(): v.decode() for k, v in
                                               pq.read_schema(p).metadata.items()},
                                            "emu.trace.version": str(TRACE_VERSION + 1)})
    pq.write_table(bad, tmp_path / "bad.parquet")
    with pytest.raises(ValueError, match="version"):
        read_traces(tmp_path / "bad.parquet")


N_TERRAINS = 4  # two shards of two: killed once the first is written, the second is still being searched


def _args(out):
    return ["--terrains", str(N_TERRAINS), "--seed", "4", "--out", str(out), "--terrain-kind", "small", "--shard-size", "2",
            "--pool", "2", "--max-expansions", "150", "--heuristic-weight", "2", "--batch-nodes", "4", "--no-progress"]


def test_kill_and_resume(tmp_path):
    """A real process killed (-9) part-way, then resumed by `emu instruct` (in this process:
    the command's own main, tests/cli_helpers.py) on the same folder."""
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": ROOT}
    proc = subprocess.Popen([sys.executable, "-m", "cloning.app.instruct_commands", *_args(out)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if glob.glob(str(out / "shards" / "traces-*.parquet")):
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # part-way: at least one shard, the rest not yet
    proc.wait()
    first = {f: Path(f).read_bytes() for f in glob.glob(str(out / "shards" / "traces-*.parquet"))}
    res = run_cli(["instruct", *_args(out)], cwd=ROOT)
    assert res.code == 0, res.err
    assert "terrains solved" in res.out
    files = sorted(glob.glob(str(out / "shards" / "*")))
    assert [os.path.basename(f) for f in files] == [f"traces-{g:05d}.parquet" for g in range(N_TERRAINS // 2)]
    assert set(first) <= set(files) and all(Path(f).read_bytes() == b for f, b in first.items())  # kept as they were
    ids = [m["terrain_id"] for f in files for m in read_traces(f).episodes]
    assert sorted(ids) == list(range(N_TERRAINS))  # every terrain exactly once
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["summary"]["terrains"] == N_TERRAINS
    assert not [f for f in os.listdir(out) if ".tmp." in f]
    # same arguments again: nothing to do; other arguments on the same folder: a clear error
    again = run_cli(["instruct", *_args(out)], cwd=ROOT)
    assert again.code == 0 and "this session: 0 terrains" in again.out
    other = run_cli(["instruct", *_args(out)[:-1], "--seed", "5", "--no-progress"], cwd=ROOT)
    assert other.code == 2 and "other parameters" in other.err
