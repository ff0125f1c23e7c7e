"""Scale-out of `emu instruct` (issue 18): shards of terrains computed by Ray workers
(a cluster) or by local worker processes (every GPU of one host, or groups of CPU cores);
with the same engine, any work of independent parts kept in memory (`compute_parts`: the
pipeline's evaluation episodes, `cloning.evaluate.sharded`; DAgger labels,
`search.labels.label_states_sharded`; `emu pipeline --workers/--ray`).

    emu instruct ... --ray auto|ADDRESS [--workers N]        # Ray (the `ray` extra)
    emu instruct ... --workers N                             # N local processes
    emu instruct ... --backend mjx --devices all [--workers-per-device W]

The driver (the process running `search.batch.run_batch`) does to the folder all that a
single-process run does (lock, checks of a resume, shard files, manifest); only the
computing moves. A worker is given a *chunk* of whole shards, runs the single-process
code on their terrains (`search.batch.ShardTask`, into a private temporary folder) and
streams each shard file's bytes back as soon as the shard is written. The driver writes
them under the shard's name (write-then-rename) after reading them back (content hash,
this run's parameters, shard number and terrain ids; anything else counts as a failure
of that worker) and rewrites the manifest, as one process does after every shard. A
terrain's trace depends only on the seed, its id and the instructor's settings, not on
the pool or on which terrains share a backend call, so the shard files are byte for byte
those of a single-process run, and a folder started one way resumes the other way.

Workers: with Ray, one actor per GPU (``num_gpus=1``: --backend mjx on a cluster with
GPUs) or per group of ``num_cpus`` = CPUs / workers (MuJoCo threads to match); without
Ray, one process per device (``CUDA_VISIBLE_DEVICES``) or N processes splitting the
cores. Each worker is a JAX process of its own with its own persistent compilation cache
(``<cache>/worker-<i>``; cache: `Scale.cache_dir`, else $EMU_JAX_CACHE, else
~/.cache/emu/jax, resolved on the worker's node).

Faults: a worker lost mid-chunk (killed, crashed, its node gone, or a shard refused)
loses only the shards it had not delivered; they go back to the front of the queue and
the worker is started again. A shard lost more than `Scale.max_retries` times, or a
worker that fails more than `max_retries` times in a row without delivering a shard,
stops the run with `WorkerFailed` naming the shard or worker (slot, pid, host) and the
last error; the shards delivered until then stay, so the same command resumes from them,
as after the driver itself is killed (Ray actors and worker processes end with it).

Progress (tqdm bar, or one line every `progress_every` s): terrains finished over all
workers, demonstration steps per minute, and each worker's rollouts per second.

In-memory work (`compute_parts`): a worker builds the job's task (a class named by module
path, so nothing of the driver's __main__ travels) and returns each part's result as an
object; the same retries and `WorkerFailed` apply, and a failed run keeps nothing.

Nothing here imports Ray unless `Scale.ray` is set.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import warnings
from typing import Callable, Iterator

from search.shards import one_line, read_shard, record, shard_path, verdict, write_manifest

__all__ = ["COUNTERS", "TMP_PREFIX", "Scale", "WorkerFailed", "compute_parts", "scatter", "split_ranges", "visible_gpus"]

COUNTERS = ("terrains", "steps", "expansions", "rollouts")  # what a task reports per part, summed per worker


class WorkerFailed(RuntimeError):
    """A shard or a worker failed more than `Scale.max_retries` times (the message names
    it and its last error); the shards delivered before are kept in the folder."""


class _Refused(Exception):
    """A shard from a worker that is not this run's (why in the message)."""


@dataclasses.dataclass(frozen=True)
class Scale:
    """Where the shards of a batch run are computed.

    ray: "auto" (the Ray cluster this machine is in, else a local one) or a cluster
      address; None: local worker processes.
    workers: number of workers; None: with Ray one per GPU (mjx on GPUs) or per CPU,
      without it len(devices) x workers_per_device (1 without devices).
    devices: GPU ids, one local process (x workers_per_device) pinned to each; None: none.
    workers_per_device: local processes per GPU (their share of its memory divided).
    threads: CPUs (MuJoCo threads) per native worker; None: the host's CPUs (Ray: the
      cluster's) / workers.
    max_retries: times a lost shard is redone and a failed worker restarted in a row.
    chunk_shards: shards given to a worker at once; None: enough to fill two pools of
      searches, at most an even share of the shards per worker.
    cache_dir: root of the workers' JAX compilation caches (module docstring).
    observer: called in the driver with each event, a dict: {"event": "started" | "chunk"
      | "shard" | "lost", "worker": slot, ...} (pid, host, device / shards / shard / error).
    """

    ray: str | None = None
    workers: int | None = None
    devices: tuple[str, ...] | None = None
    workers_per_device: int = 1
    threads: int | None = None
    max_retries: int = 2
    chunk_shards: int | None = None
    cache_dir: str | None = None
    observer: Callable[[dict], None] | None = None

    def __post_init__(self):
        for name, lo in (("workers", 1), ("workers_per_device", 1), ("threads", 1), ("max_retries", 0), ("chunk_shards", 1)):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")
        if self.ray is not None and not (isinstance(self.ray, str) and self.ray):
            raise ValueError(f"ray: expected 'auto' or a Ray cluster address, got {self.ray!r}")
        if self.devices is not None:
            if self.ray is not None:
                raise ValueError("devices: pins local worker processes; with ray, Ray places one worker per GPU")
            if not self.devices or not all(isinstance(d, str) and d.strip() for d in self.devices):
                raise ValueError(f"devices: expected GPU ids such as ('0', '1'), got {self.devices!r}")
            if self.workers is not None and self.workers != len(self.devices) * self.workers_per_device:
                raise ValueError(f"workers: {self.workers} differs from devices x workers_per_device = "
                                 f"{len(self.devices) * self.workers_per_device}; give one of them")


def visible_gpus() -> tuple[str, ...]:
    """Ids of this host's GPUs: CUDA_VISIBLE_DEVICES if set, else nvidia-smi's list
    (() without NVIDIA GPUs). Nothing initialises CUDA in this process."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return tuple(d.strip() for d in env.split(",") if d.strip() and d.strip() != "-1")
    try:
        r = subprocess.run(["nvidia-smi", "--query-gpu=index", "--format=csv,noheader"], capture_output=True,
                           text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return ()
    return tuple(x.strip() for x in r.stdout.splitlines() if x.strip()) if r.returncode == 0 else ()


def split_ranges(n: int, scale: Scale, parts: int | None = None) -> list[tuple[int, int]]:
    """[a, b) ranges cutting items 0..n-1 into at most `parts` contiguous parts (None: two
    per worker of `scale`: its workers, else devices x workers_per_device, else this host's
    CPUs) of sizes differing by at most one, none empty."""
    if parts is None:
        parts = 2 * (scale.workers or (len(scale.devices) * scale.workers_per_device if scale.devices else
                                       os.cpu_count() or 1))
    if not (isinstance(parts, int) and not isinstance(parts, bool) and parts >= 1):
        raise ValueError(f"parts: expected an integer >= 1, got {parts!r}")
    parts = min(parts, n)
    edges = [n * i // parts for i in range(parts + 1)]
    return list(zip(edges[:-1], edges[1:]))


def _fields(batch, **change) -> dict:
    """A dataclass's fields (a `search.batch.Batch`'s) as a dict (with `change` applied)."""
    return {f.name: getattr(batch, f.name) for f in dataclasses.fields(batch)} | change


# --------------------------------------------------------------------------------------
# The workers: a host process (JAX set up) running a task, part after part
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Job:
    """What the workers compute.

    task: "module:Class" of the worker-side task, built in each worker as
      ``Class(**kwargs(backend_kw))``; its ``run(parts)`` yields ("part", p, result,
      counters of p) as each part p of `parts` is done, then ("end", counters);
    kwargs: backend_kw -> the task's keyword arguments (backend_kw: {"nthread": CPUs per
      worker} for the native backend, {} for MJX), all picklable by reference to modules
      the workers can import (never objects of the driver's __main__);
    mjx: the backend is MJX (under Ray one GPU per worker where the cluster has GPUs;
      JAX's own platform), else native (JAX on the CPU, so a worker never takes a GPU);
    what: the command, in messages ("instruct", "evaluate", "labels");
    unit: what a part holds, in the progress bar ("terrain", "episode", "state").
    """

    task: str
    kwargs: Callable[[dict], dict]
    mjx: bool
    what: str
    unit: str


class _Host:
    """A worker (a Ray actor or a worker process): JAX's platform and compilation cache set
    up, then the `_Job`'s task built from (task, kwargs).

    cache_root, slot: the JAX compilation cache is <cache_root>/worker-<slot> (cache_root
    None: $EMU_JAX_CACHE or ~/.cache/emu/jax on this node); platform: JAX's platform ("cpu"
    for a native worker; None: JAX's choice).
    """

    def __init__(self, task: str, kwargs: dict, cache_root: str | None, slot: int, platform: str | None):
        import importlib

        import jax

        if platform:
            jax.config.update("jax_platforms", platform)
        root = cache_root or os.environ.get("EMU_JAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache",
                                                                             "emu", "jax")
        cache = os.path.join(os.path.abspath(root), f"worker-{slot}")
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        module, _, name = task.partition(":")
        _remove_orphans()
        self.task = getattr(importlib.import_module(module), name)(**kwargs)

    def where(self) -> dict:
        """This worker's pid, host and visible GPUs."""
        return {"pid": os.getpid(), "host": socket.gethostname(), "device": os.environ.get("CUDA_VISIBLE_DEVICES")}

    def run(self, parts: list[int]) -> Iterator[tuple]:
        yield from self.task.run(parts)


TMP_PREFIX = "emu-shards-"  # a shard task's temporary folder: <tmp>/emu-shards-<pid>-*, removed by the next worker if its pid is gone


def _remove_orphans() -> None:
    """Delete the temporary folders of this node's killed workers (their pid is in the name)."""
    for path in glob.glob(os.path.join(tempfile.gettempdir(), f"{TMP_PREFIX}*-*")):
        pid = os.path.basename(path)[len(TMP_PREFIX):].split("-")[0]
        if pid.isdigit() and not os.path.exists(f"/proc/{pid}"):
            shutil.rmtree(path, ignore_errors=True)


def _exit_with(parent: int) -> None:
    """End this worker process when the driver that started it is gone (even kill -9)."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


_WORKER_MAIN = "import sys; from search.distributed import _worker_main; sys.exit(_worker_main(int(sys.argv[1])))"


def _worker_main(fd: int) -> int:
    """A local worker process (`_WORKER_MAIN`, the socket's fd as argument): messages on the socket
    FD: ("init", task, kwargs, cache_root, slot, platform), then ("run", parts) ...; replies
    are the task's items (`_Job`), or ("error", text) before exiting."""
    from multiprocessing.connection import Connection

    conn = Connection(fd)
    threading.Thread(target=_exit_with, args=(os.getppid(),), daemon=True).start()
    try:
        _, task, kwargs, cache_root, slot, platform = conn.recv()
        worker = _Host(task, kwargs, cache_root, slot, platform)
        while True:
            try:
                _, parts = conn.recv()
            except EOFError:
                return 0
            for item in worker.run(parts):
                conn.send(item)
    except Exception:
        with contextlib.suppress(OSError):
            conn.send(("error", one_line(traceback.format_exc().strip().splitlines()[-1], 300)))
        return 1


# --------------------------------------------------------------------------------------
# Engines: local processes, Ray actors
# --------------------------------------------------------------------------------------


class _Processes:
    """Local worker processes, one per slot (pinned to a GPU where `devices` names one)."""

    def __init__(self, job: _Job, scale: Scale):
        mjx = job.mjx
        per = scale.workers_per_device
        self.devices = [d for d in scale.devices for _ in range(per)] if scale.devices else [None] * (scale.workers or 1)
        self.size = len(self.devices)
        threads = scale.threads or max(1, (os.cpu_count() or 1) // self.size)
        self.init = (job.task, job.kwargs({} if mjx else {"nthread": threads}))
        self.platform = None if mjx else "cpu"
        self.mem_fraction = 0.75 / per if mjx and scale.devices and per > 1 else None  # JAX takes 75 % by default
        self.scale = scale
        self.procs: dict[int, subprocess.Popen] = {}
        self.conns: dict = {}

    def start(self, slot: int) -> dict:
        from multiprocessing.connection import Connection

        mine, theirs = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [os.path.dirname(os.path.dirname(os.path.abspath(__file__)))] +
            [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        if self.devices[slot] is not None:
            env["CUDA_VISIBLE_DEVICES"] = self.devices[slot]
        if self.mem_fraction:
            env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{self.mem_fraction:.3f}"
        with warnings.catch_warnings():  # JAX warns of any fork; this one execs at once, running no Python
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            proc = subprocess.Popen([sys.executable, "-c", _WORKER_MAIN, str(theirs.fileno())],
                                    pass_fds=[theirs.fileno()], env=env, stdin=subprocess.DEVNULL,
                                    stdout=subprocess.DEVNULL)
        theirs.close()
        conn = Connection(mine.detach())
        self.procs[slot], self.conns[slot] = proc, conn
        with contextlib.suppress(OSError):  # a worker already gone: `wait` reports it
            conn.send(("init", *self.init, self.scale.cache_dir, slot, self.platform))
        return {"pid": proc.pid, "host": socket.gethostname(), "device": self.devices[slot]}

    def submit(self, slot: int, parts: list[int]) -> None:
        with contextlib.suppress(OSError):  # a worker already gone: `wait` reports it
            self.conns[slot].send(("run", list(parts)))

    def wait(self, timeout: float) -> list[tuple[int, tuple]]:
        from multiprocessing.connection import wait

        by_conn = {c: s for s, c in self.conns.items()}
        events = []
        for conn in wait(list(by_conn), timeout):
            slot = by_conn[conn]
            try:
                item = conn.recv()
            except (EOFError, OSError):
                item = ("error", self._exit_reason(slot))
            events.append((slot, ("lost", item[1]) if item[0] == "error" else item))
        return events

    def _exit_reason(self, slot: int) -> str:
        try:
            rc = self.procs[slot].wait(timeout=10)
        except subprocess.TimeoutExpired:
            return "stopped answering"
        return f"killed by signal {signal.Signals(-rc).name}" if rc < 0 else f"exited with code {rc}"

    def stop(self, slot: int) -> None:
        conn, proc = self.conns.pop(slot, None), self.procs.pop(slot, None)
        if conn is not None:
            conn.close()
        if proc is not None:
            proc.kill()
            proc.wait()

    def close(self) -> None:
        for slot in list(self.procs):
            self.stop(slot)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("ray: --ray needs Ray, emu's ray extra: pip install 'emu-stepfield[ray]'") from None
    return ray


class _Ray:
    """Ray actors, one per slot: num_gpus=1 each for mjx on a cluster with GPUs, else
    num_cpus = the cluster's CPUs / workers."""

    def __init__(self, job: _Job, scale: Scale):
        ray = self.ray = _import_ray()
        self.owned = not ray.is_initialized()
        if self.owned:
            ray.init(address=None if scale.ray == "auto" else scale.ray)
        res = ray.cluster_resources()
        cpus, gpus = int(res.get("CPU", 0)), int(res.get("GPU", 0))
        mjx = job.mjx
        gpu = mjx and gpus > 0
        self.size = scale.workers or (gpus if gpu else cpus // (scale.threads or 1))
        threads = 1 if gpu else scale.threads or max(1, cpus // max(self.size, 1))
        if not (1 <= self.size and (self.size <= gpus if gpu else self.size * threads <= cpus)):
            if self.owned:
                ray.shutdown()
            raise ValueError(f"workers: {self.size} x {threads} CPUs asked, the Ray cluster has {cpus} CPUs and "
                             f"{gpus} GPUs (one worker per {'GPU' if gpu else 'group of CPUs'} at most)")
        self.options = {"num_gpus": 1, "num_cpus": 1} if gpu else {"num_cpus": threads}
        self.platform = None if mjx else "cpu"
        kw = {} if mjx else {"nthread": self.options["num_cpus"]}
        self.init = (job.task, ray.put(job.kwargs(kw)))
        self.cls = ray.remote(_Host)
        self.scale = scale
        self.actors: dict = {}
        self.gens: dict = {}

    def start(self, slot: int) -> dict:
        actor = self.cls.options(max_restarts=0, max_task_retries=0, **self.options).remote(
            *self.init, self.scale.cache_dir, slot, self.platform)
        self.actors[slot] = actor
        try:
            return self.ray.get(actor.where.remote())
        except self.ray.exceptions.RayError as e:
            raise WorkerFailed(f"worker {slot} could not be started: {one_line(e, 300)}") from None

    def submit(self, slot: int, parts: list[int]) -> None:
        self.gens[slot] = self.actors[slot].run.remote(list(parts))

    def wait(self, timeout: float) -> list[tuple[int, tuple]]:
        ray = self.ray
        if not self.gens:
            time.sleep(min(timeout, 0.1))
            return []
        ready, _ = ray.wait(list(self.gens.values()), num_returns=1, timeout=timeout)
        events = []
        for gen in ready:
            slot = next(s for s, g in self.gens.items() if g is gen)
            try:
                item = ray.get(next(gen))
            except StopIteration:
                item = ("lost", "its chunk ended without its last message")
            except ray.exceptions.RayActorError as e:
                item = ("lost", f"died ({one_line(str(e).splitlines()[0], 300)})")
            except ray.exceptions.RayError as e:
                item = ("lost", one_line(str(e).strip().splitlines()[-1], 300))
            if item[0] in ("lost", "end"):
                del self.gens[slot]
            events.append((slot, item))
        return events

    def stop(self, slot: int) -> None:
        self.gens.pop(slot, None)
        actor = self.actors.pop(slot, None)
        if actor is not None:
            with contextlib.suppress(Exception):
                self.ray.kill(actor)

    def close(self) -> None:
        for slot in list(self.actors):
            self.stop(slot)
        if self.owned:
            self.ray.shutdown()


# --------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Run:
    """The driver's state: chunks of parts still to hand out, each busy slot's undelivered
    parts, failures per part and per slot (in a row), what each worker is and has done.

    deliver(p, result) -> None, or why part p's result is refused (counted as a failure of
    the worker that sent it); sizes: part -> items in it (terrains, episodes, states);
    describe(p): the part in messages; kept: what a failed run leaves behind, in its message.
    """

    job: _Job
    scale: Scale
    deliver: Callable[[int, object], str | None]
    sizes: dict
    describe: Callable[[int], str]
    kept: Callable[[], str]
    session: dict
    queue: collections.deque
    busy: dict = dataclasses.field(default_factory=dict)
    shard_fails: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    slot_fails: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    info: dict = dataclasses.field(default_factory=dict)
    stats: dict = dataclasses.field(default_factory=dict)
    items: int = 0
    lost: int = 0
    redone: int = 0
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    @property
    def n_todo(self) -> int:
        return sum(self.sizes[p] for c in self.queue for p in c) + sum(self.sizes[p] for c in self.busy.values()
                                                                      for p in c) + self.items

    def emit(self, event: str, slot: int, **kw) -> None:
        if self.scale.observer is not None:
            self.scale.observer({"event": event, "worker": slot, **kw})


def _chunks(shards: list[int], workers: int, pool: int, shard_size: int, size: int | None) -> list[list[int]]:
    """The shards cut into chunks of `size` (None: two pools' worth of shards, at most an
    even share per worker)."""
    k = size or max(1, min(-(-len(shards) // workers), 2 * -(-pool // shard_size)))
    return [shards[i:i + k] for i in range(0, len(shards), k)]


def _who(run: _Run, slot: int) -> str:
    i = run.info.get(slot, {})
    dev = f", GPU {i['device']}" if i.get("device") not in (None, "") else ""
    return f"worker {slot} (pid {i.get('pid')} on {i.get('host')}{dev})"


def _bank(batch, done: dict, g: int, data: bytes) -> str | None:
    """Write shard g's bytes from a worker under its name, read back and checked first;
    returns why it was refused (None: banked in `done`, and the manifest rewritten)."""
    from emu_mjx.files import atomic_target

    try:
        with atomic_target(shard_path(batch.out, g)) as tmp:
            with open(tmp, "wb") as f:
                f.write(data)
            sh = read_shard(g, tmp)
            why = verdict(sh, batch.groups[g], batch.params, None)
            if why is not None:
                raise _Refused(why)  # the temporary file is removed, the shard's name left alone
    except _Refused as e:
        return str(e)
    done[g] = record(batch.out, g, batch.groups[g], sh.sha256, sh.digest)
    write_manifest(batch.out, batch.params, done, False)
    return None


def _on_part(run: _Run, slot: int, p: int, result, counters: dict, bar) -> str | None:
    """A part delivered: handed to `run.deliver` and counted (returns why it was refused)."""
    if p not in run.busy.get(slot, ()):
        return f"it sent {run.describe(p)}, which it was not given"
    why = run.deliver(p, result)
    if why is not None:
        return f"its {run.describe(p)} was refused: {why}"
    run.busy[slot].remove(p)
    run.slot_fails[slot] = 0
    run.items += run.sizes[p]
    st = run.stats.setdefault(slot, dict.fromkeys(COUNTERS + ("busy_s", "items"), 0))
    for k in st:
        st[k] += run.sizes[p] if k == "items" else counters.get(k, 0)
    for k in COUNTERS:
        run.session[k] = run.session.get(k, 0) + counters.get(k, 0)
    run.emit("shard", slot, shard=p, terrains=run.sizes[p])
    if bar is not None:
        bar.update(run.sizes[p])
        bar.set_postfix_str(_rates(run))
    return None


def _on_lost(run: _Run, engine, slot: int, why: str) -> None:
    """A worker lost (or refused): its undelivered parts go back to the front of the
    queue and it is started again; WorkerFailed past `max_retries`."""
    pending = run.busy.pop(slot, [])
    run.lost += 1
    run.redone += len(pending)
    run.emit("lost", slot, shards=list(pending), error=why)
    print(f"{run.job.what}: {_who(run, slot)} lost ({why}); redoing {run.job.unit} parts {pending or 'none'}",
          file=sys.stderr, flush=True)
    run.shard_fails.update(pending)
    run.slot_fails[slot] += 1
    if run.slot_fails[slot] > run.scale.max_retries:
        raise WorkerFailed(f"{_who(run, slot)} failed {run.slot_fails[slot]} times in a row (parts {pending}), "
                           f"last: {why}; {run.kept()}")
    for p in pending:
        if run.shard_fails[p] > run.scale.max_retries:
            raise WorkerFailed(f"{run.describe(p)} was lost {run.shard_fails[p]} times, last on {_who(run, slot)}: "
                               f"{why}; {run.kept()}")
    if pending:
        run.queue.appendleft(pending)
    engine.stop(slot)
    _start(run, engine, slot)


def _start(run: _Run, engine, slot: int) -> None:
    run.info[slot] = engine.start(slot)
    run.emit("started", slot, **run.info[slot])


def _rates(run: _Run) -> str:
    elapsed = max(time.perf_counter() - run.t0, 1e-9)
    rate = "rollouts" if any(st["rollouts"] for st in run.stats.values()) else "items"
    per = ", ".join(f"{s}: {st[rate] / max(st['busy_s'], 1e-9):.{0 if rate == 'rollouts' else 2}f}"
                    for s, st in sorted(run.stats.items()))
    steps = run.session.get("steps", 0)
    what = "rollouts" if rate == "rollouts" else f"{run.job.unit}s"
    return f"steps {steps} ({60 * steps / elapsed:.0f}/min), {what}/s per worker {per}"


def _progress_line(run: _Run, size: int) -> str:
    lost = f", {run.lost} workers lost, {run.redone} parts redone" if run.lost else ""
    return (f"{run.job.what}: {time.perf_counter() - run.t0:.0f} s, {run.job.unit}s {run.items}/{run.n_todo} "
            f"finished on {size} workers, {_rates(run)}{lost}")


def _drive(run: _Run, engine, bar, progress_every: float) -> None:
    """Hand out chunks to idle workers and take what comes back until every part is in."""
    for slot in range(engine.size):
        _start(run, engine, slot)
    t_log = time.perf_counter()
    while run.queue or run.busy:
        for slot in range(engine.size):
            if run.queue and slot not in run.busy:
                run.busy[slot] = list(run.queue.popleft())
                engine.submit(slot, run.busy[slot])
                run.emit("chunk", slot, shards=list(run.busy[slot]))
        for slot, item in engine.wait(1.0):
            why = None
            if item[0] == "part":
                why = _on_part(run, slot, item[1], item[2], item[3], bar)
            elif item[0] == "end":
                for k, v in item[1].items():
                    run.session[k] = run.session.get(k, 0) + v
                if run.busy.get(slot):
                    why = "its chunk ended with parts undelivered"
                else:
                    run.busy.pop(slot, None)
            else:
                why = item[1]
            if why is not None:
                _on_lost(run, engine, slot, why)
        if bar is None and progress_every and time.perf_counter() - t_log >= progress_every:
            t_log = time.perf_counter()
            print(_progress_line(run, engine.size), file=sys.stderr, flush=True)


def _serve(run: _Run, engine, progress: bool, progress_every: float, total: int) -> None:
    """`_drive` with a tqdm bar over `total` items (`progress`), the engine closed at the
    end, and the session's totals and per-worker counters (under "workers") in `run.session`."""
    bar = None
    try:
        if progress:
            from tqdm import tqdm

            n_todo = run.n_todo
            bar = tqdm(total=total, initial=total - n_todo, unit=run.job.unit,
                       desc=f"{run.job.what} x{engine.size}", file=sys.stderr)
        _drive(run, engine, bar, progress_every)
    finally:
        if bar is not None:
            bar.close()
        engine.close()
        session = run.session
        session["run_s"] = round(time.perf_counter() - run.t0, 3)
        session["backend_s"] = round(session.get("backend_s", 0.0), 3)
        session.update(workers=[{"worker": s, **run.info.get(s, {}), **{k: round(v, 3) for k, v in st.items()}}
                                for s, st in sorted(run.stats.items())],
                       workers_lost=run.lost, shards_redone=run.redone)


def _engine(job: _Job, scale: Scale):
    return _Ray(job, scale) if scale.ray else _Processes(job, scale)


def scatter(batch, shards: list[int], done: dict, session: dict, progress: bool, progress_every: float,
            scale: Scale, task: str) -> None:
    """Compute the shards `shards` of `batch` (a `search.batch.Batch`) on the workers `scale`
    names, banking each in `done` and the manifest as it comes (the scale-out hook of
    `search.batch.run_batch`); adds this session's counters to `session`, with per-worker
    totals under "workers". task: "module:Class" of the worker-side task (`_Job`; built as
    ``Class(batch=<the batch's fields as a dict>)``, its parts whole shards, each result the
    shard file's bytes: `search.batch.ShardTask`)."""
    fields = _fields(batch)
    job = _Job(task, lambda kw: {"batch": fields | {"backend_kw": kw}},
               batch.params["backend"] == "mjx", "instruct", "terrain")
    engine = _engine(job, scale)

    def describe(g: int) -> str:
        ids = batch.groups[g]
        return f"shard traces-{g:05d} (terrains {ids[0]}-{ids[-1]})"

    def kept() -> str:
        return f"the {len(done)} shards finished are kept; run the same command again to resume"

    queue = collections.deque(_chunks(shards, engine.size, batch.pool, batch.params["shard_size"],
                                      scale.chunk_shards))
    run = _Run(job, scale, lambda g, data: _bank(batch, done, g, data), {g: len(batch.groups[g]) for g in shards},
               describe, kept, session, queue)
    _serve(run, engine, progress, progress_every, batch.params["terrains"])


def compute_parts(task: str, kwargs: Callable[[dict], dict], sizes: dict, scale: Scale, *, mjx: bool, what: str,
                  unit: str, progress: bool = False, progress_every: float = 30.0) -> dict:
    """Compute the parts of a job on the workers `scale` names, with the engine of
    `scatter` (its workers, faults and progress), the results kept in memory: the scale-out
    of work whose parts are independent (evaluation episodes, instructor labels).

    Args:
      task: "module:Class" of the worker-side task (`_Job`): built in each worker as
        ``Class(**kwargs(backend_kw))``, its ``run(parts)`` yields ("part", p, result,
        counters) per part of `parts`, then ("end", counters).
      kwargs: backend_kw -> the task's keyword arguments (`_Job`).
      sizes: part id -> items in it (episodes, states: progress and messages).
      mjx: the task's backend is MJX (`_Job`).
      what, unit: the command and the name of an item, in messages.
    Returns part id -> its result. A part lost more than `Scale.max_retries` times, or a
    worker failing as often, raises `WorkerFailed`; nothing is kept then.
    """
    job = _Job(task, kwargs, mjx, what, unit)
    engine = _engine(job, scale)
    out: dict = {}

    def deliver(p: int, result) -> str | None:
        out[p] = result
        return None

    queue = collections.deque([p] for p in sizes)
    if scale.chunk_shards:
        parts = list(sizes)
        queue = collections.deque(parts[i:i + scale.chunk_shards] for i in range(0, len(parts), scale.chunk_shards))
    run = _Run(job, scale, deliver, dict(sizes), lambda p: f"{unit} part {p}", lambda: "nothing is kept", {}, queue)
    _serve(run, engine, progress, progress_every, sum(sizes.values()))
    return out
