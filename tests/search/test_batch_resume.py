"""Integrity of `emu instruct` resumes (issue 14): damaged, foreign and old shards are redone,
a missing manifest is rebuilt only from this run's shards, a lock keeps a second run off
the folder (a stale one is taken over), a refused resume changes nothing. The reference is
an uninterrupted run: every resumed folder must end with its shard files byte for byte."""

import argparse
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from cloning.app.instruct_commands import add_instruct_arguments, run_instruct
from search.astar import SearchConfig
from search.batch import run_batch
from search.instructor import InstructorConfig
from search.shards import LOCK_NAME
from search.traces import read_traces, table_to_episodes, write_traces

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
N, SEED, SHARD, EXPANSIONS = 4, 4, 2, 150
WEIGHT, NODES = 2.0, 4  # weighted A*, 4 nodes a call: 68 expansions for the 4 terrains (default: 16 nodes, 244)
SHARDS = [f"shards/traces-{g:05d}.parquet" for g in range(N // SHARD)]


def _argv(out, **over):
    flags = {"terrains": N, "seed": SEED, "out": out, "terrain-kind": "small", "shard-size": SHARD, "pool": 2,
             "max-expansions": EXPANSIONS, "heuristic-weight": WEIGHT, "batch-nodes": NODES, **over}
    return [a for k, v in flags.items() for a in (f"--{k}", str(v))] + ["--no-progress"]


def _run(out, seed=SEED, pool=2, expansions=EXPANSIONS):
    cfg = InstructorConfig(search=SearchConfig(max_expansions=expansions, heuristic_weight=WEIGHT, batch_nodes=NODES))
    return run_batch(str(out), N, seed, "native", shard_size=SHARD, pool=pool, config=cfg, terrain_kind="small",
                     progress=False)


def _files(folder) -> dict:
    """relative path -> bytes of every file below folder."""
    out = {}
    for base, _, names in os.walk(folder):
        for n in names:
            p = os.path.join(base, n)
            with open(p, "rb") as f:
                out[os.path.relpath(p, folder)] = f.read()
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run: (its folder, relative path -> bytes of its shards)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    _run(out)
    files = _files(out)
    assert sorted(f for f in files if f.startswith("shards")) == SHARDS
    return out, {f: files[f] for f in SHARDS}


@pytest.fixture
def copy(reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    return out


def _assert_complete(out, reference):
    """Every terrain exactly once, the shards byte-identical to the uninterrupted run's,
    the manifest complete and listing each shard's real sha256; no lock, no temporary."""
    files = _files(out)
    assert sorted(f for f in files if f.startswith("shards")) == SHARDS
    for f in SHARDS:
        assert files[f] == reference[1][f], f
    ids = [m["terrain_id"] for f in SHARDS for m in read_traces(os.path.join(out, f)).episodes]
    assert sorted(ids) == list(range(N))
    man = json.loads(files["manifest.json"])
    assert man["complete"] and man["summary"]["terrains"] == N
    assert [s["file"] for s in man["shards"]] == SHARDS
    assert [s["sha256"] for s in man["shards"]] == [hashlib.sha256(files[f]).hexdigest() for f in SHARDS]
    assert LOCK_NAME not in files and not [f for f in files if ".tmp." in f]


def _redo_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("instruct: redoing")]


def _invert_qpos_bytes(path, n=40) -> None:
    """Invert n bytes inside the qpos column's dictionary page (the values themselves)."""
    col = pq.ParquetFile(path).metadata.row_group(0).column(pq.read_schema(path).names.index("qpos"))
    mid = (col.dictionary_page_offset + col.data_page_offset) // 2
    raw = bytearray(open(path, "rb").read())
    raw[mid:mid + n] = bytes(b ^ 0xFF for b in raw[mid:mid + n])
    with open(path, "wb") as f:
        f.write(raw)


def test_damaged_shard_bytes_are_redone(reference, copy, capsys):
    p = copy / SHARDS[1]
    _invert_qpos_bytes(p)
    good = pq.read_table(reference[0] / SHARDS[1]).column("qpos").combine_chunks().flatten().to_numpy()
    bad = pq.read_table(p).column("qpos").combine_chunks().flatten().to_numpy()  # Parquet reads it ...
    assert not np.array_equal(good, bad)  # ... with wrong values
    with pytest.raises(ValueError, match="content hash mismatch"):
        read_traces(p)
    capsys.readouterr()
    s = _run(copy, pool=3)  # another pool: a terrain's trace does not depend on it
    (line,) = _redo_lines(capsys.readouterr().err)
    assert "traces-00001" in line and "damaged" in line
    assert s["session"]["terrains"] == SHARD
    _assert_complete(copy, reference)


def test_shards_of_another_run_or_an_older_emu_are_redone(reference, copy, capsys):
    # shard 0: a well-formed shard (valid hash) written by a run with seed 5
    tf = read_traces(copy / SHARDS[0])
    write_traces(copy / SHARDS[0], table_to_episodes(tf), {**tf.metadata, "params": {**tf.metadata["params"], "seed": 5}})
    # shard 1: as the code before content hashes wrote it (no emu.trace.sha256)
    t = pq.read_table(copy / SHARDS[1])
    meta = {k: v for k, v in t.schema.metadata.items() if k != b"emu.trace.sha256"}
    pq.write_table(t.replace_schema_metadata(meta), copy / SHARDS[1])
    assert read_traces(copy / SHARDS[1]).digest is None
    capsys.readouterr()
    s = _run(copy)
    lines = _redo_lines(capsys.readouterr().err)
    assert len(lines) == 2 and "traces-00000" in lines[0] and "seed: 5 -> 4" in lines[0]
    assert "traces-00001" in lines[1] and "no content hash" in lines[1]
    assert s["session"]["terrains"] == N
    _assert_complete(copy, reference)


def test_deleted_manifest_and_another_seed_adopt_nothing(reference, copy, capsys):
    os.remove(copy / "manifest.json")
    before = _files(copy)
    with pytest.raises(ValueError, match="other parameters") as e:
        _run(copy, seed=5)
    msg = str(e.value)
    assert "no manifest.json" in msg and "seed: 4 -> 5" in msg and msg.count("->") == 1  # only the differing key
    assert _files(copy) == before  # nothing deleted, nothing adopted, no manifest written
    # the shards' own arguments rebuild the manifest from them, redoing nothing
    capsys.readouterr()
    s = _run(copy)
    assert s["session"]["terrains"] == 0 and not _redo_lines(capsys.readouterr().err)
    _assert_complete(copy, reference)


def test_refused_resume_changes_no_file(reference, copy, capsys):
    os.remove(copy / SHARDS[1])  # as if killed before shard 1
    stray = copy / "shards" / ".traces-00001.parquet.x1y2.tmp.parquet"
    stray.write_bytes(b"half a file")
    before = _files(copy)
    with pytest.raises(ValueError, match="other parameters") as e:
        _run(copy, expansions=EXPANSIONS + 1)
    msg = str(e.value)
    assert f"instructor.search.max_expansions: {EXPANSIONS} -> {EXPANSIONS + 1}" in msg and msg.count("->") == 1
    assert len(msg) < 300
    assert _files(copy) == before
    # the same from the command line: one line on stderr, status 2
    parser = argparse.ArgumentParser()
    add_instruct_arguments(parser)
    capsys.readouterr()
    assert run_instruct(parser.parse_args(_argv(str(copy), seed=5))) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "seed: 4 -> 5" in err and err.count("->") == 1
    assert _files(copy) == before


def test_truncated_manifest_is_an_error_naming_the_file(reference, copy):
    m = copy / "manifest.json"
    m.write_bytes(m.read_bytes()[:100])
    before = _files(copy)
    with pytest.raises(ValueError, match=r"manifest\.json.*not valid JSON"):
        _run(copy)
    assert _files(copy) == before
    m.write_text('["not", "a manifest"]')
    with pytest.raises(ValueError, match=r"manifest\.json.*not an emu-instruct-manifest"):
        _run(copy)


def test_a_second_run_on_the_folder_is_refused(reference, copy, capsys):
    out = copy
    os.remove(out / SHARDS[1])  # the first run (another process) resumes the folder: shard 1 to search
    env = {**os.environ, "PYTHONPATH": ROOT}
    first = subprocess.Popen([sys.executable, "-m", "cloning.app.instruct_commands", *_argv(str(out))], cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        lock, deadline = out / LOCK_NAME, time.time() + 120
        while first.poll() is None and time.time() < deadline:  # wait for the first run to hold the folder
            if lock.exists() and f'"pid": {first.pid},' in lock.read_text():
                break
            time.sleep(0.01)
        first.send_signal(signal.SIGSTOP)  # frozen while holding the lock: the two runs overlap
        assert json.loads(lock.read_text())["pid"] == first.pid
        before = _files(out)
        with pytest.raises(ValueError, match=f"in use by another emu instruct \\(pid {first.pid}"):
            _run(out)
        assert _files(out) == before
        first.send_signal(signal.SIGCONT)
        _, err = first.communicate(timeout=300)
        assert first.returncode == 0, err
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    _assert_complete(out, reference)


def test_stale_lock_is_taken_over(reference, copy, capsys):
    os.remove(copy / SHARDS[1])  # killed with -9 before shard 1: its lock is left behind
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    (copy / LOCK_NAME).write_text(json.dumps({"pid": gone.pid, "start": "1", "host": socket.gethostname()}))
    capsys.readouterr()
    s = _run(copy)
    err = capsys.readouterr().err
    assert f"taking over the lock {str(copy / LOCK_NAME)!r} of a run that is gone (pid {gone.pid})" in err
    assert s["session"]["terrains"] == SHARD
    _assert_complete(copy, reference)
    # a lock whose PID now belongs to another process (this one, started at another time)
    (copy / LOCK_NAME).write_text(json.dumps({"pid": os.getpid(), "start": "-1", "host": socket.gethostname()}))
    assert _run(copy)["session"]["terrains"] == 0
    assert f"pid {os.getpid()})" in capsys.readouterr().err
    _assert_complete(copy, reference)


def test_a_run_from_a_later_terrain_writes_the_traces_a_run_from_0_writes(reference, tmp_path):
    """`first_terrain`: terrains 2, 3 demonstrated alone are those of the run over 0..3 (the
    module's uninterrupted reference run)."""
    whole_dir = reference[0]
    cfg = InstructorConfig(search=SearchConfig(max_expansions=EXPANSIONS, heuristic_weight=WEIGHT, batch_nodes=NODES))
    run_batch(str(tmp_path / "later"), 2, SEED, "native", shard_size=SHARD, pool=2, config=cfg, terrain_kind="small",
              progress=False, first_terrain=2)
    whole = table_to_episodes(read_traces(str(whole_dir / SHARDS[1])))
    later = table_to_episodes(read_traces(str(tmp_path / "later" / SHARDS[0])))
    assert [e.terrain_id for e in later] == [2, 3]
    for a, b in zip(whole, later):
        assert a.terrain_spec == b.terrain_spec and np.array_equal(a.qpos, b.qpos) and np.array_equal(a.action, b.action)
    params = json.loads((tmp_path / "later" / "manifest.json").read_text())["params"]
    assert params["first_terrain"] == 2
    assert "first_terrain" not in json.loads((whole_dir / "manifest.json").read_text())["params"]


def test_a_pool_below_one_is_refused_before_any_work(tmp_path):
    """`--pool -1` once spun at full CPU with "0 searching" until killed (issue 40): refused
    in one line, no folder made."""
    for pool in (-1, 0, 2.5, True):
        with pytest.raises(ValueError, match="pool: expected an integer >= 1"):
            run_batch(str(tmp_path / "x"), 2, SEED, "native", pool=pool, terrain_kind="small", progress=False)
    assert not (tmp_path / "x").exists()
