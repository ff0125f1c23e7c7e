"""Instructor labels on workers (issue 18, search.labels.label_states_sharded): the states cut
into parts labelled by 2 local worker processes equal `label_states` over all of them in one
process, field for field, also when a worker is killed (kill -9) while it holds a part."""

import dataclasses
import os
import signal

import numpy as np
import pytest

from emu_mjx import build_terrain, make_backend
from emu_mjx.sim import RestState
from search.astar import SearchConfig
from search.batch import terrain_specs
from search.distributed import Scale
from search.instructor import fold_key, instructor_key
from search.labels import Labels, label_keys, label_states, label_states_sharded

CFG = SearchConfig(max_expansions=120, batch_nodes=4, heuristic_weight=2.0)


@pytest.fixture(scope="module")
def states():
    """Three small stepfields and six rest states on them (the settled starts and one turn
    from each), their keys, and the labels of all six in one process."""
    specs = terrain_specs(3, 5, kind="small")
    be = make_backend("native", [build_terrain(s) for s in specs])
    k = np.arange(3)
    rest = be.teleport(k, be.terrains.starts[k], np.stack([fold_key(instructor_key(1, int(i)), 0) for i in k]))
    turned = be.run_actions(k, rest.state, np.full(3, 4, np.int32), np.stack([fold_key(instructor_key(1, int(i)), 9)
                                                                              for i in k]), be.terrains.x_end[k])
    st = RestState(np.concatenate([rest.state.qpos, turned.state.qpos]),
                   np.concatenate([rest.state.qvel, turned.state.qvel]))
    kk, pose = np.concatenate([k, k]), np.concatenate([rest.pose, turned.pose])
    keys = label_keys(3, kk, np.arange(6))
    return specs, kk, st, pose, keys, label_states(be, kk, st, pose, keys, CFG, pool=4)


def _assert_equal(a: Labels, b: Labels):
    for f in dataclasses.fields(Labels):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f.name


def test_two_workers_give_the_single_process_labels_even_with_one_killed(states):
    specs, k, st, pose, keys, reference = states
    assert reference.labelled.any()
    events, killed = [], []

    def observe(ev):
        events.append(ev)
        if ev["event"] == "chunk" and not killed:
            killed.append(ev["worker"])
            os.kill(next(e["pid"] for e in events[::-1] if e["event"] == "started" and e["worker"] == ev["worker"]),
                    signal.SIGKILL)

    labels = label_states_sharded(specs, k, st, pose, keys, CFG, pool=4, scale=Scale(workers=2, observer=observe),
                                  parts=3)
    _assert_equal(labels, reference)
    lost = [e for e in events if e["event"] == "lost"]
    assert [e["worker"] for e in lost] == killed and "SIGKILL" in lost[0]["error"], lost
    assert sorted(e["shard"] for e in events if e["event"] == "shard") == [0, 1, 2]


def test_bad_inputs_are_refused_naming_them(states):
    specs, k, st, pose, keys, _ = states
    with pytest.raises(ValueError, match="expected 6 states"):
        label_states_sharded(specs, k, st, pose[:3], keys, CFG, scale=Scale(workers=2))
    with pytest.raises(ValueError, match="parts: expected an integer >= 1"):
        label_states_sharded(specs, k, st, pose, keys, CFG, scale=Scale(workers=2), parts=0)
