"""The instructor as a labeller (search.labels) against its reference: the 1 m search run alone."""

import numpy as np
import pytest

from emu_mjx import build_terrain, make_backend
from search.astar import SearchConfig
from search.batch import terrain_specs
from search.instructor import fold_key, instructor_key
from search.labels import FATAL_COST, label_keys, label_states
from search.multiplexer import search

CFG = SearchConfig(max_expansions=200, batch_nodes=4, heuristic_weight=2.0)


@pytest.fixture(scope="module")
def states():
    """A native backend over three small stepfields and six rest states on them: the
    settled starts, and the results of one turn from each (off the straight path)."""
    terrains = [build_terrain(s) for s in terrain_specs(3, 5, kind="small")]
    be = make_backend("native", terrains)
    k = np.arange(3)
    rest = be.teleport(k, be.terrains.starts[k], np.stack([fold_key(instructor_key(1, int(i)), 0) for i in k]))
    turned = be.run_actions(k, rest.state, np.full(3, 4, np.int32), np.stack([fold_key(instructor_key(1, int(i)), 9)
                                                                              for i in k]), be.terrains.x_end[k])
    from emu_mjx.sim import RestState

    st = RestState(np.concatenate([rest.state.qpos, turned.state.qpos]),
                   np.concatenate([rest.state.qvel, turned.state.qvel]))
    return be, np.concatenate([k, k]), st, np.concatenate([rest.pose, turned.pose])


def test_labels_are_the_first_actions_of_the_searches_run_alone(states):
    be, k, st, pose = states
    keys = label_keys(3, k, np.arange(len(k)))
    labels = label_states(be, k, st, pose, keys, CFG, pool=2)
    assert labels.labelled.all()
    for j in range(len(k)):
        ref = search(be, int(k[j]), st[[j]], min(pose[j, 0] + 1.0, be.terrains.x_end[k[j]]), keys[j], CFG)
        assert ref.found
        assert labels.action[j] == ref.actions[0]
        assert labels.cost[j] == len(ref.actions)
        assert labels.footprint[j] == pytest.approx(ref.footprint[0])
        assert labels.expansions[j] == ref.stats.expansions
    assert np.all((labels.weight >= 0) & (labels.weight <= FATAL_COST))
    # the pool changes only how many searches share a backend call, not a label
    again = label_states(be, k, st, pose, keys, CFG, pool=6)
    assert np.array_equal(again.action, labels.action) and np.array_equal(again.weight, labels.weight)


def test_a_state_without_a_path_gets_no_label(states):
    be, k, st, pose = states
    tiny = SearchConfig(max_expansions=1, batch_nodes=1, heuristic_weight=2.0)
    labels = label_states(be, k[:2], st[[0, 1]], pose[:2], label_keys(3, k[:2], np.zeros(2, int)), tiny)
    assert list(labels.status) == ["budget", "budget"]
    assert np.all(labels.action == -1) and np.all(labels.cost == -1) and np.isnan(labels.footprint).all()
    assert labels.counts() == {"states": 2, "labelled": 0, "budget": 2, "exhausted": 0, "expansions": 2}


def test_label_keys_depend_on_terrain_and_cycle_only():
    a = label_keys(7, np.array([0, 0, 1]), np.array([0, 1, 0]))
    assert len({tuple(r) for r in a}) == 3
    assert np.array_equal(label_keys(7, np.array([1]), np.array([0]))[0], a[2])
    with pytest.raises(ValueError, match="terrain_id, cycle"):
        label_keys(7, np.zeros(2, int), np.zeros(3, int))


def test_labels_on_mjx_are_the_searches_run_alone_there():
    """The same labeller on the MJX backend (its calls padded to a few compiled sizes)."""
    from emu_mjx.sim import RestState

    terrains = [build_terrain(s) for s in terrain_specs(2, 5, kind="small")]
    be = make_backend("mjx", terrains)
    k = np.arange(2)
    rest = be.teleport(k, be.terrains.starts[k], np.stack([fold_key(instructor_key(1, int(i)), 0) for i in k]))
    cfg = SearchConfig(max_expansions=24, batch_nodes=2, heuristic_weight=2.0)
    keys = label_keys(3, k, np.zeros(2, int))
    labels = label_states(be, k, RestState(np.asarray(rest.state.qpos), np.asarray(rest.state.qvel)),
                          np.asarray(rest.pose), keys, cfg)
    for j in range(2):
        ref = search(be, j, rest.state[[j]], min(float(rest.pose[j, 0]) + 1.0, be.terrains.x_end[j]), keys[j], cfg)
        assert labels.action[j] == (ref.actions[0] if ref.found else -1)
        assert labels.status[j] == ref.status
