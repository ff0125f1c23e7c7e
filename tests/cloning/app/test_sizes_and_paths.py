"""Issue 40: sizes refused with a one-line estimate of the memory they would need (terrains,
pools, batch sizes; a --config file and the flags alike), and paths checked before any work
(`emu simreal --package /nonexistent` was still fitting after 60 s). The estimate's parts are
checked against the real arrays and models they stand for."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import run_cli

from emu_mjx.terrain_specs import available_memory, check_memory

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
HUGE = 10**13  # terrains: 10^13 x 300 B = 2.7 PiB, more than any machine has


def test_sizes_past_memory_and_bad_paths_are_one_line_before_any_work(tmp_path):
    j = lambda *p: str(tmp_path.joinpath(*p))
    (tmp_path / "huge.json").write_text(json.dumps({"train_terrains": HUGE}))
    (tmp_path / "k.json").write_text(json.dumps({"search": {"batch_nodes": HUGE, "max_expansions": HUGE}}))
    (tmp_path / "replay.json").write_text(json.dumps({"backend": "mjx", "dataset": {"batch": HUGE}}))
    (tmp_path / "notpkg" / "emu_controller").mkdir(parents=True)
    small = ["--seed", "1", "--terrain-kind", "small", "--no-progress"]
    cases = [  # (arguments, what the one line must hold)
        (["instruct", "--terrains", str(HUGE), "--out", j("inst"), *small], ["terrains:", "would need about"]),
        (["instruct", "--terrains", "2", "--out", j("inst"), "--batch-nodes", str(HUGE), "--max-expansions",
          str(HUGE), *small], ["SearchConfig.batch_nodes:", "would need about"]),
        (["instruct", "--terrains", "2", "--out", j("inst"), "--pool", "1000", "--batch-nodes", str(10**6),
          "--max-expansions", str(10**6), *small], ["pool and batch_nodes:", "would need about"]),
        (["instruct", "--terrains", "2000000", "--out", j("inst"), *small], ["terrains: expected an integer in"]),
        (["pipeline", "--train-terrains", str(HUGE), "--out", j("p")], ["--train-terrains", "would need about"]),
        (["pipeline", "--config", j("huge.json"), "--out", j("p")], ["PipelineConfig.train_terrains", "would need"]),
        (["pipeline", "--config", j("k.json"), "--out", j("p")], ["SearchConfig.batch_nodes", "would need about"]),
        (["pipeline", "--batch-nodes", str(HUGE), "--config", j("k.json"), "--out", j("p")],
         ["SearchConfig.batch_nodes", "would need about"]),
        (["pipeline", "--config", j("replay.json"), "--out", j("p")], ["DatasetConfig.batch", "would need about"]),
        (["simreal", "--package", j("no_such_package"), "--out", j("sr")], ["--package", "not an exported"]),
        (["simreal", "--package", j("notpkg"), "--out", j("sr")], ["--package", "model.json"]),
        (["simreal", "--calibration", j("no_such.json"), "--out", j("sr")], ["calibration", "no_such.json"]),
        (["sysid", "--logs", j("no_such_logs")], ["--logs", "no such folder"]),
        (["compare", "--run", j("no_such_run")], ["--run", "no config.json"]),
        (["stuck-pf", "--run", j("no_such_run")], ["no_such_run", "not a pipeline run folder"]),
        (["export", "--dataset", j("no_such.parquet"), "--out", j("ex")], ["no_such.parquet"]),
    ]
    wrong = []
    for args, wants in cases:  # the `emu` command's own main, in this process (tests/cli_helpers.py)
        r = run_cli(args, cwd=tmp_path)
        if r.code != 2 or len(r.err_lines) != 1 or not all(w in r.err_lines[0] for w in wants):
            wrong.append((" ".join(args[:3]), r.code, r.err[-300:]))
        assert "fitting" not in r.out  # simreal: refused before the fit
    assert not wrong, wrong
    for made in ("inst", "p", "sr", "ex"):  # refused before any folder was made
        assert not os.path.exists(j(made)), made


def test_the_checks_refuse_past_available_memory_and_accept_below():
    from cloning.app.config import PipelineConfig
    from search import SearchConfig
    from search.batch import TERRAIN_BYTES, check_batch_memory, rollout_bytes

    avail = available_memory()
    assert avail is not None and 0 < avail <= os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    with pytest.raises(ValueError, match=r"^x: 3 things would need about .* of memory; .* is available$"):
        check_memory("x", 4 * avail, "3 things")
    check_memory("x", avail // 8, "a few things")  # fits: nothing raised
    cfg = SearchConfig()
    n = 4 * avail // TERRAIN_BYTES  # terrains alone past memory
    with pytest.raises(ValueError, match=rf"^terrains: {n} terrains \({TERRAIN_BYTES} B each"):
        check_batch_memory(n, 4, cfg, "native")
    check_batch_memory(avail // TERRAIN_BYTES // 8, 1, cfg, "mjx")  # an eighth of memory: accepted
    calls = 4 * avail // (cfg.call_nodes() * 8 * rollout_bytes("native"))  # a pool whose first call is past it
    with pytest.raises(ValueError, match=rf"^pool and batch_nodes: {calls} searches at once"):
        check_batch_memory(calls, calls, cfg, "native")
    with pytest.raises(ValueError, match="^PipelineConfig.instruct_pool and search.batch_nodes: "):
        PipelineConfig(train_terrains=min(calls, 10**6), instruct_pool=calls)
    from cloning.app.config import with_settings

    for key, value, field in (("dagger.terrains", 10**9, "PipelineConfig.dagger:"),  # ids past the sequences
                              ("stuck_sweep.terrains", 10**9, "PipelineConfig.stuck_sweep:"),
                              ("eval_episodes", 10**6 + 1, "PipelineConfig.eval_episodes: expected an integer in")):
        with pytest.raises(ValueError, match=f"^{field}"):
            with_settings(PipelineConfig.small_dagger(), {key: value})
    for c in (PipelineConfig(), PipelineConfig.full(), PipelineConfig.small_dagger()):  # the shipped sizes fit
        check_batch_memory(c.train_terrains, c.instruct_pool or 4, c.search, c.backend)


def test_the_estimates_parts_are_the_real_arrays_and_models(tmp_path):
    """ROLLOUT_BYTES is what a real backend call's arrays hold per rollout; MODEL_COPY_BYTES
    (the native backend's model copy per rollout) is the resident memory such copies take."""
    from emu_mjx import RestState, build_terrain, draw_terrain_specs, make_backend
    from emu_mjx.sim_native import MODEL_COPY_BYTES
    from search.astar import ROLLOUT_BYTES
    from search.instructor import fold_key, instructor_key

    be = make_backend("native", [build_terrain(s) for s in draw_terrain_specs("small", 1, 1)], nthread=1)
    B = 16
    k = np.zeros(B, np.int64)
    keys = np.stack([fold_key(instructor_key(1, 0), i) for i in range(B)]).astype(np.uint32)
    start = be.teleport(k, np.tile(np.array([[0.2, 0.0, 0.0]]), (B, 1)), keys)
    state = RestState(np.asarray(start.state.qpos, np.float64), np.asarray(start.state.qvel, np.float64))
    actions, goal_x = np.arange(B, dtype=np.int32) % 8, np.full(B, 1.0)
    res = be.run_actions(k, state, actions, keys, goal_x=goal_x)
    request = sum(a.nbytes for a in (k, keys, state.qpos, state.qvel, actions, goal_x))
    result = sum(np.asarray(a).nbytes for a in (res.state.qpos, res.state.qvel, res.pose, res.tilt, res.outcome,
                                                res.at_rest))
    assert (request + result) / B == ROLLOUT_BYTES
    assert be.model.nbuffer < MODEL_COPY_BYTES  # the model's own buffer is part of each copy
    code = ("import copy, sys; from emu_mjx import build_terrain, draw_terrain_specs, make_backend\n"
            "be = make_backend('native', [build_terrain(s) for s in draw_terrain_specs('small', 1, 1)], nthread=1)\n"
            "rss = lambda: int(open('/proc/self/statm').read().split()[1]) * 4096\n"
            "r0 = rss(); ms = [copy.copy(be.model) for _ in range(300)]; print((rss() - r0) / 300)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env={**os.environ, "PYTHONPATH": ROOT})
    per_copy = float(r.stdout.split()[-1])
    assert 0.7 * MODEL_COPY_BYTES < per_copy < 1.5 * MODEL_COPY_BYTES, per_copy
