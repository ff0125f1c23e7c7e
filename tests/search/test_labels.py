"""The instructor as a labeller (search.labels) against its reference: the 1 m search run alone."""

import dataclasses

import numpy as np
import pytest

from emu_mjx import build_terrain, make_backend
from search.astar import SearchConfig
from search.batch import terrain_specs
from search.instructor import fold_key, instructor_key
from search.labels import (
    FATAL_COST,
    REPEAT_SALT,
    Labels,
    agreement_counts,
    label_keys,
    label_states,
    majority_labels,
    majority_of,
    repeat_keys,
)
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


def test_labels_on_mjx_are_the_searches_run_alone_there(loop_backend):
    """The same labeller on the MJX backend (its calls padded to a few compiled sizes): the
    session's (tests/conftest.py, flat ground and a 15 cm step), whose 8-run program the JAX
    loop tests compile for their start states."""
    from emu_mjx.sim import RestState

    be = loop_backend
    k = np.arange(2)
    rest = be.teleport(k, be.terrains.starts[k], np.stack([fold_key(instructor_key(1, int(i)), 0) for i in k]))
    # one node a call: the labeller's calls (both searches in flight) run 16 rollouts and each
    # search alone 8, the size the teleport compiled, so the test compiles two MJX programs, not three
    cfg = SearchConfig(max_expansions=24, batch_nodes=1, heuristic_weight=2.0)
    keys = label_keys(3, k, np.zeros(2, int))
    labels = label_states(be, k, RestState(np.asarray(rest.state.qpos), np.asarray(rest.state.qvel)),
                          np.asarray(rest.pose), keys, cfg)
    for j in range(2):
        ref = search(be, j, rest.state[[j]], min(float(rest.pose[j, 0]) + 1.0, be.terrains.x_end[j]), keys[j], cfg)
        assert labels.action[j] == (ref.actions[0] if ref.found else -1)
        assert labels.status[j] == ref.status


def _majority(outcomes):
    """The reference vote: (the outcome of more than half of them, or "tie"; its share, or the largest share)."""
    from collections import Counter

    (top, n), = Counter(outcomes).most_common(1)
    return (top if 2 * n > len(outcomes) else "tie"), n / len(outcomes)


def test_three_searches_label_each_state_by_the_majority_of_three_searches_run_alone(states):
    import jax

    be, k, st, pose = states
    pick = [5]  # a turned state whose three searches do not all agree (unanimity: test_a_tie_gets_no_label...)
    k, st, pose = k[pick], st[pick], pose[pick]
    keys = label_keys(3, k, np.array(pick))
    labels = majority_labels(be, k, st, pose, keys, 3, CFG, pool=6)
    N = len(k)
    # the reference keys: repeat 0 the state's own key, repeat r fold_in(fold_in(key, REPEAT_SALT), r) (JAX)
    ref_keys = [[np.asarray(keys[j]) if r == 0 else np.asarray(jax.random.fold_in(jax.random.fold_in(
        keys[j], REPEAT_SALT), r), np.uint32) for r in range(3)] for j in range(N)]
    assert len({tuple(map(int, key)) for row in ref_keys for key in row}) == 3 * N
    assert np.array_equal(repeat_keys(keys, 3), np.stack([ref_keys[j][r] for r in range(3) for j in range(N)]))
    split = 0
    for j in range(N):
        runs = [search(be, int(k[j]), st[[j]], min(pose[j, 0] + 1.0, be.terrains.x_end[k[j]]), ref_keys[j][r], CFG)
                for r in range(3)]
        outcome = [int(r.actions[0]) if r.found and len(r.actions) else "exhausted" if r.found else r.status
                   for r in runs]
        split += len(set(outcome)) > 1
        top, share = _majority(outcome)
        assert labels.agreement[j] == pytest.approx(share)
        assert labels.expansions[j] == sum(r.stats.expansions for r in runs)
        if top == "tie":
            assert labels.status[j] == "tie" and labels.action[j] == -1 and labels.weight[j] == 0
        elif isinstance(top, int):
            first = runs[outcome.index(top)]
            assert labels.action[j] == top and labels.status[j] == "found"
            assert labels.cost[j] == len(first.actions) and labels.footprint[j] == pytest.approx(first.footprint[0])
        else:
            assert labels.action[j] == -1 and labels.status[j] == top
    assert split >= 1  # some state's three searches disagree: the vote is not vacuous
    c = agreement_counts(labels, 3)
    assert c["unanimous"] + c["majority"] + c["tie"] == N == c["states"] and c["unanimous"] == N - split


def test_one_search_is_todays_label(states):
    be, k, st, pose = states
    keys = label_keys(3, k[:2], np.arange(2))
    one = majority_labels(be, k[:2], st[[0, 1]], pose[:2], keys, 1, CFG, pool=2)
    ref = label_states(be, k[:2], st[[0, 1]], pose[:2], keys, CFG, pool=2)
    for f in dataclasses.fields(Labels):
        a, b = getattr(one, f.name), getattr(ref, f.name)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f.name
    assert np.all(one.agreement == 1.0)
    assert np.array_equal(repeat_keys(keys, 1), keys)


def test_a_tie_gets_no_label_and_is_marked():
    """majority_of on hand-made votes of 3 searches x 4 states, against the rule worked by hand."""
    votes = np.array([[2, 1, -1, 0], [2, 4, -1, 0], [5, -1, 3, 0]])  # (R, N): state 1 ties (1, 4, no path)
    status = np.where(votes >= 0, "found", np.array([["found", "found", "budget", "found"],
                                                     ["found", "budget", "exhausted", "found"],
                                                     ["found", "exhausted", "found", "found"]]))
    flat = lambda a: a.reshape(-1)
    footprint = np.where(votes >= 0, 1.0 + np.arange(12).reshape(3, 4), np.nan)
    lab = Labels(flat(votes).astype(np.int32), flat(status), flat(footprint),
                 flat(np.where(votes >= 0, 5, -1)).astype(np.int32), np.full(12, 2.0), np.arange(12, dtype=np.int64),
                 flat(np.where(votes >= 0, 0.5, 0.0)))
    m = majority_of(lab, 3)
    assert m.action.tolist() == [2, -1, -1, 0]
    assert m.status.tolist() == ["found", "tie", "budget", "found"]
    assert m.agreement.tolist() == pytest.approx([2 / 3, 1 / 3, 2 / 3, 1.0])
    assert m.footprint[0] == 1.0 and np.isnan(m.footprint[1:3]).all() and m.footprint[3] == 4.0  # the first search's
    assert m.cost.tolist() == [5, -1, -1, 5] and m.weight.tolist() == [0.5, 0.0, 0.0, 0.5]
    assert m.expansions.tolist() == [0 + 4 + 8, 1 + 5 + 9, 2 + 6 + 10, 3 + 7 + 11]
    assert not m.labelled[1]
    assert agreement_counts(m, 3) == {"searches": 3, "states": 4, "unanimous": 1, "majority": 2, "tie": 1,
                                      "agreement": pytest.approx(2 / 3)}
    assert majority_of(lab, 1) is lab
    with pytest.raises(ValueError, match="searches"):
        majority_of(lab, 0)
    with pytest.raises(ValueError, match="R = 5"):
        majority_of(lab, 5)
