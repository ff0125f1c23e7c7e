"""Batch generation of demonstration traces: ``emu instruct`` (also ``python -m search.batch``).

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

Batching: up to P terrains' instructors are active at once (`search.astar.Multiplexer`);
each round makes one backend call holding every active search's K frontier nodes x 8
actions (teleports in a second call), so several terrains' searches advance together.
A search that has run long pops more nodes per call (`search.astar.round_nodes`: up to
--max-batch-nodes, G x its expansions so far), so the few long searches a run ends with
take few calls; the rule is part of the search's settings (the manifest's parameters).

Output, resumable: terrains are grouped into shards of G consecutive ids,
``DIR/shards/traces-{g:05d}.parquet`` (format: `search.traces`; an unsolved terrain is
present too, its status in the file's episode list). A shard is written under a
temporary name and renamed once all its terrains are done; ``DIR/manifest.json`` (the
run's parameters, the shards, the summary) is rewritten the same way after every shard.
Killed at any moment (kill -9) and started again with the same arguments, the command
keeps the shards that pass the checks below, deletes stray temporary files, redoes the
rest and ends with every terrain's trace present exactly once, byte for byte the shards
an uninterrupted run writes.

Integrity of a resume:

* Each shard carries the run's parameters, its shard number and terrain ids (its
  ``emu.trace.extra`` metadata) and a content hash of everything in it
  (``emu.trace.sha256``, `search.traces.content_digest`); the manifest lists each
  shard's file sha256 and content hash. A resume keeps a shard only if it reads, its
  content hash matches its data, its parameters, number and terrain ids are this run's,
  and (where the manifest lists it) its bytes have the manifest's sha256; any other
  shard is deleted and redone, with one line on stderr saying why. Shards written
  before these checks existed (no content hash) are redone the same way.
* A missing manifest is rebuilt only from shards whose parameters are this run's; a
  folder whose manifest, or (without a manifest) any of whose shards, records other
  parameters is refused before anything is changed, and the error names the differing
  parameters (old -> new). A manifest that is not valid JSON is an error naming the
  file (delete it to have it rebuilt from the shards).
* ``DIR/instruct.lock`` (created exclusively, holding the PID, start time and host of
  the run) keeps a second run off the folder while one is active: the second gets an
  error naming the PID. A lock left by a run that was killed (its PID gone, or reused
  by another process) is taken over with one line on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import glob
import hashlib
import json
import os
import re
import socket
import sys
import time
from typing import TYPE_CHECKING, Iterator

import numpy as np

from emu_mjx.commands import BACKENDS, HelpFormatter
from emu_mjx.files import FILE_MODE, atomic_write_json

if TYPE_CHECKING:
    from search.instructor import InstructorConfig

__all__ = ["add_instruct_arguments", "run_instruct", "run_batch", "terrain_specs", "param_diff", "MANIFEST_FORMAT",
           "LOCK_NAME"]

MANIFEST_FORMAT = "emu-instruct-manifest"
MANIFEST_VERSION = 2  # 2: shards listed with sha256 and content hash; 1 is still read (its shards are redone)
LOCK_NAME = "instruct.lock"
TERRAIN_KINDS = ("sequence", "small")
_SHARD_RE = re.compile(r"^traces-(\d{5,})\.parquet$")
_ABSENT = object()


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


def _say(line: str) -> None:
    print(f"instruct: {line}", file=sys.stderr, flush=True)


def _one_line(text: str, n: int = 200) -> str:
    t = " ".join(str(text).split())
    return t if len(t) <= n else t[:n - 3] + "..."


@dataclasses.dataclass(frozen=True)
class _Batch:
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


# --------------------------------------------------------------------------------------
# Parameters, manifest, lock
# --------------------------------------------------------------------------------------


def _flat(d: dict, prefix: str = "") -> dict:
    """A nested dict as {dotted key: leaf value}, in the dict's order."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _short(v, n: int = 40) -> str:
    t = "(none)" if v is _ABSENT else json.dumps(v, default=str)
    return t if len(t) <= n else t[:n - 3] + "..."


def param_diff(old, new: dict) -> str:
    """'key: old -> new' for each differing parameter (nested keys dotted, values
    shortened to 40 characters, "(none)" for a key one side lacks), comma-separated."""
    if not isinstance(old, dict):
        return f"params: {_short(old)} -> {_short(new)}"
    a, b = _flat(old), _flat(new)
    keys = list(b) + [k for k in a if k not in b]
    return ", ".join(f"{k}: {_short(a.get(k, _ABSENT))} -> {_short(b.get(k, _ABSENT))}"
                     for k in keys if a.get(k, _ABSENT) != b.get(k, _ABSENT))


def _read_manifest(out: str) -> dict | None:
    """DIR/manifest.json, or None if there is none; a ValueError naming the file if it is
    unreadable, not JSON (e.g. truncated) or not an instruct manifest."""
    path = os.path.join(out, "manifest.json")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise ValueError(f"manifest: cannot read {path!r}: {e.strerror}") from None
    try:
        m = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"manifest: {path!r} is not valid JSON ({_one_line(e, 80)}); delete it to have it "
                         "rebuilt from the shards") from None
    if not (isinstance(m, dict) and m.get("format") == MANIFEST_FORMAT and m.get("version") in (1, MANIFEST_VERSION)
            and isinstance(m.get("params"), dict) and isinstance(m.get("shards", []), list)):
        raise ValueError(f"manifest: {path!r} is not an {MANIFEST_FORMAT} (version 1 or {MANIFEST_VERSION}) file; "
                         "delete it to have it rebuilt from the shards")
    return m


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """(state letter, start time in clock ticks since boot) of a process from /proc; None
    where /proc cannot tell (no such process, or not Linux)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return fields[0], fields[19]
    except (OSError, IndexError):
        return None


def _lock_owner(pid: int) -> dict:
    st = _proc_stat(pid)
    return {"pid": pid, "start": st[1] if st else None, "host": socket.gethostname()}


def _holder_alive(holder: dict) -> bool:
    """Whether the run that wrote a lock may still be running (False: its PID is gone, a
    zombie, or now another process; a lock of another host counts as alive)."""
    pid = holder.get("pid")
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    if holder.get("host") != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    st = _proc_stat(pid)
    if st is None:
        return True
    return st[0] not in ("Z", "X") and holder.get("start") in (None, st[1])


def _read_lock(path: str) -> dict:
    try:
        with open(path) as f:
            holder = json.loads(f.read())
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _take_lock(path: str, me: dict) -> None:
    """Create the lock file exclusively (O_EXCL), taking over a stale one."""
    for _ in range(3):
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
        except FileExistsError:
            holder = _read_lock(path)
            if _holder_alive(holder):
                raise ValueError(f"out: {os.path.dirname(path)!r} is in use by another emu instruct (pid "
                                 f"{holder.get('pid')} on {holder.get('host')}); wait for it to end, or delete "
                                 f"{path!r} if no run is active") from None
            _say(f"taking over the lock {path!r} of a run that is gone (pid {holder.get('pid')})")
            with contextlib.suppress(FileNotFoundError):
                os.remove(path)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(me))
        return
    raise ValueError(f"out: could not take the lock {path!r}")


@contextlib.contextmanager
def _folder_lock(out: str) -> Iterator[None]:
    """Hold DIR/instruct.lock for the block. Taking it (create, or take over a stale one)
    is serialised between processes by flock on the folder, so two runs that find the same
    stale lock cannot both take it."""
    path = os.path.join(out, LOCK_NAME)
    me = _lock_owner(os.getpid())
    dfd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(dfd, fcntl.LOCK_EX)
        _take_lock(path, me)
    finally:
        os.close(dfd)  # also releases the flock
    try:
        yield
    finally:
        if _read_lock(path) == me:
            os.remove(path)


# --------------------------------------------------------------------------------------
# Shards on disk
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Shard:
    """A shard file found on disk.

    g: its number (from the name); path; sha256: of its bytes; error: why it does not
    read (None: it reads and its content hash, if any, matches); extra: its extra
    metadata (params, shard, terrain_ids); digest: its content hash (None: written
    before hashes); ids: terrain ids of its episodes.
    """

    g: int
    path: str
    sha256: str
    error: str | None = None
    extra: dict = dataclasses.field(default_factory=dict)
    digest: str | None = None
    ids: tuple = ()


def _file_sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _read_shard(g: int, path: str) -> _Shard:
    """Shard number g's file at `path`, read and checked (nothing is changed)."""
    from search.traces import read_traces

    try:
        sha = _file_sha256(path)
        tf = read_traces(path)
    except (OSError, ValueError) as e:
        why = str(e).removeprefix(f"read_traces: {path!r}").lstrip(": ").replace(repr(path), "the file")
        return _Shard(g, path, "", _one_line(why))
    extra = tf.metadata if isinstance(tf.metadata, dict) else {}
    eps = tf.episodes if isinstance(tf.episodes, list) else []
    return _Shard(g, path, sha, None, extra, tf.digest,
                  tuple(e.get("terrain_id") if isinstance(e, dict) else None for e in eps))


def _survey(out: str) -> dict[int, _Shard]:
    """Every DIR/shards/traces-NNNNN.parquet, read and checked (nothing is changed)."""
    folder = os.path.join(out, "shards")
    found: dict[int, _Shard] = {}
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        m = _SHARD_RE.match(name)
        path = os.path.join(folder, name)
        if m and os.path.isfile(path):
            found[int(m.group(1))] = _read_shard(int(m.group(1)), path)
    return found


def _refuse_other_run(out: str, manifest: dict | None, shards: dict[int, _Shard], params: dict) -> None:
    """A ValueError naming the differing parameters if DIR holds another run: its manifest
    says so, or (no manifest) one of its readable shards does."""
    hint = "resume it with its own arguments, or use a new --out to start another run"
    if manifest is not None:
        if manifest["params"] != params:
            raise ValueError(f"out: {out!r} holds a run with other parameters ({param_diff(manifest['params'], params)});"
                             f" {hint}")
        return
    for sh in shards.values():
        old = sh.extra.get("params")
        if sh.error is None and old is not None and old != params:
            raise ValueError(f"out: {out!r} has no manifest.json and its shard {os.path.basename(sh.path)} holds a "
                             f"run with other parameters ({param_diff(old, params)}); {hint}")


def _verdict(sh: _Shard, ids: list[int] | None, params: dict, listed: dict | None) -> str | None:
    """Why shard `sh` cannot be kept by a run with `params` (None: keep it); ids: the
    terrain ids it must hold (None: the run has no such shard); listed: its manifest entry."""
    if ids is None:
        return "the run has no shard of that number"
    if sh.error is not None:
        return f"unreadable or damaged: {sh.error}"
    if sh.digest is None:
        return "no content hash (written by an older emu, before shards were checked)"
    if sh.extra.get("params") != params:
        return f"written with other parameters ({param_diff(sh.extra.get('params'), params)})"
    if sh.extra.get("shard") != sh.g or sh.extra.get("terrain_ids") != ids or list(sh.ids) != ids:
        return f"holds terrains {list(sh.ids)}, expected {ids}"
    if listed is not None and listed.get("sha256") != sh.sha256:
        return "its bytes differ from the sha256 that manifest.json lists for it"
    return None


def _record(out: str, g: int, ids: list[int], sha256: str, digest: str) -> dict:
    """A shard's manifest entry."""
    return {"file": os.path.relpath(_shard_path(out, g), out), "terrain_ids": ids, "sha256": sha256,
            "content_sha256": digest}


def _listed(manifest: dict | None) -> dict[int, dict]:
    """Shard number -> its manifest entry."""
    out = {}
    for s in (manifest or {}).get("shards", []):
        m = _SHARD_RE.match(os.path.basename(str(s.get("file", "")))) if isinstance(s, dict) else None
        if m:
            out[int(m.group(1))] = s
    return out


def _open_folder(out: str, params: dict, groups: dict[int, list[int]]) -> dict[int, dict]:
    """Check DIR against this run (refusing another run's folder before changing
    anything), then delete a killed run's half-written files and every shard that cannot
    be kept (one line on stderr each). Returns shard g -> manifest entry of those kept."""
    manifest = _read_manifest(out)
    shards = _survey(out)
    _refuse_other_run(out, manifest, shards, params)
    os.makedirs(os.path.join(out, "shards"), exist_ok=True)
    strays = [os.path.join(out, "shards", ".*.tmp.*"), os.path.join(out, ".*.tmp.*"), os.path.join(out, "*.tmp.*")]
    for stray in [p for pattern in strays for p in glob.glob(pattern)]:
        os.remove(stray)  # a killed run's half-written file
    listed = _listed(manifest)
    done = {}
    for g, sh in shards.items():
        why = _verdict(sh, groups.get(g), params, listed.get(g))
        if why is None:
            done[g] = _record(out, g, groups[g], sh.sha256, sh.digest)
        else:
            _say(f"redoing shards/{os.path.basename(sh.path)}: {why}")
            os.remove(sh.path)
    for g in sorted(set(listed) - set(shards)):
        if g in groups:
            _say(f"redoing shards/traces-{g:05d}.parquet: listed in manifest.json but missing")
    return done


def _shard_groups(n_terrains: int, shard_size: int, first: int = 0) -> dict[int, list[int]]:
    """Shard g -> its terrain ids first + g*G .. first + g*G+G-1 (the last shard may hold fewer)."""
    n_groups = (n_terrains + shard_size - 1) // shard_size
    return {g: list(range(first + g * shard_size, first + min((g + 1) * shard_size, n_terrains)))
            for g in range(n_groups)}


def _write_manifest(batch: _Batch, done: dict[int, dict], complete: bool, summary: dict | None = None) -> None:
    atomic_write_json(os.path.join(batch.out, "manifest.json"),
                      {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "params": batch.params,
                       "shards": [done[g] for g in sorted(done)], "complete": complete, "summary": summary})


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


def _bank(batch: _Batch, done: dict[int, dict], buffers: dict, session: dict, bar, tid: int, demo) -> int | None:
    """Count one terrain's finished demonstration; write its shard (and the manifest) once
    every terrain of the shard is in. Returns the shard's number if it was written."""
    from search.traces import read_traces, write_traces

    st = demo.stats()
    session["expansions"] += st["expansions"]
    session["rollouts"] += st["rollouts"]
    session["terrains"] += 1
    session["steps"] += len(demo.action)
    g = (tid - batch.params.get("first_terrain", 0)) // batch.params["shard_size"]
    spec = batch.specs[tid]
    buffers.setdefault(g, {})[tid] = demo.to_episode(tid, spec.to_json(), spec.seed, batch.params["seed"])
    if bar is not None:
        bar.update(1)
        bar.set_postfix(expansions=session["expansions"], rollouts=session["rollouts"])
    if len(buffers[g]) == len(batch.groups[g]):
        buf = buffers.pop(g)
        eps = [buf[i] for i in batch.groups[g]]
        path = write_traces(_shard_path(batch.out, g), eps,
                            {"params": batch.params, "shard": g, "terrain_ids": batch.groups[g]})
        done[g] = _record(batch.out, g, batch.groups[g], _file_sha256(path), read_traces(path).digest)  # read back
        _write_manifest(batch, done, False)
        return g
    return None


def _instruct(batch: _Batch, todo: list[int], done: dict[int, dict], session: dict, progress: bool,
              progress_every: float) -> Iterator[int]:
    """Run the instructor over the terrains `todo`, up to `batch.pool` at once, banking each
    as it finishes; adds this session's counters (and backend time, s) to `session`.
    A generator: yields each shard's number once its file is written (a scale-out worker,
    `search.distributed`, streams the shards from it)."""
    import emu_mjx
    from emu_mjx.terrain import build_terrain
    from search.astar import Multiplexer
    from search.instructor import instruct, instructor_key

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
                                  batch.config))
        if len(mux):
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


def run_batch(out: str, n_terrains: int, seed: int, backend_name: str = "native", shard_size: int = 8,
              pool: int | None = None, config=None, terrain_kind: str = "sequence", progress: bool = True,
              progress_every: float = 30.0, first_terrain: int = 0, scale=None) -> dict:
    """Run the instructor over n_terrains random terrains into `out` (resumable; the
    checks of a resume and the folder's lock: module docstring).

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
    pool = int(pool or (256 if backend_name == "mjx" else 4))
    t_start = time.perf_counter()
    params = {"terrains": n_terrains, "seed": seed, "backend": backend_name, "shard_size": shard_size,
              "terrain_kind": terrain_kind, "instructor": config.to_dict(),
              **({"first_terrain": first_terrain} if first_terrain else {})}  # absent at 0: older runs match
    out = os.path.abspath(out)
    groups = _shard_groups(n_terrains, shard_size, first_terrain)
    specs = terrain_specs(first_terrain + n_terrains, seed, terrain_kind)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"out: {out!r} exists and is not a folder")
    os.makedirs(out, exist_ok=True)
    with _folder_lock(out):
        done = _open_folder(out, params, groups)
        batch = _Batch(out, params, groups, specs, config, pool)
        _write_manifest(batch, done, False)
        session = {"expansions": 0, "rollouts": 0, "backend_calls": 0, "terrains": 0, "steps": 0}
        todo = [i for g in groups if g not in done for i in groups[g]]
        if todo and scale is not None:
            from search.distributed import scatter

            scatter(batch, [g for g in groups if g not in done], done, session, progress, progress_every, scale)
        elif todo:
            for _ in _instruct(batch, todo, done, session, progress, progress_every):
                pass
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
    parser.add_argument("--batch-growth", type=float, default=search.batch_growth,
                        help="a search that has expanded e nodes pops max(K, min(C, G x e)) per call "
                             "(search.astar.round_nodes); 0: always K")
    parser.add_argument("--max-batch-nodes", type=int, default=search.max_batch_nodes,
                        help="C, the most nodes one search pops per call under --batch-growth")
    parser.add_argument("--terrain-kind", choices=TERRAIN_KINDS, default="sequence",
                        help="sequence: random 3.3 m Irregular sequences; small: 0.3 m fields of low blocks (tests)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar; a line of counters to stderr every 30 s instead")
    scale = parser.add_argument_group("scale-out (search.distributed; the same shard files as one process)")
    scale.add_argument("--ray", metavar="auto|ADDRESS", default=None,
                       help="hand shards to Ray workers: auto (the cluster this machine is in, else a local one) or "
                            "a cluster address; needs the ray extra")
    scale.add_argument("--workers", type=int, default=None,
                       help="workers: with --ray default one per GPU (mjx) or per CPU; without it, this many local "
                            "worker processes")
    scale.add_argument("--devices", metavar="all|LIST", default=None,
                       help="without Ray: one worker process per GPU of this host (all, or ids such as 0,1,3)")
    scale.add_argument("--workers-per-device", type=int, default=1, help="worker processes per GPU with --devices")
    scale.add_argument("--max-retries", type=int, default=2,
                       help="times a lost shard is redone (and a worker restarted) before the run stops with an error")


def run_instruct(args: argparse.Namespace) -> int:
    """`emu instruct`: `run_batch` from the flags, then one line of totals; 2 (one line on
    stderr) on bad input, a folder in use or holding another run, or a file error; 1 (one
    line) when a scale-out worker kept failing (`search.distributed.WorkerFailed`)."""
    from search.astar import SearchConfig
    from search.instructor import InstructorConfig

    failures: tuple = ()
    try:
        cfg = InstructorConfig(search=SearchConfig(batch_nodes=args.batch_nodes, max_expansions=args.max_expansions,
                                                   heuristic_weight=args.heuristic_weight,
                                                   batch_growth=args.batch_growth, max_batch_nodes=args.max_batch_nodes))
        scale = None
        if args.ray is not None or args.workers is not None or args.devices is not None:
            from search.distributed import WorkerFailed, scale_from_args

            scale, failures = scale_from_args(args), (WorkerFailed,)
        s = run_batch(args.out, args.terrains, args.seed, args.backend, args.shard_size, args.pool, cfg,
                      args.terrain_kind, progress=not args.no_progress, scale=scale)
    except ValueError as e:
        print(f"emu instruct: error: {e}", file=sys.stderr)
        return 2
    except failures as e:
        print(f"emu instruct: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # --out a file, an unwritable folder, a full disk
        print(f"emu instruct: error: out: {e.filename or args.out!r}: {e.strerror}", file=sys.stderr)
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
