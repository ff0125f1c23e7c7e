"""The folder of an ``emu instruct`` batch run: its shard files, manifest and lock, for a
run in one process (`search.batch`) and a scaled-out one (`search.distributed`) alike.

Layout: terrains are grouped into shards of G consecutive ids,
``DIR/shards/traces-{g:05d}.parquet`` (format: `search.traces`; an unsolved terrain is
present too, its status in the file's episode list). A shard is written under a
temporary name and renamed once all its terrains are done; ``DIR/manifest.json`` (the
run's parameters, the shards, the summary; `write_manifest`) is rewritten the same way
after every shard. Killed at any moment (kill -9) and started again with the same
arguments, a run keeps the shards that pass the checks below (`open_folder`), deletes
stray temporary files, redoes the rest and ends with every terrain's trace present
exactly once, byte for byte the shards an uninterrupted run writes.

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
from typing import Iterator

from emu_mjx.files import FILE_MODE, atomic_write_json

__all__ = ["MANIFEST_FORMAT", "MANIFEST_VERSION", "LOCK_NAME", "Shard", "shard_path", "shard_groups", "param_diff",
           "one_line", "read_manifest", "folder_lock", "file_sha256", "read_shard", "verdict", "record",
           "open_folder", "write_manifest"]

MANIFEST_FORMAT = "emu-instruct-manifest"
MANIFEST_VERSION = 2  # 2: shards listed with sha256 and content hash; 1 is still read (its shards are redone)
LOCK_NAME = "instruct.lock"
_SHARD_RE = re.compile(r"^traces-(\d{5,})\.parquet$")
_ABSENT = object()


def shard_path(out: str, g: int) -> str:
    """The file of shard number g in the run folder `out`: ``out/shards/traces-{g:05d}.parquet``."""
    return os.path.join(out, "shards", f"traces-{g:05d}.parquet")


def shard_groups(n_terrains: int, shard_size: int, first: int = 0) -> dict[int, list[int]]:
    """Shard g -> its terrain ids first + g*G .. first + g*G+G-1 (the last shard may hold fewer)."""
    n_groups = (n_terrains + shard_size - 1) // shard_size
    return {g: list(range(first + g * shard_size, first + min((g + 1) * shard_size, n_terrains)))
            for g in range(n_groups)}


def _say(line: str) -> None:
    print(f"instruct: {line}", file=sys.stderr, flush=True)


def one_line(text, n: int = 200) -> str:
    """`text` (any object, as str) on one line: whitespace runs made one space, cut to n
    characters (ending "...")."""
    t = " ".join(str(text).split())
    return t if len(t) <= n else t[:n - 3] + "..."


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


def read_manifest(out: str) -> dict | None:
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
        raise ValueError(f"manifest: {path!r} is not valid JSON ({one_line(e, 80)}); delete it to have it "
                         "rebuilt from the shards") from None
    if not (isinstance(m, dict) and m.get("format") == MANIFEST_FORMAT and m.get("version") in (1, MANIFEST_VERSION)
            and isinstance(m.get("params"), dict) and isinstance(m.get("shards", []), list)):
        raise ValueError(f"manifest: {path!r} is not an {MANIFEST_FORMAT} (version 1 or {MANIFEST_VERSION}) file; "
                         "delete it to have it rebuilt from the shards")
    return m


def write_manifest(out: str, params: dict, done: dict[int, dict], complete: bool, summary: dict | None = None) -> None:
    """Write ``out/manifest.json`` (write-then-rename): the run's parameters, the manifest
    entries of the shards done (shard g -> `record`, listed by g), whether the run is
    complete, and its summary (None until the end)."""
    atomic_write_json(os.path.join(out, "manifest.json"),
                      {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "params": params,
                       "shards": [done[g] for g in sorted(done)], "complete": complete, "summary": summary})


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


def _take_lock(path: str, me: dict, command: str) -> None:
    """Create the lock file exclusively (O_EXCL), taking over a stale one."""
    for _ in range(3):
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
        except FileExistsError:
            holder = _read_lock(path)
            if _holder_alive(holder):
                raise ValueError(f"out: {os.path.dirname(path)!r} is in use by another {command} (pid "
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
def folder_lock(out: str, name: str = LOCK_NAME, command: str = "emu instruct") -> Iterator[None]:
    """Hold DIR/``name`` (instruct.lock; the pipeline's: pipeline.lock) for the block, a
    second holder getting a ValueError naming ``command`` and the holder's PID. Taking it
    (create, or take over a stale one) is serialised between processes by flock on the
    folder, so two runs that find the same stale lock cannot both take it."""
    path = os.path.join(out, name)
    me = _lock_owner(os.getpid())
    dfd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(dfd, fcntl.LOCK_EX)
        _take_lock(path, me, command)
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
class Shard:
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


def file_sha256(path: str) -> str:
    """The sha256 (hex) of the bytes of the file at `path`."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def read_shard(g: int, path: str) -> Shard:
    """Shard number g's file at `path`, read and checked (nothing is changed)."""
    from search.traces import read_traces

    try:
        sha = file_sha256(path)
        tf = read_traces(path)
    except (OSError, ValueError) as e:
        why = str(e).removeprefix(f"read_traces: {path!r}").lstrip(": ").replace(repr(path), "the file")
        return Shard(g, path, "", one_line(why))
    extra = tf.metadata if isinstance(tf.metadata, dict) else {}
    eps = tf.episodes if isinstance(tf.episodes, list) else []
    return Shard(g, path, sha, None, extra, tf.digest,
                  tuple(e.get("terrain_id") if isinstance(e, dict) else None for e in eps))


def _survey(out: str) -> dict[int, Shard]:
    """Every DIR/shards/traces-NNNNN.parquet, read and checked (nothing is changed)."""
    folder = os.path.join(out, "shards")
    found: dict[int, Shard] = {}
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        m = _SHARD_RE.match(name)
        path = os.path.join(folder, name)
        if m and os.path.isfile(path):
            found[int(m.group(1))] = read_shard(int(m.group(1)), path)
    return found


def _refuse_other_run(out: str, manifest: dict | None, shards: dict[int, Shard], params: dict) -> None:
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


def verdict(sh: Shard, ids: list[int] | None, params: dict, listed: dict | None) -> str | None:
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


def record(out: str, g: int, ids: list[int], sha256: str, digest: str) -> dict:
    """Shard g's manifest entry: its file (relative to `out`), terrain ids, file sha256 and
    content hash (`search.traces.content_digest`)."""
    return {"file": os.path.relpath(shard_path(out, g), out), "terrain_ids": ids, "sha256": sha256,
            "content_sha256": digest}


def _listed(manifest: dict | None) -> dict[int, dict]:
    """Shard number -> its manifest entry."""
    out = {}
    for s in (manifest or {}).get("shards", []):
        m = _SHARD_RE.match(os.path.basename(str(s.get("file", "")))) if isinstance(s, dict) else None
        if m:
            out[int(m.group(1))] = s
    return out


def open_folder(out: str, params: dict, groups: dict[int, list[int]]) -> dict[int, dict]:
    """Check DIR against this run (refusing another run's folder before changing
    anything), then delete a killed run's half-written files and every shard that cannot
    be kept (one line on stderr each). Returns shard g -> manifest entry of those kept."""
    manifest = read_manifest(out)
    shards = _survey(out)
    _refuse_other_run(out, manifest, shards, params)
    os.makedirs(os.path.join(out, "shards"), exist_ok=True)
    strays = [os.path.join(out, "shards", ".*.tmp.*"), os.path.join(out, ".*.tmp.*"), os.path.join(out, "*.tmp.*")]
    for stray in [p for pattern in strays for p in glob.glob(pattern)]:
        os.remove(stray)  # a killed run's half-written file
    listed = _listed(manifest)
    done = {}
    for g, sh in shards.items():
        why = verdict(sh, groups.get(g), params, listed.get(g))
        if why is None:
            done[g] = record(out, g, groups[g], sh.sha256, sh.digest)
        else:
            _say(f"redoing shards/{os.path.basename(sh.path)}: {why}")
            os.remove(sh.path)
    for g in sorted(set(listed) - set(shards)):
        if g in groups:
            _say(f"redoing shards/traces-{g:05d}.parquet: listed in manifest.json but missing")
    return done

