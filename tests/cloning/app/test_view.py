"""`emu view DATASET|TRACES --rrd FILE`: a rerun recording of real demonstrations (the
autonomous instructor on two small terrains, `emu instruct`), read back and checked
against the traces and the dataset they came from."""

import json
import os
import shutil
import sys

import numpy as np
import pytest

from cloning.app.cli import main

pytest.importorskip("rerun")


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A run folder's layout: instruct/shards/ (2 terrains) and dataset.parquet beside it."""
    from cloning.learn.dataset import DatasetConfig, build_dataset, write_dataset
    from search.traces import read_traces, table_to_episodes

    run = tmp_path_factory.mktemp("run")
    assert main(["instruct", "--terrains", "2", "--seed", "4", "--out", str(run / "instruct"), "--terrain-kind", "small",
                 "--max-expansions", "150", "--no-progress"]) == 0
    shards = sorted(str(p) for p in (run / "instruct" / "shards").glob("*.parquet"))
    table = build_dataset(shards, DatasetConfig(seed=5))
    write_dataset(run / "dataset.parquet", table)
    episodes = [e for f in shards for e in table_to_episodes(read_traces(f)) if e.steps]
    assert len(episodes) == 2 and table.num_rows == sum(e.steps for e in episodes) > 2
    return run, episodes, table


def _read(path):
    """({entity path: [record batches]}, blueprints) of an .rrd."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    ents = {}
    for c in reader.stream():
        ents.setdefault(str(c.entity_path), []).append(c.to_record_batch())
    return ents, reader.blueprints()


def _steps(ents, path):
    return sorted(s for b in ents[path] for s in b.column("step").to_pylist())


def _values(ents, path, component="scalars"):
    """[(step, value)] of an entity's component column (its name contains `component`), by step."""
    out = []
    for b in ents[path]:
        col = next(n for n in b.schema.names if component in n.lower())
        out += [(s, np.asarray(v, np.float64).ravel()) for s, v in zip(b.column("step").to_pylist(),
                                                                        b.column(col).to_pylist())]
    return sorted(out, key=lambda sv: sv[0])


def _scalars(ents, path):
    return [float(v[0]) for _, v in _values(ents, path)]


def test_view_of_traces_holds_every_step_terrain_path_sensors_and_actions(run_folder, tmp_path, capsys):
    from emu_mjx.robot import ACTION_NAMES
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import matrix_to_rpy

    run, episodes, _ = run_folder
    rrd = tmp_path / "v" / "traces.rrd"
    assert main(["view", str(run / "instruct"), "--rrd", str(rrd), "--no-progress"]) == 0  # its shards/ subfolder
    n = sum(e.steps for e in episodes)
    assert f"2 episodes, {n} steps" in capsys.readouterr().out
    ents, blueprints = _read(rrd)
    assert len(blueprints) == 1
    for path in ("/world/robot", "/world/track", "/sensors/range", "/sensors/reflectance", "/world_model/height_map",
                 "/features/block_patterns", "/instructor/action", "/log", "/attitude/roll_deg"):
        assert _steps(ents, path) == list(range(n)), path  # one per step, on the step timeline
    # rows, not chunks: rerun's batcher may put several log calls into one chunk
    assert len(_steps(ents, "/episode")) == len(_steps(ents, "/world/terrain")) == len(_steps(ents, "/world/corridor")) == 2
    assert _steps(ents, "/world/terrain") == [0, episodes[0].steps]  # each episode's terrain at its start
    actions = np.concatenate([e.action for e in episodes])
    assert _scalars(ents, "/instructor/action") == actions.astype(float).tolist()
    fp = np.concatenate([e.footprint for e in episodes])
    np.testing.assert_allclose(_scalars(ents, "/instructor/footprint_m"), fp[np.isfinite(fp)], rtol=0, atol=1e-12)
    text = [str(t) for _, t in sorted((s, t) for b in ents["/log"] for s, t in zip(
        b.column("step").to_pylist(), b.column(next(c for c in b.schema.names if "text" in c.lower())).to_pylist()))]
    assert all(ACTION_NAMES[a] in t for a, t in zip(actions, text)) and "episode 1 step 0" in " ".join(text)
    qpos = np.concatenate([e.qpos for e in episodes])
    roll = [np.rad2deg(matrix_to_rpy(R)[0]) for R in quat_to_matrix(qpos[:, 3:7], np)]
    np.testing.assert_allclose(_scalars(ents, "/attitude/roll_deg"), roll, atol=1e-4)
    xyz = np.stack([v for _, v in _values(ents, "/world/robot", "translation")])
    np.testing.assert_allclose(xyz, qpos[:, :3], atol=1e-6)  # the path: every rest state of the traces


def test_view_of_a_dataset_logs_its_own_features(run_folder, tmp_path):
    """The dataset's traces are found in the run folder's instruct/shards/; the features
    logged are the dataset's columns (its rows in order)."""
    run, episodes, table = run_folder
    rrd = tmp_path / "dataset.rrd"
    assert main(["view", str(run / "dataset.parquet"), "--rrd", str(rrd), "--no-progress"]) == 0
    ents, _ = _read(rrd)
    assert _steps(ents, "/world/robot") == list(range(table.num_rows))
    for region in ("a_under", "b_robot"):
        col = np.asarray(table.column(f"{region}_height").to_pylist(), np.float64)
        want = [(s, v) for s, v in enumerate(col) if np.isfinite(v)]
        assert want, region  # the test compares something
        got = [(s, float(v[0])) for s, v in _values(ents, f"/features/pd_height/{region}")]
        assert [s for s, _ in got] == [s for s, _ in want]
        np.testing.assert_allclose([v for _, v in got], [v for _, v in want], rtol=0, atol=1e-7)


def test_view_says_in_one_line_what_is_missing(run_folder, tmp_path, capsys, monkeypatch):
    run, _, _ = run_folder
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(run / "dataset.parquet", alone / "dataset.parquet")
    rrd = tmp_path / "x.rrd"

    def fails(argv, needle):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1 and "Traceback" not in err, err
        assert not rrd.exists()

    fails(["view", str(alone / "dataset.parquet"), "--rrd", str(rrd)], "--traces")  # its traces are elsewhere
    fails(["view", str(alone / "dataset.parquet"), "--rrd", str(rrd), "--traces", str(tmp_path / "none")], "--traces")
    fails(["view", str(run / "instruct"), "--rrd", str(rrd), "--episodes", "0"], "--episodes")
    fails(["view", str(run / "instruct" / "manifest.json"), "--rrd", str(rrd)], "not a readable Parquet file")
    fails(["view", str(tmp_path / "missing"), "--rrd", str(rrd)], "no such file")
    fails(["view", str(alone), "--rrd", str(rrd)], "no trace files")  # a folder holding a dataset only
    monkeypatch.setitem(sys.modules, "rerun", None)  # rerun-sdk not installed
    fails(["view", str(run / "instruct"), "--rrd", str(rrd)], "rerun-sdk")
    monkeypatch.undo()
    assert main(["view", str(alone / "dataset.parquet"), "--rrd", str(rrd), "--no-progress", "--episodes", "1",
                 "--traces", str(run / "instruct" / "shards")]) == 0
    assert "1 episodes" in capsys.readouterr().out and os.path.getsize(rrd) > 0
    # a run folder whose config.json names the human demonstrations' folder: found there
    (alone / "config.json").write_text(json.dumps({"pipeline": {"human_train_dir": str(run / "instruct" / "shards")}}))
    assert main(["view", str(alone / "dataset.parquet"), "--rrd", str(tmp_path / "h.rrd"), "--no-progress"]) == 0
