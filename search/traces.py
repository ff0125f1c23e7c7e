"""Demonstration traces: ONE versioned format for every instructor (`search.instructors`).

A trace file is Parquet (pyarrow) holding one or more *episodes* (one terrain driven
by one instructor). One row per step: the rest state before the step, the action the
instructor chose and what became of it. Format ``emu-trace``, version 1
(`TRACE_VERSION`); the schema's metadata holds ``emu.trace.format``,
``emu.trace.version`` and ``emu.trace.episodes`` (a JSON list with one object per
episode, rows or not: terrain_id, instructor, status, steps, terrain_spec, seeds,
stats), so an episode that produced no step is still present in its file, and
``emu.trace.sha256``: the content hash of the file (`content_digest`: every column's
values, the episode list and the extra metadata), which `read_traces` checks, so damaged
data pages that Parquet itself would still decode are refused. Files written before the
hash existed have no such key and are read unchecked (`TraceFile.digest` is None).

Columns (per step; shapes are per row):

=============  =====================  ===================================================
name           type                   meaning
=============  =====================  ===================================================
episode        int32                  index of the episode in the file's episode list
terrain_id     int64                  the episode's terrain number (e.g. its index in
                                      ``random_sequence_specs(n, seed)``)
step           int32                  step number within the episode, from 0
run            int16                  the 1 m run (autonomous: search number; human: 0)
qpos           fixed_size_list<f64>11 rest state before the step: chassis x, y, z (m),
                                      quaternion w, x, y, z, four wheel angles (rad)
qvel           fixed_size_list<f64>10 chassis linear (m/s), angular (rad/s), wheels
pose           fixed_size_list<f64>3  x, y (m), yaw (rad) before the step
action         int8                   atomic action index (emu_mjx.robot.ATOMIC_ACTIONS)
action_name    string                 its name
outcome        int8                   `Outcome` of the action (GOING, GOAL, ...)
next_pose      fixed_size_list<f64>3  x, y, yaw after the action
footprint      float64                m, sensing footprint of the search from this step
                                      (autonomous); NaN for a human step
goal_x         float64                m, the goal line the step was driving to
instructor     string                 the instructor's name ("autonomous", "human",
                                      ...: `search.instructors.trace_instructors`)
terrain_spec   string                 TerrainSpec JSON (emu_mjx.terrain.TerrainSpec)
terrain_seed   int64                  the spec's seed
seed           int64                  the instructor's seed (search / session seed)
key            fixed_size_list<u32>2  PRNG key the step's rollout was simulated with
=============  =====================  ===================================================

Files are written to a temporary name in the same folder and renamed (`os.replace`),
so a reader never sees a half-written file. `read_traces` checks the format name,
version, columns and content hash and raises a clear error otherwise.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from emu_mjx.files import FileError, atomic_target, read_versioned_table
from emu_mjx.robot import ACTION_NAMES
from search.instructors import trace_instructors

__all__ = [
    "TRACE_FORMAT",
    "TRACE_VERSION",
    "TRACE_SCHEMA",
    "Episode",
    "TraceFile",
    "content_digest",
    "episodes_to_table",
    "write_traces",
    "read_traces",
    "table_to_episodes",
]

TRACE_FORMAT = "emu-trace"
TRACE_VERSION = 1

_F64 = pa.float64()
TRACE_SCHEMA = pa.schema([
    ("episode", pa.int32()),
    ("terrain_id", pa.int64()),
    ("step", pa.int32()),
    ("run", pa.int16()),
    ("qpos", pa.list_(_F64, 11)),
    ("qvel", pa.list_(_F64, 10)),
    ("pose", pa.list_(_F64, 3)),
    ("action", pa.int8()),
    ("action_name", pa.string()),
    ("outcome", pa.int8()),
    ("next_pose", pa.list_(_F64, 3)),
    ("footprint", _F64),
    ("goal_x", _F64),
    ("instructor", pa.string()),
    ("terrain_spec", pa.string()),
    ("terrain_seed", pa.int64()),
    ("seed", pa.int64()),
    ("key", pa.list_(pa.uint32(), 2)),
])


@dataclasses.dataclass(frozen=True)
class Episode:
    """One terrain driven by one instructor; S steps (S may be 0).

    Attributes:
      terrain_id: the terrain's number.
      instructor: the instructor's name, one of `search.instructors.trace_instructors()`
        ("autonomous", "human", "oracle", "map_astar" or a registered one).
      terrain_spec: TerrainSpec JSON text.
      terrain_seed, seed: the spec's seed and the instructor's seed.
      status: "solved" or a failure ("failed:budget", "failed:exhausted", "quit", ...).
      qpos (S, 11), qvel (S, 10), pose (S, 3), next_pose (S, 3): see the module table.
      action (S,) int, outcome (S,) int, footprint (S,) m, run (S,) int, goal_x (S,) m,
      key (S, 2) uint32.
      stats: JSON-able dict (nodes expanded, rollouts, ...), kept in the file metadata.
      runs: the autonomous instructor's `search.astar.SearchResult` of every 1 m search
        (the failed one included), in memory only: not written to trace files, () for an
        episode read from one or recorded by another instructor; not compared.
    """

    terrain_id: int
    instructor: str
    terrain_spec: str
    terrain_seed: int
    seed: int
    status: str
    qpos: np.ndarray
    qvel: np.ndarray
    pose: np.ndarray
    next_pose: np.ndarray
    action: np.ndarray
    outcome: np.ndarray
    footprint: np.ndarray
    run: np.ndarray
    goal_x: np.ndarray
    key: np.ndarray
    stats: dict = dataclasses.field(default_factory=dict)
    runs: tuple = dataclasses.field(default=(), repr=False, compare=False)

    def __post_init__(self):
        if self.instructor not in trace_instructors():
            raise ValueError(f"Episode.instructor: expected one of {trace_instructors()} (a registered instructor), "
                             f"got {self.instructor!r}")
        S = len(np.asarray(self.action))
        shapes = {"qpos": (S, 11), "qvel": (S, 10), "pose": (S, 3), "next_pose": (S, 3), "outcome": (S,),
                  "footprint": (S,), "run": (S,), "goal_x": (S,), "key": (S, 2)}
        for name, shape in shapes.items():
            a = np.asarray(getattr(self, name))
            if a.shape != shape and not (S == 0 and a.size == 0):
                raise ValueError(f"Episode.{name}: expected shape {shape} for {S} steps, got {a.shape}")
        a = np.asarray(self.action)
        if S and (a.min() < 0 or a.max() >= len(ACTION_NAMES)):
            raise ValueError(f"Episode.action: expected action indices 0..{len(ACTION_NAMES) - 1}")

    @property
    def steps(self) -> int:
        return int(len(np.asarray(self.action)))

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    def meta(self) -> dict:
        return {"terrain_id": int(self.terrain_id), "instructor": self.instructor, "status": self.status,
                "steps": self.steps, "terrain_spec": self.terrain_spec, "terrain_seed": int(self.terrain_seed),
                "seed": int(self.seed), "stats": self.stats}


@dataclasses.dataclass(frozen=True)
class TraceFile:
    """A read trace file: the step table, the per-episode metadata, the extra metadata
    and the content hash it was checked against (None: a file written before hashes)."""

    table: pa.Table
    episodes: list
    metadata: dict
    digest: str | None = None


_DIGEST_KEY = "emu.trace.sha256"
_HASHED_METADATA = ("emu.trace.format", "emu.trace.version", "emu.trace.episodes", "emu.trace.extra")


def content_digest(table: pa.Table, meta: dict) -> str:
    """sha256 (hex) of a trace table's content, independent of how Parquet laid it out.

    Hashed in `TRACE_SCHEMA` order: each column's values as little-endian bytes of their
    type (fixed-size lists flattened; strings as their byte lengths, then their UTF-8
    bytes), then the format, version, episode list and extra metadata texts of `meta`
    (str -> str). Every part is prefixed by its name and length, so no two contents share
    a byte stream.
    """
    h = hashlib.sha256()

    def put(name: str, data: bytes) -> None:
        h.update(name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)

    for f in TRACE_SCHEMA:
        col = table.column(f.name)
        if pa.types.is_string(f.type):
            put(f.name + ".len", np.asarray(pc.binary_length(col).to_numpy(), "<i8").tobytes())
            put(f.name, "".join(col.to_pylist()).encode("utf-8"))
            continue
        typ = f.type.value_type if pa.types.is_fixed_size_list(f.type) else f.type
        vals = col.combine_chunks().flatten() if pa.types.is_fixed_size_list(f.type) else col
        a = np.asarray(vals.to_numpy(zero_copy_only=False), np.dtype(typ.to_pandas_dtype()).newbyteorder("<"))
        put(f.name, np.ascontiguousarray(a).tobytes())
    for k in _HASHED_METADATA:
        put(k, meta[k].encode("utf-8") if k in meta else b"\xff")  # 0xff: never UTF-8, so absent != ""
    return h.hexdigest()


def _fixed(a, n: int, typ) -> pa.Array:
    a = np.ascontiguousarray(np.asarray(a).reshape(-1, n))
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), type=typ), n)


def episodes_to_table(episodes: Sequence[Episode], extra_metadata: dict | None = None) -> pa.Table:
    """The episodes' steps as one table of `TRACE_SCHEMA`, metadata included."""
    cols: dict[str, list] = {name: [] for name in TRACE_SCHEMA.names}
    for i, e in enumerate(episodes):
        S = e.steps
        cols["episode"].append(np.full(S, i, np.int32))
        cols["terrain_id"].append(np.full(S, e.terrain_id, np.int64))
        cols["step"].append(np.arange(S, dtype=np.int32))
        cols["run"].append(np.asarray(e.run, np.int16).reshape(S))
        for name, n in (("qpos", 11), ("qvel", 10), ("pose", 3), ("next_pose", 3)):
            cols[name].append(np.asarray(e.__getattribute__(name), np.float64).reshape(S, n))
        act = np.asarray(e.action, np.int8).reshape(S)
        cols["action"].append(act)
        cols["action_name"].append([ACTION_NAMES[int(a)] for a in act])
        cols["outcome"].append(np.asarray(e.outcome, np.int8).reshape(S))
        cols["footprint"].append(np.asarray(e.footprint, np.float64).reshape(S))
        cols["goal_x"].append(np.asarray(e.goal_x, np.float64).reshape(S))
        cols["instructor"].append([e.instructor] * S)
        cols["terrain_spec"].append([e.terrain_spec] * S)
        cols["terrain_seed"].append(np.full(S, e.terrain_seed, np.int64))
        cols["seed"].append(np.full(S, e.seed, np.int64))
        cols["key"].append(np.asarray(e.key, np.uint32).reshape(S, 2))
    arrays = []
    for f in TRACE_SCHEMA:
        parts = cols[f.name]
        if pa.types.is_fixed_size_list(f.type):
            n = f.type.list_size
            data = np.concatenate(parts) if parts else np.zeros((0, n))
            arrays.append(_fixed(data, n, f.type.value_type))
        elif pa.types.is_string(f.type):
            arrays.append(pa.array([v for p in parts for v in p], type=f.type))
        else:
            data = np.concatenate(parts) if parts else np.zeros(0)
            arrays.append(pa.array(data, type=f.type))
    meta = {"emu.trace.format": TRACE_FORMAT, "emu.trace.version": str(TRACE_VERSION),
            "emu.trace.episodes": json.dumps([e.meta() for e in episodes], allow_nan=False)}
    if extra_metadata:
        meta["emu.trace.extra"] = json.dumps(extra_metadata, allow_nan=False)
    table = pa.Table.from_arrays(arrays, schema=TRACE_SCHEMA)
    return table.replace_schema_metadata({**meta, _DIGEST_KEY: content_digest(table, meta)})


def write_traces(path, episodes: Sequence[Episode], extra_metadata: dict | None = None) -> str:
    """Write episodes to a Parquet trace file atomically (`emu_mjx.files.atomic_target`)."""
    path = os.fspath(path)
    table = episodes_to_table(episodes, extra_metadata)
    with atomic_target(path) as tmp:
        pq.write_table(table, tmp)
    return path


def read_traces(path) -> TraceFile:
    """Read and validate a trace file (format name, version, columns and their types, and
    the content hash where the file has one)."""
    path = os.fspath(path)
    table, meta = read_versioned_table(path, "emu.trace", TRACE_FORMAT, TRACE_VERSION, "read_traces")
    for f in TRACE_SCHEMA:
        if f.name not in table.schema.names:
            raise FileError(path, f"read_traces: missing column {f.name!r}")
        got = table.schema.field(f.name).type
        if got != f.type:
            raise FileError(path, f"read_traces: column {f.name!r} expected {f.type}, got {got}")
    table = table.select(TRACE_SCHEMA.names)
    digest = meta.get(_DIGEST_KEY)
    if digest is not None and content_digest(table, meta) != digest:
        raise FileError(path, f"read_traces: content hash mismatch (the file is damaged; "
                         f"its metadata says sha256 {digest[:12]}...)")
    try:
        episodes = json.loads(meta.get("emu.trace.episodes", "[]"))
        extra = json.loads(meta["emu.trace.extra"]) if "emu.trace.extra" in meta else {}
    except (json.JSONDecodeError, RecursionError) as e:
        raise FileError(path, f"read_traces: episode metadata is not valid JSON: {e}") from None
    return TraceFile(table, episodes, extra, digest)


def table_to_episodes(tf: TraceFile) -> list[Episode]:
    """The episodes of a read trace file, in metadata order (arrays as numpy)."""
    t = tf.table
    eid = t.column("episode").to_numpy()

    def fixed(name, n, rows):
        col = t.column(name).combine_chunks()
        return col.flatten().to_numpy(zero_copy_only=False).reshape(-1, n)[rows]

    out = []
    for i, m in enumerate(tf.episodes):
        rows = np.nonzero(eid == i)[0]
        rows = rows[np.argsort(t.column("step").to_numpy()[rows], kind="stable")]
        col = lambda name: t.column(name).to_numpy()[rows]  # noqa: E731
        out.append(Episode(
            terrain_id=m["terrain_id"], instructor=m["instructor"], terrain_spec=m["terrain_spec"],
            terrain_seed=m["terrain_seed"], seed=m["seed"], status=m["status"],
            qpos=fixed("qpos", 11, rows), qvel=fixed("qvel", 10, rows), pose=fixed("pose", 3, rows),
            next_pose=fixed("next_pose", 3, rows), action=col("action"), outcome=col("outcome"),
            footprint=col("footprint"), run=col("run"), goal_x=col("goal_x"),
            key=fixed("key", 2, rows).astype(np.uint32), stats=m.get("stats", {})))
    return out

