"""The instructor's tail (issue 36, part 4): a long search pops more nodes per backend call.

`search.astar.round_nodes` is the rule (K_eff from the search's own expansions, up to a
cap); a search follows it call by call; a batch run with it writes traces that replay,
resume byte for byte (with another pool too: the rule reads no other search) and record
the setting in the manifest's parameters, so a run with the rule off is another run.
"""

import argparse
import json
import math
import os

import numpy as np
import pytest

import emu_mjx
from cloning.app.instruct_commands import add_instruct_arguments, run_instruct
from emu_mjx import build_terrain, random_sequence_specs
from emu_mjx.sim import RestState
from search.astar import SearchConfig, astar, round_nodes
from search.batch import run_batch, terrain_specs
from search.instructor import InstructorConfig, fold_key, instructor_key
from search.multiplexer import drive
from search.traces import read_traces, table_to_episodes

N, SEED, SHARD = 4, 4, 2
GROWING = SearchConfig(batch_nodes=1, batch_growth=0.5, max_batch_nodes=4, max_expansions=150)


def test_k_eff_keeps_k_for_a_short_search_then_grows_with_its_expansions_up_to_the_cap():
    cfg = SearchConfig(batch_nodes=2, batch_growth=0.125, max_batch_nodes=64)
    es = [0, 1, 16, 23, 24, 40, 100, 511, 512, 4000]
    assert [round_nodes(e, cfg) for e in es] == [2, 2, 2, 2, 3, 5, 12, 63, 64, 64]
    ks = [round_nodes(e, cfg) for e in range(5000)]
    assert all(b >= a for a, b in zip(ks, ks[1:]))  # never shrinks as the search runs on
    off = SearchConfig(batch_nodes=2, batch_growth=0.0)
    assert {round_nodes(e, off) for e in es} == {2}
    assert {round_nodes(e, SearchConfig(batch_nodes=16, max_batch_nodes=8)) for e in es} == {16}  # cap < K: K
    d = SearchConfig()  # the default: on, 1/8 of the expansions, at most 64 nodes per call
    assert (d.batch_growth, d.max_batch_nodes) == (0.125, 64) and round_nodes(10_000, d) == 64


def test_batch_growth_settings_are_checked_and_recorded():
    for bad in (-0.1, math.nan, math.inf, True):
        with pytest.raises(ValueError, match="batch_growth"):
            SearchConfig(batch_growth=bad)
    with pytest.raises(ValueError, match="max_batch_nodes"):
        SearchConfig(max_batch_nodes=0)
    on = SearchConfig(batch_nodes=2, batch_growth=0.25, max_batch_nodes=32)
    assert on.to_dict()["batch_growth"] == 0.25 and SearchConfig.from_dict(on.to_dict()) == on
    off = SearchConfig(batch_growth=0.0)
    assert "batch_growth" not in off.to_dict() and "max_batch_nodes" not in off.to_dict()
    old = {k: v for k, v in SearchConfig().to_dict().items() if k not in ("batch_growth", "max_batch_nodes")}
    assert SearchConfig.from_dict(old).batch_growth == 0.0  # a record from before the rule: searches without it


class _Sizes:
    """The native backend, noting each actions call's size (rollouts)."""

    def __init__(self, backend):
        self.backend, self.terrains, self.sizes = backend, backend.terrains, []

    def run_actions(self, *args):
        self.sizes.append(len(args[0]))
        return self.backend.run_actions(*args)


def test_a_search_pops_at_most_round_nodes_per_call_and_grows():
    t = build_terrain(random_sequence_specs(1, 0)[0])
    be = _Sizes(emu_mjx.make_backend("native", [t]))
    key = fold_key(instructor_key(0, 0), 0)
    start = be.backend.teleport(np.zeros(1, np.int64), np.array([t.start]), key[None])
    cfg = SearchConfig(batch_nodes=1, batch_growth=0.5, max_batch_nodes=6)  # optimal A*: tens of expansions
    r = drive(be, [astar(0, RestState(start.state.qpos, start.state.qvel), t.start[0] + 1.0,
                         fold_key(key, 1), cfg, t.extent[:2])])[0]
    nodes = [s // 8 for s in be.sizes]
    before = np.concatenate([[0], np.cumsum(nodes)[:-1]])
    assert all(n <= round_nodes(int(e), cfg) for n, e in zip(nodes, before))
    assert nodes[0] == 1 and max(nodes) == 6  # K at the start, the cap once it has run long
    assert r.stats.expansions == sum(nodes) and r.stats.calls == len(nodes) < r.stats.expansions


def _run(out, pool=2, config=GROWING):
    return run_batch(str(out), N, SEED, "native", shard_size=SHARD, pool=pool, config=InstructorConfig(search=config),
                     terrain_kind="small", progress=False)


@pytest.fixture(scope="module")
def grown(tmp_path_factory):
    """A batch run with the rule on: (its folder, shard name -> bytes)."""
    out = tmp_path_factory.mktemp("grown") / "run"
    _run(out)
    shards = sorted(os.listdir(out / "shards"))
    return out, {n: (out / "shards" / n).read_bytes() for n in shards}


def test_a_batch_run_with_the_rule_writes_traces_that_replay(grown):
    out, shards = grown
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["summary"]["solved"] == N
    assert man["params"]["instructor"]["search"] == GROWING.to_dict()  # the rule's settings, recorded
    eps = [e for n in shards for e in table_to_episodes(read_traces(out / "shards" / n))]
    assert sum(e.stats["calls"] for e in eps) < sum(e.stats["expansions"] for e in eps)  # K_eff > K = 1 somewhere
    be = emu_mjx.make_backend("native", [build_terrain(s) for s in terrain_specs(N, SEED, "small")])
    for e in eps:  # every step re-simulated from its stored state and key lands on the next stored pose
        res = be.run_actions(np.full(len(e.action), e.terrain_id, np.int64), RestState(e.qpos, e.qvel),
                             e.action.astype(np.int32), e.key, e.goal_x)
        assert np.hypot(*(res.pose[:, :2] - e.next_pose[:, :2]).T).max() <= 0.01 + 1e-9


def test_a_run_with_the_rule_resumes_byte_for_byte_with_another_pool(grown, tmp_path, capsys):
    out, shards = grown
    copy = tmp_path / "run"
    os.makedirs(copy / "shards")
    first = sorted(shards)[0]
    (copy / "shards" / first).write_bytes(shards[first])  # as if killed after its first shard
    s = _run(copy, pool=3)
    assert s["session"]["terrains"] == N - SHARD
    assert {n: (copy / "shards" / n).read_bytes() for n in sorted(os.listdir(copy / "shards"))} == shards
    # the rule off is another search: the folder refuses it, naming the setting
    p = argparse.ArgumentParser()
    add_instruct_arguments(p)
    args = p.parse_args(["--terrains", str(N), "--seed", str(SEED), "--out", str(copy), "--terrain-kind", "small",
                         "--shard-size", str(SHARD), "--batch-nodes", "1", "--max-expansions", "150",
                         "--batch-growth", "0", "--no-progress"])
    assert run_instruct(args) == 2
    assert "batch_growth" in capsys.readouterr().err
