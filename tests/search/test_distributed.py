"""Scale-out of `emu instruct` (issue 18): Ray workers and local worker processes write the
shard files of a single-process run byte for byte; a worker killed mid-shard loses only
that shard; a worker that keeps failing is reported; a killed driver's folder resumes in
one process; without --ray nothing imports Ray. The reference is an uninterrupted
single-process run of the same batch. The fault tests resume a copy of it with some
shards removed, so that only the shards they are about are searched (the kept ones must
end with their bytes too); the local Ray cluster: tests/ray_cluster.py."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from search.astar import SearchConfig
from search.batch import run_batch
from search.distributed import Scale, WorkerFailed
from search.instructor import InstructorConfig
from search.traces import read_traces

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
N, SEED, SHARD, EXPANSIONS = 4, 4, 1, 150
WEIGHT, NODES = 2.0, 4  # weighted A*, 4 nodes a call: 68 expansions for the 4 terrains (default: 16 nodes, 244)
SHARDS = [f"shards/traces-{g:05d}.parquet" for g in range(N // SHARD)]
CACHE = os.path.join(os.environ.get("EMU_JAX_CACHE", os.path.join(ROOT, ".jax_cache")), "workers")
FLAGS = ["--terrains", str(N), "--seed", str(SEED), "--terrain-kind", "small", "--shard-size", str(SHARD),
         "--max-expansions", str(EXPANSIONS), "--heuristic-weight", str(WEIGHT), "--batch-nodes", str(NODES),
         "--no-progress"]


def _run(out, pool=2, scale=None):
    cfg = InstructorConfig(search=SearchConfig(max_expansions=EXPANSIONS, heuristic_weight=WEIGHT, batch_nodes=NODES))
    return run_batch(str(out), N, SEED, "native", shard_size=SHARD, pool=pool, config=cfg, terrain_kind="small",
                     progress=False, scale=scale)


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(c) for c in f.read().split()]


def _running(pid: int) -> bool:
    """Whether pid is a live process (not gone, not a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


def _shard_bytes(folder) -> dict:
    shards = os.path.join(folder, "shards")
    return {f"shards/{n}": open(os.path.join(shards, n), "rb").read() for n in sorted(os.listdir(shards))}


def _assert_complete(out, reference):
    """The shards byte for byte the single-process run's, each terrain once, the manifest complete."""
    assert _shard_bytes(out) == reference
    ids = [e["terrain_id"] for f in SHARDS for e in read_traces(os.path.join(out, f)).episodes]
    assert sorted(ids) == list(range(N))
    man = json.load(open(os.path.join(out, "manifest.json")))
    assert man["complete"] and man["summary"]["terrains"] == N and [s["file"] for s in man["shards"]] == SHARDS


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted single-process run: (its folder, relative path -> bytes of its shards)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    _run(out)
    files = _shard_bytes(out)
    assert sorted(files) == SHARDS
    return out, files


def _without(reference, folder, shards):
    """A copy of the reference run in `folder`, the shard files numbered `shards` removed."""
    shutil.copytree(reference[0], folder)
    for g in shards:
        os.remove(folder / SHARDS[g])
    return folder


def test_ray_resumes_a_single_process_run_with_its_bytes(reference, ray_cluster, tmp_path, capsys):
    out = _without(reference, tmp_path / "run", (1, 3))
    capsys.readouterr()
    s = _run(out, scale=Scale(ray="auto", workers=2, cache_dir=CACHE))
    assert "listed in manifest.json but missing" in capsys.readouterr().err
    assert s["session"]["terrains"] == 2 and s["session"]["workers_lost"] == 0
    assert {w["pid"] for w in s["session"]["workers"]}.isdisjoint({os.getpid()})  # computed elsewhere
    _assert_complete(out, reference[1])


def test_ray_worker_killed_mid_shard_loses_only_that_shard(reference, ray_cluster, tmp_path):
    events, pids, chunks, killed = [], {}, {}, []

    def observe(ev):
        events.append(ev)
        if ev["event"] == "started":
            pids[ev["worker"]] = ev["pid"]  # from the actor's where() method
        if ev["event"] == "chunk":
            chunks[ev["worker"]] = ev["shards"]
        if ev["event"] == "shard" and not killed and ev["shard"] != chunks[ev["worker"]][-1]:
            killed.append((ev["worker"], ev["shard"]))  # its chunk's next shard is being searched now
            os.kill(pids[ev["worker"]], signal.SIGKILL)

    # shards 1-3 to do, in chunks [1, 2] and [3] (both workers busy); pool 1: a worker
    # searches its chunk's shards one after the other
    out = _without(reference, tmp_path / "run", (1, 2, 3))
    s = _run(out, pool=1, scale=Scale(ray="auto", workers=2, chunk_shards=2, cache_dir=CACHE, observer=observe))
    _assert_complete(out, reference[1])
    (worker, first), = killed
    lost = [e for e in events if e["event"] == "lost"]
    assert [(e["worker"], e["shards"]) for e in lost] == [(worker, [first + 1])], lost
    banked = [e["shard"] for e in events if e["event"] == "shard"]
    assert sorted(banked) == [1, 2, 3]  # each shard banked once: the first one was not redone
    assert s["session"]["workers_lost"] == 1 and s["session"]["shards_redone"] == 1
    assert s["session"]["terrains"] == 3


def test_local_processes_write_the_same_shards_without_ray(reference, tmp_path):
    out = tmp_path / "run"
    code = ("import sys, cloning.app.cli\n"
            "from cloning.app.instruct_commands import add_instruct_arguments, run_instruct\n"
            "import argparse\n"
            "p = argparse.ArgumentParser(); add_instruct_arguments(p)\n"
            "rc = run_instruct(p.parse_args(sys.argv[1:]))\n"
            "print('RAY', sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))\n"
            "sys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, *FLAGS, "--out", str(out), "--pool", "2", "--workers", "2"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "EMU_JAX_CACHE": CACHE})
    assert r.returncode == 0, r.stderr
    assert "RAY []" in r.stdout
    _assert_complete(out, reference[1])
    man = json.load(open(out / "manifest.json"))
    assert len(man["summary"]["session"]["workers"]) == 2


def test_killed_driver_resumes_in_one_process(reference, tmp_path):
    out = _without(reference, tmp_path / "run", (1, 2, 3))  # chunks [1, 2] and [3]: work left after any shard
    driver = subprocess.Popen([sys.executable, "-m", "cloning.app.instruct_commands", *FLAGS, "--out", str(out), "--pool", "1",
                               "--workers", "2"], cwd=ROOT, stderr=subprocess.DEVNULL,
                              env={**os.environ, "EMU_JAX_CACHE": CACHE})
    deadline = time.monotonic() + 240
    while not any(os.path.exists(out / f) for f in SHARDS[1:]):  # a shard under its own name (renamed, complete)
        assert driver.poll() is None and time.monotonic() < deadline, "no shard before the deadline"
        time.sleep(0.05)
    workers = _children(driver.pid)
    assert len(workers) == 2
    os.kill(driver.pid, signal.SIGKILL)
    driver.wait()
    deadline = time.monotonic() + 30  # each worker ends (within ~1 s) once its driver is gone
    while any(map(_running, workers)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(map(_running, workers))
    s = _run(out)  # one process takes the stale lock over and does the rest
    assert 0 <= s["session"]["terrains"] < 3
    _assert_complete(out, reference[1])


def test_a_worker_that_keeps_failing_is_reported(tmp_path):
    starts = []

    def observe(ev):
        if ev["event"] == "started":
            starts.append(ev["pid"])
            os.kill(ev["pid"], signal.SIGKILL)  # every start of the worker dies at once

    with pytest.raises(WorkerFailed) as e:
        _run(tmp_path / "run", scale=Scale(workers=1, max_retries=1, observer=observe))
    msg = str(e.value)
    assert len(starts) == 2  # one retry, then the report
    assert f"worker 0 (pid {starts[-1]}" in msg and "2 times in a row" in msg and "SIGKILL" in msg, msg
    man = json.load(open(tmp_path / "run" / "manifest.json"))
    assert not man["complete"] and man["shards"] == []
