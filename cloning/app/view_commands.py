"""``emu view DATASET|TRACES``: a rerun recording (.rrd) of demonstrations.

PATH is a dataset (`cloning.learn.dataset`, Parquet), a demonstration trace file
(`search.traces`) or a folder of trace files (its ``*.parquet``, else those of its
``shards/`` (`emu instruct`), ``train/`` and ``evaluation/`` (`emu console`) subfolders;
other Parquet files there, such as a dataset, are passed over).
Every episode with steps becomes a stretch of one recording, with the layout of the
evaluation's recordings (`cloning.evaluate.views.drive_blueprint`):

- timelines: ``step`` (every demonstration step, one after another), ``episode`` (its
  number in the recording) and ``episode_step`` (its step within the episode);
- ``world/terrain``, ``world/corridor``: the episode's terrain, logged at its first step
  (`cloning.evaluate.recordings.log_terrain`); ``episode``: a text naming it;
- ``world/robot``, ``world/track``, ``attitude/*``: the robot at each step's rest state
  (the trace's ``qpos``: position and full attitude) and its path so far
  (`cloning.evaluate.views.log_robot`);
- ``sensors/range``, ``sensors/reflectance``, ``world_model/height_map``,
  ``features/*``: the sensor frame of that state and the world model fused from the
  episode's frames so far, sensed as the dataset's numpy replay does
  (`cloning.learn.dataset.replay_frames`, its noise seed); for a dataset, the features
  logged are its own columns' values of that row (the learner's inputs);
- ``instructor/action``, ``instructor/footprint_m``, ``log``: the instructor's action
  (its index and name) and the search's sensing footprint.

A dataset holds no robot poses, so its traces are looked up by their names (its
``trace`` column) in ``--traces DIR`` (default: the run folder's layout: the dataset's
folder, its ``instruct/shards/`` and the ``human_train_dir`` its config.json names); its
rows without a trace file found are left out, with one line saying so (DAgger's
iteration datasets have none: their episodes were driven by the clone, not recorded as
traces). rerun-sdk is needed (the ``vis`` extra); without it
the command says so in one line (exit status 2).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
from typing import NamedTuple

import numpy as np

from emu_mjx.files import FileError, read_json

__all__ = ["add_view_arguments", "run_view", "Demonstration", "load_demonstrations", "record_demonstrations"]

TRACE_SUBFOLDERS = ("shards", "train", "evaluation")  # where emu instruct and emu console put their traces


class Demonstration(NamedTuple):
    """One episode to show: name (its title), episode (a `search.traces.Episode`, S steps),
    features: None (replay them) or (bp (S, 484), pd (S, 100)) float32 from a dataset
    (NaN rows: a step without a row there)."""

    name: str
    episode: object
    features: tuple | None = None


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    """`emu view` flags."""
    p.add_argument("path", metavar="DATASET|TRACES",
                   help="a dataset (.parquet), a demonstration trace file, or a folder of trace files")
    p.add_argument("--rrd", default="out/demonstrations.rrd", metavar="FILE", help="the rerun recording to write")
    p.add_argument("--traces", default=None, metavar="DIR",
                   help="for a dataset: the folder of its trace files (default: the dataset's folder, its "
                        "instruct/shards/ and its run's human_train_dir)")
    p.add_argument("--episodes", type=int, default=None, help="at most this many episodes, in order (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _trace_files(folder: str) -> list[str]:
    """The trace files of a folder (Parquet files of the trace format; a dataset beside
    them is not one): its own, else those of the first of `TRACE_SUBFOLDERS` with any."""
    files = []
    for sub in ("", *TRACE_SUBFOLDERS):
        files = files or [f for f in sorted(glob.glob(os.path.join(folder, sub, "*.parquet")))
                          if _kind_or_none(f) == "traces"]
    return files


def _kind(path: str) -> str:
    """"dataset" or "traces" from a Parquet file's schema metadata (ValueError otherwise)."""
    from emu_mjx.files import read_parquet_schema

    meta = read_parquet_schema(path).metadata or {}  # FileError naming the file: missing, truncated, not Parquet
    if b"emu.dataset.format" in meta:
        return "dataset"
    if b"emu.trace.format" in meta:
        return "traces"
    raise ValueError(f"emu view: {path!r}: neither an emu dataset nor demonstration traces")


def _episodes(files: list[str]) -> list[tuple[str, int, object]]:
    """(file name, index, `Episode`) of every episode of the trace files."""
    from search.traces import read_traces, table_to_episodes

    return [(os.path.basename(f), i, e) for f in files for i, e in enumerate(table_to_episodes(read_traces(f)))]


def load_demonstrations(path: str, traces: str | None = None) -> tuple[list[Demonstration], object, list[str]]:
    """(demonstrations, the `DatasetConfig` they are sensed with, notes) of `path` (module
    docstring): a trace file or folder (default config), or a dataset (its stored config;
    its traces found in `traces` or beside it). ValueError naming what is missing."""
    from cloning.learn.dataset import DatasetConfig, read_dataset

    if os.path.isdir(path):
        files = _trace_files(path)
        if not files:
            raise ValueError(f"emu view: {path!r}: no trace files (*.parquet) in it or in {'/, '.join(TRACE_SUBFOLDERS)}/")
        return [Demonstration(f"{n} episode {i}", e) for n, i, e in _episodes(files)], DatasetConfig(), []
    if not os.path.isfile(path):
        raise ValueError(f"emu view: {path!r}: no such file or folder")
    if _kind(path) == "traces":
        return [Demonstration(f"{n} episode {i}", e) for n, i, e in _episodes([path])], DatasetConfig(), []
    table = read_dataset(path)
    cfg = _dataset_config(table, path)
    demos, notes = _dataset_demonstrations(table, path, traces)
    return demos, cfg, notes


def _dataset_config(table, path: str):
    """The dataset's replay settings (its sensor seed and parameters; the numpy replay);
    ValueError when its features were made with other than the default settings."""
    from cloning.learn.dataset import DatasetConfig, dataset_specs, feature_spec_of

    for ex, spec in dataset_specs(table).items():
        ours = json.loads(json.dumps(feature_spec_of(ex).to_dict()["settings"]))
        if spec.get("settings") != ours:
            raise ValueError(f"emu view: {path!r}: its {ex} features were made with other feature settings than "
                             "the defaults; emu view shows datasets of the default settings")
    try:
        d = json.loads(table.schema.metadata[b"emu.dataset.config"].decode())
        return DatasetConfig.from_dict({**d, "backend": "numpy"})
    except (KeyError, TypeError, ValueError) as e:  # no, or damaged, replay settings in its metadata
        raise FileError(path, f"emu view: its dataset settings (schema metadata) do not read "
                              f"({type(e).__name__}: {str(e)[:80]})") from None


def _dataset_demonstrations(table, path: str, traces: str | None) -> tuple[list[Demonstration], list[str]]:
    """The dataset's episodes with rows, each matched to its episode in the trace files
    (by file name and index; its terrain id and steps must agree), with its rows' features."""
    from cloning.learn.dataset import examples

    if traces and not os.path.isdir(traces):
        raise ValueError(f"--traces {traces!r}: no such folder")
    where = [traces] if traces else _run_folder_traces(os.path.dirname(os.path.abspath(path)))
    files = {}
    for d in where:
        for f in sorted(glob.glob(os.path.join(d, "*.parquet"))):
            if os.path.basename(f) not in files and _kind_or_none(f) == "traces":
                files[os.path.basename(f)] = f
    bp, _, _ = examples(table, "block_patterns")
    pd, _, _ = examples(table, "planes_deviations")
    col = {k: np.asarray(table.column(k).to_pylist(), object if k == "trace" else np.int64)
           for k in ("trace", "episode", "step", "terrain_id")}
    wanted = list(dict.fromkeys(zip(col["trace"].tolist(), col["episode"].tolist())))
    by_file = {n: {i: e for _, i, e in _episodes([files[n]])} for n in {t for t, _ in wanted} if n in files}
    demos, missing = [], []
    for name, i in wanted:
        e = by_file.get(name, {}).get(i)
        rows = np.flatnonzero((col["trace"] == name) & (col["episode"] == i))
        if e is None or int(col["step"][rows].max()) >= e.steps or int(col["terrain_id"][rows[0]]) != e.terrain_id:
            missing.append(f"{name} episode {i}")
            continue
        fb, fp = np.full((e.steps, bp.shape[1]), np.nan, np.float32), np.full((e.steps, pd.shape[1]), np.nan, np.float32)
        fb[col["step"][rows]], fp[col["step"][rows]] = bp[rows], pd[rows]
        demos.append(Demonstration(f"{name} episode {i}", e, (fb, fp)))
    notes = [f"emu view: {len(missing)} of the dataset's {len(wanted)} episodes left out: no matching trace file in "
             f"{' or '.join(repr(d) for d in where)} ({', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}); "
             "pass --traces DIR"] if missing else []
    if not demos:
        raise ValueError(notes[0] if notes else f"emu view: {path!r}: the dataset has no rows")
    return demos, notes


def _run_folder_traces(folder: str) -> list[str]:
    """Where a run folder's datasets come from: the folder, its instruct/shards/, and the
    human demonstrations its config.json names (``human_train_dir`` and its train/)."""
    where = [folder, os.path.join(folder, "instruct", "shards")]
    try:
        human = read_json(os.path.join(folder, "config.json"), dict, ("pipeline",))["pipeline"].get("human_train_dir")
    except (FileError, AttributeError):  # not a run folder, or one without human demonstrations
        human = None
    return where + ([os.path.join(human, "train"), human] if isinstance(human, str) else [])


def _kind_or_none(path: str) -> str | None:
    try:
        return _kind(path)
    except ValueError:
        return None


def record_demonstrations(path: str, demos: list[Demonstration], cfg, progress: bool = False) -> dict:
    """Write `demos` as one rerun recording at `path` (module docstring), sensed with `cfg`
    (a `DatasetConfig`; numpy replay). Returns {"episodes", "steps"} logged."""
    import rerun as rr
    from tqdm import tqdm

    from cloning.evaluate.views import drive_blueprint
    from emu_mjx.files import atomic_target

    with atomic_target(path) as tmp, tqdm(total=sum(d.episode.steps for d in demos), desc="view", unit="step",
                                          disable=not progress) as bar:
        stream = rr.RecordingStream("emu_demonstrations")
        stream.save(tmp, default_blueprint=drive_blueprint(sensors=True, plots=("attitude", "instructor", "features")))
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        g = 0
        for k, d in enumerate(demos):
            g = _record_one(stream, k, g, d, cfg, bar)
        stream.flush()
        stream.disconnect()
    return {"episodes": len(demos), "steps": g}


def _record_one(stream, k: int, g: int, d: Demonstration, cfg, bar) -> int:
    """Log demonstration `d` as episode `k` from global step `g`; returns the next step."""
    import rerun as rr

    from cloning.evaluate.recordings import log_terrain
    from cloning.evaluate.views import log_features, log_robot, log_sensors
    from cloning.learn.dataset import replay_frames
    from emu_mjx import TerrainSpec, build_terrain
    from emu_mjx.robot import ACTION_NAMES
    from emu_mjx.scene import quat_to_matrix

    e = d.episode
    qpos = np.asarray(e.qpos, np.float64).reshape(-1, 11)
    track = []
    for t, (fr, grid, bp, pd, _) in enumerate(replay_frames(e, cfg)):
        stream.set_time("step", sequence=g)
        stream.set_time("episode", sequence=k)
        stream.set_time("episode_step", sequence=t)
        if t == 0:
            log_terrain(stream, build_terrain(TerrainSpec.from_json(e.terrain_spec)), static=False)
            stream.log("episode", rr.TextDocument(f"{d.name}: {e.instructor} instructor, terrain {e.terrain_id} "
                                                  f"(seed {e.terrain_seed}), instructor seed {e.seed}, {e.status}, "
                                                  f"{e.steps} steps"))
        if d.features is not None:
            bp, pd = d.features[0][t], d.features[1][t]
        track.append(qpos[t, :3])
        log_robot(stream, qpos[t, :3], quat_to_matrix(qpos[t, 3:7], np), track)
        log_sensors(stream, fr)
        log_features(stream, grid, bp, pd, cfg.features)
        a, fp = int(np.asarray(e.action)[t]), float(np.asarray(e.footprint)[t])
        stream.log("instructor/action", rr.Scalars(float(a)))
        if np.isfinite(fp):
            stream.log("instructor/footprint_m", rr.Scalars(fp))
        stream.log("log", rr.TextLog(f"episode {k} step {t}: {ACTION_NAMES[a]}"
                                     + (f" (footprint {fp:.2f} m)" if np.isfinite(fp) else "")))
        bar.update(1)
        g += 1
    return g


def run_view(args: argparse.Namespace) -> int:
    """`emu view`: the demonstrations of a dataset or of traces as one rerun recording."""
    import sys

    from cloning.app.sim_commands import check_count
    from cloning.evaluate.recordings import rerun_version

    if args.episodes is not None:
        check_count(args.episodes, "--episodes")
    if os.path.isdir(args.rrd):
        raise ValueError(f"--rrd {args.rrd!r}: is a folder; expected the name of the recording file to write")
    if rerun_version() is None:
        raise ValueError("emu view needs rerun-sdk, which is not installed: pip install 'rerun-sdk>=0.23'")
    demos, cfg, notes = load_demonstrations(args.path, args.traces)
    for n in notes:
        print(n, file=sys.stderr)
    demos = [d for d in demos if d.episode.steps > 0][: args.episodes]
    if not demos:
        raise ValueError(f"emu view: {args.path!r}: no episode with steps")
    os.makedirs(os.path.dirname(os.path.abspath(args.rrd)), exist_ok=True)
    got = record_demonstrations(args.rrd, demos, cfg, progress=not args.no_progress)
    print(f"[emu] {got['episodes']} episodes, {got['steps']} steps -> {args.rrd} (open it with: rerun {args.rrd})")
    return 0
