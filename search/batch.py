"""Batch generation of demonstration traces: `run_batch`, the work of ``emu instruct``
(its flags: `cloning.app.instruct_commands`).

    emu instruct --terrains N --seed S --out DIR [--backend native|mjx] [--shard-size G]
                 [--pool P] [--batch-nodes K] [--max-expansions E] [--heuristic-weight W]
                 [--batch-growth G] [--max-batch-nodes C] [--terrain-kind sequence|small] [--no-progress]
                 [--ray auto|ADDRESS | --workers N | --devices all|LIST [--workers-per-device W]]
                 [--max-retries R]

--ray, --workers, --devices: the shards are computed by Ray workers or local worker
processes, one per GPU or group of cores (`search.distributed`); the folder, its checks
and every shard's bytes are those of a run in this one process.

Terrain i is ``random_sequence_specs(N, S)[i]`` (a random 3.3 m Irregular sequence;
"small" = a 0.3 m field of low random blocks with one 1 m run, for tests and smoke
runs) and its instructor key is ``instructor_key(S, i)``, so a terrain's trace does not
depend on N, the pool, the shard size or the order terrains finish in.

Batching: up to P terrains' instructors are active at once (`search.multiplexer.Multiplexer`);
each round makes one backend call holding every active search's K frontier nodes x 8
actions (teleports in a second call), so several terrains' searches advance together.
A search that has run long pops more nodes per call (`search.astar.round_nodes`: up to
--max-batch-nodes, G x its expansions so far), so the few long searches a run ends with
take few calls; the rule is part of the search's settings (the manifest's parameters).

Output, resumable: terrains are grouped into shards of G consecutive ids,
``DIR/shards/traces-{g:05d}.parquet``, beside ``DIR/manifest.json`` and the lock
``DIR/instruct.lock``; the folder, its checks of a resume (a killed run started again
with the same arguments ends with byte for byte the shards an uninterrupted run writes)
and its lock are `search.shards`'.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import tempfile
import time
from typing import TYPE_CHECKING, Iterator

from emu_mjx.terrain_specs import MAX_SEQUENCES, check_int, check_memory, size_text
from search.shards import file_sha256, folder_lock, open_folder, record, shard_groups, shard_path, write_manifest

if TYPE_CHECKING:
    from search.instructor import InstructorConfig

__all__ = ["Batch", "ShardTask", "TERRAIN_BYTES", "TERRAIN_KINDS", "check_batch_memory", "default_pool", "rollout_bytes",
           "instruct_shards", "run_batch", "terrain_specs"]

TERRAIN_KINDS = ("sequence", "small")
# Bytes a batch run holds per terrain for certain: its TerrainSpec (240 B for a flat spec,
# 276 B for a small stepfield, 1,000 B for a random sequence; tracemalloc over 2,000) and
# its shard entry (57 B).
TERRAIN_BYTES = 300


def terrain_specs(n: int, seed: int, kind: str = "sequence") -> tuple:
    """The n terrain specs of a batch (entry i does not depend on n): the random set ``kind`` of a
    registered terrain kind (`emu_mjx.draw_terrain_specs`): "sequence" (random 3.3 m Irregular
    sequences), "small" (0.3 m stepfields), or any other kind's draw (`emu_mjx.TERRAIN_KINDS`)."""
    from emu_mjx import draw_terrain_specs

    return draw_terrain_specs(kind, n, seed)


@dataclasses.dataclass(frozen=True)
class Batch:
    """One batch run's fixed settings.

    out: the run's folder (absolute); params: its parameters as the manifest records
    them; groups: shard g -> its terrain ids; specs: every terrain's TerrainSpec;
    config: the InstructorConfig; pool: searches active at once; backend_kw: extra
    arguments of the backend that change only speed (a scale-out worker's ``nthread``).
    """

    out: str
    params: dict
    groups: dict[int, list[int]]
    specs: tuple
    config: InstructorConfig
    pool: int
    backend_kw: dict = dataclasses.field(default_factory=dict)


def _check_sizes(n_terrains, seed, shard_size) -> None:
    for name, v, lo in (("terrains", n_terrains, 0), ("seed", seed, 0), ("shard_size", shard_size, 1)):
        if not (isinstance(v, int) and v >= lo):
            raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")


def default_pool(backend_name: str) -> int:
    """Searches active at once when no pool is given: 256 on MJX (one device call holds
    them all), 4 on the native backend."""
    return 256 if backend_name == "mjx" else 4


def rollout_bytes(backend_name: str) -> int:
    """Bytes one rollout of a backend call holds: its arrays (`search.astar.ROLLOUT_BYTES`),
    and on the native backend the model copy it keeps per rollout
    (`emu_mjx.sim_native.MODEL_COPY_BYTES`); the MJX backend's device memory is not counted."""
    from search.astar import ROLLOUT_BYTES

    if backend_name == "native":
        from emu_mjx.sim_native import MODEL_COPY_BYTES

        return ROLLOUT_BYTES + MODEL_COPY_BYTES
    return ROLLOUT_BYTES


def check_batch_memory(n_terrains: int, pool: int, search, backend_name: str, terrains_name: str = "terrains",
                       pool_name: str = "pool and batch_nodes") -> None:
    """Refuse, before any work, a batch run whose terrains or pool cannot fit in memory
    (`emu_mjx.terrain_specs.check_memory`: a ValueError naming ``terrains_name`` or
    ``pool_name`` with the estimate). The estimate: `TERRAIN_BYTES` per terrain, and the
    multiplexer's first backend call for the min(pool, n_terrains) searches active at once,
    each `search.astar.SearchConfig.call_nodes` nodes x 8 rollouts of `rollout_bytes` (every
    search makes that call; a long search's later calls grow up to max_batch_nodes nodes)."""
    terrains = n_terrains * TERRAIN_BYTES
    check_memory(terrains_name, terrains, f"{n_terrains} terrains ({TERRAIN_BYTES} B each at least)")
    active, n, each = min(pool, n_terrains), search.call_nodes(), rollout_bytes(backend_name)
    check_memory(pool_name, terrains + active * n * 8 * each,
                 f"{active} searches at once (one backend call of {active} x {n} nodes x 8 rollouts of "
                 f"{size_text(each)} on the {backend_name} backend) beside the terrains")


def _summarise(out: str, n_groups: int) -> dict:
    """Totals over every shard present (read from the files, the source of truth)."""
    from search.instructor import footprint_mask
    from search.traces import read_traces

    s = {"terrains": 0, "solved": 0, "steps": 0, "examples_0.5_1m": 0, "expansions": 0, "rollouts": 0, "shards": 0}
    for g in range(n_groups):
        p = shard_path(out, g)
        if not os.path.exists(p):
            continue
        tf = read_traces(p)
        s["shards"] += 1
        s["steps"] += tf.table.num_rows
        s["examples_0.5_1m"] += int(footprint_mask(tf.table.column("footprint").to_numpy()).sum())
        for e in tf.episodes:
            s["terrains"] += 1
            s["solved"] += e["status"] == "solved"
            s["expansions"] += int(e["stats"].get("expansions", 0))
            s["rollouts"] += int(e["stats"].get("rollouts", 0))
    return s


def _progress_line(session: dict, mux, n_todo: int, elapsed: float) -> str:
    rate = 60.0 * session["steps"] / max(elapsed, 1e-9)
    return (f"instruct: {elapsed:.0f} s, terrains {session['terrains']}/{n_todo} finished ({len(mux)} searching), "
            f"steps {session['steps']} ({rate:.0f}/min), rollouts {mux.rollouts} ({mux.rollouts / max(elapsed, 1e-9):.0f}/s) "
            f"in {mux.backend_calls} calls, {100 * mux.backend_s / max(elapsed, 1e-9):.0f} % of the time in the backend")


def _bank(batch: Batch, done: dict[int, dict], buffers: dict, session: dict, bar, tid: int, episode) -> int | None:
    """Count one terrain's finished episode; write its shard (and the manifest) once
    every terrain of the shard is in. Returns the shard's number if it was written."""
    from search.traces import read_traces, write_traces

    session["expansions"] += episode.stats["expansions"]
    session["rollouts"] += episode.stats["rollouts"]
    session["terrains"] += 1
    session["steps"] += episode.steps
    g = (tid - batch.params.get("first_terrain", 0)) // batch.params["shard_size"]
    buffers.setdefault(g, {})[tid] = episode
    if bar is not None:
        bar.update(1)
        bar.set_postfix(expansions=session["expansions"], rollouts=session["rollouts"])
    if len(buffers[g]) == len(batch.groups[g]):
        buf = buffers.pop(g)
        eps = [buf[i] for i in batch.groups[g]]
        path = write_traces(shard_path(batch.out, g), eps,
                            {"params": batch.params, "shard": g, "terrain_ids": batch.groups[g]})
        done[g] = record(batch.out, g, batch.groups[g], file_sha256(path), read_traces(path).digest)  # read back
        write_manifest(batch.out, batch.params, done, False)
        return g
    return None


def instruct_shards(batch: Batch, todo: list[int], done: dict[int, dict], session: dict, progress: bool,
                    progress_every: float) -> Iterator[int]:
    """Run the instructor over the terrains `todo`, up to `batch.pool` at once, banking each
    as it finishes; adds this session's counters (and backend time, s) to `session`.
    A generator: yields each shard's number once its file is written (a scale-out worker,
    `ShardTask`, streams the shards from it).

    batch: the run; todo: terrain ids, whole shards of `batch.groups`; done: shard g ->
    manifest entry (`search.shards.record`), the shards written are added; progress: a
    tqdm bar, else a line of counters every `progress_every` s (0: none)."""
    import emu_mjx
    from emu_mjx.terrain import build_terrain
    from search.instructor import instruct, instructor_key
    from search.multiplexer import Multiplexer

    terrains = [build_terrain(batch.specs[i]) for i in todo]
    local = {tid: k for k, tid in enumerate(todo)}
    backend = emu_mjx.make_backend(batch.params["backend"], terrains, **batch.backend_kw)
    mux = Multiplexer(backend, min_batch=1024)  # see Multiplexer: fewer MJX compilations
    buffers: dict[int, dict] = {}
    queue = list(todo)
    bar, t_run, t_log = None, time.perf_counter(), time.perf_counter()
    if progress:
        from tqdm import tqdm

        n = batch.params["terrains"]
        bar = tqdm(total=n, initial=n - len(todo), unit="terrain", desc="instruct", file=sys.stderr)
    while queue or len(mux):
        while queue and len(mux) < batch.pool:
            tid = queue.pop(0)
            mux.add(tid, instruct(local[tid], terrains[local[tid]], instructor_key(batch.params["seed"], tid),
                                  batch.config, terrain_id=tid, seed=batch.params["seed"]))
        if not len(mux) and not mux.finished:  # the watchdog: a round that advances nothing would spin for ever
            raise RuntimeError(f"instruct: no search active while {len(queue)} terrains wait (pool {batch.pool})")
        mux.step()
        for tid in sorted(mux.finished):
            g = _bank(batch, done, buffers, session, bar, tid, mux.finished.pop(tid))
            if g is not None:
                yield g
        if bar is None and progress_every and time.perf_counter() - t_log >= progress_every:
            t_log = time.perf_counter()
            print(_progress_line(session, mux, len(todo), t_log - t_run), file=sys.stderr, flush=True)
    session["backend_calls"] = mux.backend_calls
    session["backend_s"] = round(mux.backend_s, 3)
    session["run_s"] = round(time.perf_counter() - t_run, 3)
    if bar is not None:
        bar.close()


class ShardTask:
    """The worker side of a scaled-out batch run (`search.distributed.scatter`): whole
    shards with the single-process code (`instruct_shards`). batch: the run's `Batch` as a
    dict of its fields (so that it unpickles whatever module the driver ran as __main__;
    its folder is not used: the shards are written into a temporary folder of this
    worker, ``<tmp>/{search.distributed.TMP_PREFIX}<pid>-*``, and sent as bytes)."""

    def __init__(self, batch: dict):
        self.batch = Batch(**batch)

    def run(self, shards: list[int]) -> Iterator[tuple]:
        """Yields ("part", g, file bytes, counters of g) as each shard of `shards` is
        written (counters: terrains, steps, expansions, rollouts, busy_s), then ("end",
        backend counters of the chunk)."""
        from search.distributed import COUNTERS, TMP_PREFIX

        tmp = tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-")
        try:
            batch = dataclasses.replace(self.batch, out=tmp)
            session = {"expansions": 0, "rollouts": 0, "backend_calls": 0, "terrains": 0, "steps": 0}
            last, t = dict(session), time.perf_counter()
            for g in instruct_shards(batch, [i for g in shards for i in batch.groups[g]], {}, session, False, 0):
                with open(shard_path(tmp, g), "rb") as f:
                    data = f.read()
                os.remove(shard_path(tmp, g))
                now = time.perf_counter()
                counters = {k: session[k] - last[k] for k in COUNTERS} | {"busy_s": now - t}
                last, t = dict(session), now
                yield "part", g, data, counters
            yield "end", {k: session.get(k, 0) for k in ("backend_calls", "backend_s")}
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


def run_batch(out: str, n_terrains: int, seed: int, backend_name: str = "native", shard_size: int = 8,
              pool: int | None = None, config=None, terrain_kind: str = "sequence", progress: bool = True,
              progress_every: float = 30.0, first_terrain: int = 0, scale=None) -> dict:
    """Run the instructor over n_terrains random terrains into `out` (resumable; the
    checks of a resume and the folder's lock: `search.shards`).

    first_terrain: the run covers terrain ids first_terrain .. first_terrain + n_terrains - 1
    of the seed's family (more demonstrations beside an earlier run's, e.g. DAgger's "more
    data alone" comparison); each terrain's trace is the one a run from 0 would write.

    Without a progress bar, a line of counters goes to stderr every `progress_every` s
    (0: none): terrains finished, their steps, rollouts, and the share of wall time spent
    inside backend calls.

    scale: a `search.distributed.Scale` hands the shards to Ray workers or to local worker
    processes (the same shard files, manifest, checks and lock; None: this process).

    Returns the summary dict (terrains, solved, steps, examples with a 0.5-1 m footprint,
    expansions, rollouts over all shards; wall_s and this session's numbers).
    """
    from search.instructor import InstructorConfig

    config = config or InstructorConfig()
    _check_sizes(n_terrains, seed, shard_size)
    if not (isinstance(first_terrain, int) and first_terrain >= 0):
        raise ValueError(f"first_terrain: expected an integer >= 0, got {first_terrain!r}")
    if pool is not None:
        check_int(pool, "pool", minimum=1)
    pool = pool or default_pool(backend_name)
    check_batch_memory(first_terrain + n_terrains, pool, config.search, backend_name)
    check_int(n_terrains, "terrains", minimum=0, maximum=MAX_SEQUENCES - first_terrain)
    t_start = time.perf_counter()
    params = {"terrains": n_terrains, "seed": seed, "backend": backend_name, "shard_size": shard_size,
              "terrain_kind": terrain_kind, "instructor": config.to_dict(),
              **({"first_terrain": first_terrain} if first_terrain else {})}  # absent at 0: older runs match
    out = os.path.abspath(out)
    groups = shard_groups(n_terrains, shard_size, first_terrain)
    specs = terrain_specs(first_terrain + n_terrains, seed, terrain_kind)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"out: {out!r} exists and is not a folder")
    os.makedirs(out, exist_ok=True)
    with folder_lock(out):
        done = open_folder(out, params, groups)
        batch = Batch(out, params, groups, specs, config, pool)
        write_manifest(batch.out, batch.params, done, False)
        session = {"expansions": 0, "rollouts": 0, "backend_calls": 0, "terrains": 0, "steps": 0}
        todo = [i for g in groups if g not in done for i in groups[g]]
        if todo and scale is not None:
            from search.distributed import scatter

            scatter(batch, [g for g in groups if g not in done], done, session, progress, progress_every, scale,
                    f"{__name__}:ShardTask")
        elif todo:
            for _ in instruct_shards(batch, todo, done, session, progress, progress_every):
                pass
        summary = _summarise(out, len(groups))
        summary.update(wall_s=round(time.perf_counter() - t_start, 3), session=session, backend=backend_name)
        write_manifest(out, params, done, len(done) == len(groups), summary)
    return summary

