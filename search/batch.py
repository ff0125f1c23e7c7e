"""Batch generation of demonstration traces: ``emu instruct`` (also ``python -m search.batch``).

    emu instruct --terrains N --seed S --out DIR [--backend native|mjx] [--shard-size G]
                 [--pool P] [--batch-nodes K] [--max-expansions E] [--heuristic-weight W]
                 [--terrain-kind sequence|small] [--no-progress]

Terrain i is ``random_sequence_specs(N, S)[i]`` (a random 3.3 m Irregular sequence;
"small" = a 0.3 m field of low random blocks with one 1 m run, for tests and smoke
runs) and its instructor key is ``instructor_key(S, i)``, so a terrain's trace does not
depend on N, the pool, the shard size or the order terrains finish in.

Batching: up to P terrains' instructors are active at once (`search.astar.Multiplexer`);
each round makes one backend call holding every active search's K frontier nodes x 8
actions (teleports in a second call), so several terrains' searches advance together.

Output, resumable: terrains are grouped into shards of G consecutive ids,
``DIR/shards/traces-{g:05d}.parquet`` (format: `search.traces`; an unsolved terrain is
present too, its status in the file's episode list). A shard is written under a
temporary name and renamed once all its terrains are done; ``DIR/manifest.json`` (the
run's parameters, the shards, the summary) is rewritten the same way after every shard.
Killed at any moment (kill -9) and started again with the same arguments, the command
skips the shards present, deletes stray temporary files, redoes the rest and ends with
every terrain's trace present exactly once; different arguments on the same DIR are an
error.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import sys
import time
from typing import TYPE_CHECKING

import numpy as np

from emu_mjx.commands import BACKENDS, HelpFormatter
from emu_mjx.files import atomic_write_json

if TYPE_CHECKING:
    from search.instructor import InstructorConfig

__all__ = ["add_instruct_arguments", "run_instruct", "run_batch", "terrain_specs", "MANIFEST_FORMAT"]

MANIFEST_FORMAT = "emu-instruct-manifest"
MANIFEST_VERSION = 1
TERRAIN_KINDS = ("sequence", "small")


def terrain_specs(n: int, seed: int, kind: str = "sequence") -> tuple:
    """The n terrain specs of a batch (entry i does not depend on n)."""
    from emu_mjx.terrain import random_sequence_specs, stepfield_spec

    if kind == "sequence":
        return random_sequence_specs(n, seed)
    if kind == "small":
        seeds = [int(c.generate_state(1, np.uint64)[0]) & (2**63 - 1) for c in np.random.SeedSequence(seed).spawn(n)]
        return tuple(stepfield_spec(nx=3, ny=11, levels=2, seed=s, flat_after=0.4) for s in seeds)
    raise ValueError(f"terrain_kind: expected one of {TERRAIN_KINDS}, got {kind!r}")


def _shard_path(out: str, g: int) -> str:
    return os.path.join(out, "shards", f"traces-{g:05d}.parquet")


@dataclasses.dataclass(frozen=True)
class _Batch:
    """One batch run's fixed settings.

    out: the run's folder (absolute); params: its parameters as the manifest records
    them; groups: shard g -> its terrain ids; specs: every terrain's TerrainSpec;
    config: the InstructorConfig; pool: searches active at once.
    """

    out: str
    params: dict
    groups: dict[int, list[int]]
    specs: tuple
    config: InstructorConfig
    pool: int


def _check_sizes(n_terrains, seed, shard_size) -> None:
    for name, v, lo in (("terrains", n_terrains, 0), ("seed", seed, 0), ("shard_size", shard_size, 1)):
        if not (isinstance(v, int) and v >= lo):
            raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")


def _open_folder(out: str, params: dict) -> str:
    """Make `out`/shards, delete a killed run's half-written files and refuse a folder that
    holds a run with other parameters; returns `out` as an absolute path."""
    out = os.path.abspath(out)
    os.makedirs(os.path.join(out, "shards"), exist_ok=True)
    strays = [os.path.join(out, "shards", ".*.tmp.*"), os.path.join(out, ".*.tmp.*"), os.path.join(out, "*.tmp.*")]
    for stray in [p for pattern in strays for p in glob.glob(pattern)]:
        os.remove(stray)  # a killed run's half-written file
    mpath = os.path.join(out, "manifest.json")
    if os.path.exists(mpath):
        with open(mpath) as f:
            old = json.load(f)
        if old.get("params") != params:
            raise ValueError(f"out: {out!r} holds a run with other parameters {old.get('params')}; "
                             f"expected {params} (use a new --out to start another run)")
    return out


def _shard_groups(n_terrains: int, shard_size: int) -> dict[int, list[int]]:
    """Shard g -> its terrain ids g*G .. g*G+G-1 (the last shard may hold fewer)."""
    n_groups = (n_terrains + shard_size - 1) // shard_size
    return {g: list(range(g * shard_size, min((g + 1) * shard_size, n_terrains))) for g in range(n_groups)}


def _shards_present(out: str, groups: dict[int, list[int]]) -> set[int]:
    """The shards already written with exactly their terrains; any other shard file is deleted."""
    from search.traces import read_traces

    done = set()
    for g, ids_expected in groups.items():
        p = _shard_path(out, g)
        if os.path.exists(p):
            try:
                ids = [e["terrain_id"] for e in read_traces(p).episodes]
            except ValueError:
                ids = None
            if ids == ids_expected:
                done.add(g)
            else:
                os.remove(p)  # not this run's shard: redo it
    return done


def _write_manifest(batch: _Batch, done: set[int], complete: bool, summary: dict | None = None) -> None:
    shards = [{"file": os.path.relpath(_shard_path(batch.out, g), batch.out), "terrain_ids": batch.groups[g]}
              for g in batch.groups if g in done]
    atomic_write_json(os.path.join(batch.out, "manifest.json"),
                      {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "params": batch.params,
                       "shards": shards, "complete": complete, "summary": summary})


def _summarise(out: str, n_groups: int) -> dict:
    """Totals over every shard present (read from the files, the source of truth)."""
    from search.instructor import footprint_mask
    from search.traces import read_traces

    s = {"terrains": 0, "solved": 0, "steps": 0, "examples_0.5_1m": 0, "expansions": 0, "rollouts": 0, "shards": 0}
    for g in range(n_groups):
        p = _shard_path(out, g)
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


def _bank(batch: _Batch, done: set[int], buffers: dict, session: dict, bar, tid: int, demo) -> None:
    """Count one terrain's finished demonstration; write its shard (and the manifest) once
    every terrain of the shard is in."""
    from search.traces import write_traces

    st = demo.stats()
    session["expansions"] += st["expansions"]
    session["rollouts"] += st["rollouts"]
    session["terrains"] += 1
    session["steps"] += len(demo.action)
    g = tid // batch.params["shard_size"]
    spec = batch.specs[tid]
    buffers.setdefault(g, {})[tid] = demo.to_episode(tid, spec.to_json(), spec.seed, batch.params["seed"])
    if bar is not None:
        bar.update(1)
        bar.set_postfix(expansions=session["expansions"], rollouts=session["rollouts"])
    if len(buffers[g]) == len(batch.groups[g]):
        buf = buffers.pop(g)
        eps = [buf[i] for i in batch.groups[g]]
        write_traces(_shard_path(batch.out, g), eps, {"params": batch.params, "shard": g})
        done.add(g)
        _write_manifest(batch, done, False)


def _instruct(batch: _Batch, todo: list[int], done: set[int], session: dict, progress: bool,
              progress_every: float) -> None:
    """Run the instructor over the terrains `todo`, up to `batch.pool` at once, banking each
    as it finishes; adds this session's counters (and backend time, s) to `session`."""
    import emu_mjx
    from emu_mjx.terrain import build_terrain
    from search.astar import Multiplexer
    from search.instructor import instruct, instructor_key

    terrains = [build_terrain(batch.specs[i]) for i in todo]
    local = {tid: k for k, tid in enumerate(todo)}
    backend = emu_mjx.make_backend(batch.params["backend"], terrains)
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
                                  batch.config))
        if len(mux):
            mux.step()
        for tid in sorted(mux.finished):
            _bank(batch, done, buffers, session, bar, tid, mux.finished.pop(tid))
        if bar is None and progress_every and time.perf_counter() - t_log >= progress_every:
            t_log = time.perf_counter()
            print(_progress_line(session, mux, len(todo), t_log - t_run), file=sys.stderr, flush=True)
    session["backend_calls"] = mux.backend_calls
    session["backend_s"] = round(mux.backend_s, 3)
    session["run_s"] = round(time.perf_counter() - t_run, 3)
    if bar is not None:
        bar.close()


def run_batch(out: str, n_terrains: int, seed: int, backend_name: str = "native", shard_size: int = 8,
              pool: int | None = None, config=None, terrain_kind: str = "sequence", progress: bool = True,
              progress_every: float = 30.0) -> dict:
    """Run the instructor over n_terrains random terrains into `out` (resumable).

    Without a progress bar, a line of counters goes to stderr every `progress_every` s
    (0: none): terrains finished, their steps, rollouts, and the share of wall time spent
    inside backend calls.

    Returns the summary dict (terrains, solved, steps, examples with a 0.5-1 m footprint,
    expansions, rollouts over all shards; wall_s and this session's numbers).
    """
    from search.instructor import InstructorConfig

    config = config or InstructorConfig()
    _check_sizes(n_terrains, seed, shard_size)
    pool = int(pool or (256 if backend_name == "mjx" else 4))
    t_start = time.perf_counter()
    params = {"terrains": n_terrains, "seed": seed, "backend": backend_name, "shard_size": shard_size,
              "terrain_kind": terrain_kind, "instructor": config.to_dict()}
    out = _open_folder(out, params)
    groups = _shard_groups(n_terrains, shard_size)
    done = _shards_present(out, groups)
    todo = [i for g in groups if g not in done for i in groups[g]]
    batch = _Batch(out, params, groups, terrain_specs(n_terrains, seed, terrain_kind), config, pool)
    _write_manifest(batch, done, False)
    session = {"expansions": 0, "rollouts": 0, "backend_calls": 0, "terrains": 0, "steps": 0}
    if todo:
        _instruct(batch, todo, done, session, progress, progress_every)
    summary = _summarise(out, len(groups))
    summary.update(wall_s=round(time.perf_counter() - t_start, 3), session=session, backend=backend_name)
    _write_manifest(batch, done, len(done) == len(groups), summary)
    return summary


def add_instruct_arguments(parser: argparse.ArgumentParser) -> None:
    """`emu instruct` flags (defaults of the search from `SearchConfig`)."""
    from search.astar import SearchConfig

    search = SearchConfig()
    parser.add_argument("--terrains", type=int, required=True, help="random terrains to demonstrate on")
    parser.add_argument("--seed", type=int, required=True, help="seed of the terrains and the searches")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (manifest.json, shards/)")
    parser.add_argument("--backend", choices=BACKENDS, default="native",
                        help="physics backend: native (MuJoCo C, CPU) or mjx (JAX, GPU)")
    parser.add_argument("--shard-size", type=int, default=8, help="terrains per shard file")
    parser.add_argument("--pool", type=int, default=None,
                        help="terrains searched together; changes only speed (default: native 4, mjx 256)")
    parser.add_argument("--batch-nodes", type=int, default=search.batch_nodes,
                        help="K, frontier nodes per search per backend call")
    parser.add_argument("--max-expansions", type=int, default=search.max_expansions,
                        help="node budget of one 1 m search")
    parser.add_argument("--heuristic-weight", type=float, default=search.heuristic_weight,
                        help="w of weighted A* (f = g + w h; path cost <= w x optimal; 1 = optimal A*)")
    parser.add_argument("--terrain-kind", choices=TERRAIN_KINDS, default="sequence",
                        help="sequence: random 3.3 m Irregular sequences; small: 0.3 m fields of low blocks (tests)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar; a line of counters to stderr every 30 s instead")


def run_instruct(args: argparse.Namespace) -> int:
    """`emu instruct`: `run_batch` from the flags, then one line of totals; 2 on bad input."""
    from search.astar import SearchConfig
    from search.instructor import InstructorConfig

    try:
        cfg = InstructorConfig(search=SearchConfig(batch_nodes=args.batch_nodes, max_expansions=args.max_expansions,
                                                   heuristic_weight=args.heuristic_weight))
        s = run_batch(args.out, args.terrains, args.seed, args.backend, args.shard_size, args.pool, cfg,
                      args.terrain_kind, progress=not args.no_progress)
    except ValueError as e:
        print(f"emu instruct: error: {e}", file=sys.stderr)
        return 2
    print(f"terrains solved {s['solved']}/{s['terrains']}, nodes expanded {s['expansions']}, "
          f"rollouts {s['rollouts']}, steps {s['steps']} ({s['examples_0.5_1m']} with a 0.5-1 m footprint), "
          f"wall time {s['wall_s']:.1f} s (this session: {s['session']['terrains']} terrains)")
    return 0


if __name__ == "__main__":  # the same command without the `emu` tree (benchmarks/device_run.sh)
    _parser = argparse.ArgumentParser(prog="python -m search.batch", description=__doc__.splitlines()[0],
                                      formatter_class=HelpFormatter)
    add_instruct_arguments(_parser)
    sys.exit(run_instruct(_parser.parse_args()))
