"""Batch generation of demonstration traces: ``emu instruct`` (also ``python -m search.batch``).

    emu instruct --terrains N --seed S --out DIR [--backend native|mjx] [--shard-size G]
                 [--pool P] [--batch-nodes K] [--max-expansions E] [--heuristic-weight W]
                 [--terrain-kind sequence|small]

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
import glob
import json
import os
import sys
import time

import numpy as np

__all__ = ["instruct_main", "run_batch", "terrain_specs", "MANIFEST_FORMAT"]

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


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _shard_path(out: str, g: int) -> str:
    return os.path.join(out, "shards", f"traces-{g:05d}.parquet")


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
    import emu_mjx
    from emu_mjx.terrain import build_terrain
    from search.astar import Multiplexer
    from search.instructor import InstructorConfig, instruct, instructor_key
    from search.traces import read_traces, write_traces

    config = config or InstructorConfig()
    for name, v, lo in (("terrains", n_terrains, 0), ("seed", seed, 0), ("shard_size", shard_size, 1)):
        if not (isinstance(v, int) and v >= lo):
            raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")
    pool = int(pool or (256 if backend_name == "mjx" else 4))
    t_start = time.perf_counter()
    out = os.path.abspath(out)
    os.makedirs(os.path.join(out, "shards"), exist_ok=True)
    for stray in glob.glob(os.path.join(out, "shards", ".*.tmp.*")) + glob.glob(os.path.join(out, "*.tmp.*")):
        os.remove(stray)  # a killed run's half-written file
    params = {"terrains": n_terrains, "seed": seed, "backend": backend_name, "shard_size": shard_size,
              "terrain_kind": terrain_kind, "instructor": config.to_dict()}
    mpath = os.path.join(out, "manifest.json")
    if os.path.exists(mpath):
        with open(mpath) as f:
            old = json.load(f)
        if old.get("params") != params:
            raise ValueError(f"out: {out!r} holds a run with other parameters {old.get('params')}; "
                             f"expected {params} (use a new --out to start another run)")
    n_groups = (n_terrains + shard_size - 1) // shard_size
    groups = {g: list(range(g * shard_size, min((g + 1) * shard_size, n_terrains))) for g in range(n_groups)}
    done = set()
    for g in range(n_groups):
        p = _shard_path(out, g)
        if os.path.exists(p):
            try:
                ids = [e["terrain_id"] for e in read_traces(p).episodes]
            except ValueError:
                ids = None
            if ids == groups[g]:
                done.add(g)
            else:
                os.remove(p)  # not this run's shard: redo it
    todo = [i for g in range(n_groups) if g not in done for i in groups[g]]
    specs = terrain_specs(n_terrains, seed, terrain_kind)

    def manifest(complete: bool, summary=None):
        shards = [{"file": os.path.relpath(_shard_path(out, g), out), "terrain_ids": groups[g]}
                  for g in range(n_groups) if g in done]
        _write_json(mpath, {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "params": params,
                            "shards": shards, "complete": complete, "summary": summary})

    manifest(False)
    session = {"expansions": 0, "rollouts": 0, "backend_calls": 0, "terrains": 0, "steps": 0}
    if todo:
        terrains = [build_terrain(specs[i]) for i in todo]
        local = {tid: k for k, tid in enumerate(todo)}
        backend = emu_mjx.make_backend(backend_name, terrains)
        mux = Multiplexer(backend, min_batch=1024)  # see Multiplexer: fewer MJX compilations
        buffers: dict[int, dict] = {}
        queue = list(todo)
        bar, t_run, t_log = None, time.perf_counter(), time.perf_counter()
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_terrains, initial=n_terrains - len(todo), unit="terrain", desc="instruct",
                       file=sys.stderr)
        while queue or len(mux):
            while queue and len(mux) < pool:
                tid = queue.pop(0)
                mux.add(tid, instruct(local[tid], terrains[local[tid]], instructor_key(seed, tid), config))
            if len(mux):
                mux.step()
            for tid in sorted(mux.finished):
                demo = mux.finished.pop(tid)
                st = demo.stats()
                session["expansions"] += st["expansions"]
                session["rollouts"] += st["rollouts"]
                session["terrains"] += 1
                session["steps"] += len(demo.action)
                g = tid // shard_size
                buffers.setdefault(g, {})[tid] = demo.to_episode(tid, specs[tid].to_json(), specs[tid].seed, seed)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(expansions=session["expansions"], rollouts=session["rollouts"])
                if len(buffers[g]) == len(groups[g]):
                    buf = buffers.pop(g)
                    eps = [buf[i] for i in groups[g]]
                    write_traces(_shard_path(out, g), eps, {"params": params, "shard": g})
                    done.add(g)
                    manifest(False)
            if bar is None and progress_every and time.perf_counter() - t_log >= progress_every:
                t_log = time.perf_counter()
                print(_progress_line(session, mux, len(todo), t_log - t_run), file=sys.stderr, flush=True)
        session["backend_calls"] = mux.backend_calls
        session["backend_s"] = round(mux.backend_s, 3)
        session["run_s"] = round(time.perf_counter() - t_run, 3)
        if bar is not None:
            bar.close()
    summary = _summarise(out, n_groups)
    summary.update(wall_s=round(time.perf_counter() - t_start, 3), session=session, backend=backend_name)
    manifest(len(done) == n_groups, summary)
    return summary


def instruct_main(argv=None) -> int:
    """`emu instruct` command body; returns the exit status."""
    p = argparse.ArgumentParser(prog="emu instruct", description="Run the autonomous instructor over random "
                                "stepfield sequences and write demonstration traces (resumable).")
    p.add_argument("--terrains", type=int, required=True, help="number of random terrains")
    p.add_argument("--seed", type=int, required=True, help="seed of the terrains and the searches")
    p.add_argument("--out", required=True, help="output folder (manifest.json, shards/)")
    p.add_argument("--backend", choices=("native", "mjx"), default="native")
    p.add_argument("--shard-size", type=int, default=8, help="terrains per shard file (default 8)")
    p.add_argument("--pool", type=int, default=None, help="terrains searched together (native 4, mjx 256)")
    p.add_argument("--batch-nodes", type=int, default=None, help="K frontier nodes per search per call")
    p.add_argument("--max-expansions", type=int, default=None, help="node budget of one 1 m search")
    p.add_argument("--heuristic-weight", type=float, default=None,
                   help="w of weighted A* (f = g + w h; path cost <= w x optimal); default 1 = optimal A*")
    p.add_argument("--terrain-kind", choices=TERRAIN_KINDS, default="sequence")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    from search.astar import SearchConfig
    from search.instructor import InstructorConfig

    kw = {}
    if a.batch_nodes is not None:
        kw["batch_nodes"] = a.batch_nodes
    if a.max_expansions is not None:
        kw["max_expansions"] = a.max_expansions
    if a.heuristic_weight is not None:
        kw["heuristic_weight"] = a.heuristic_weight
    try:
        cfg = InstructorConfig(search=SearchConfig(**kw))
        s = run_batch(a.out, a.terrains, a.seed, a.backend, a.shard_size, a.pool, cfg, a.terrain_kind,
                      progress=not a.no_progress)
    except ValueError as e:
        print(f"emu instruct: error: {e}", file=sys.stderr)
        return 2
    print(f"terrains solved {s['solved']}/{s['terrains']}, nodes expanded {s['expansions']}, "
          f"rollouts {s['rollouts']}, steps {s['steps']} ({s['examples_0.5_1m']} with a 0.5-1 m footprint), "
          f"wall time {s['wall_s']:.1f} s (this session: {s['session']['terrains']} terrains)")
    return 0


if __name__ == "__main__":
    sys.exit(instruct_main())
