"""Issue 6: the same configuration and seeds give the same report numbers on one backend."""

import json

import numpy as np

from cloning.evaluate.controllers import AlwaysForward
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.evaluate.report import write_report
from emu_mjx import build_terrain, make_backend, random_sequence_specs
from search.default_mdp import DefaultMDP


def _report(tmp_path, name):
    terrains = [build_terrain(s) for s in random_sequence_specs(3, seed=5)]
    be = make_backend("native", terrains)
    cfg = EpisodeConfig(step_budget=12, seed=3)
    results = {c.name: run_episodes(c, be, np.arange(3), cfg) for c in (AlwaysForward(), DefaultMDP())}
    out = tmp_path / name
    write_report(results, str(out), {"seed": 3})
    return results, json.loads((out / "results.json").read_text())


def test_same_seeds_same_report_numbers(tmp_path):
    r1, j1 = _report(tmp_path, "a")
    r2, j2 = _report(tmp_path, "b")
    assert j1 == j2
    for name in r1:
        np.testing.assert_array_equal(r1[name].poses, r2[name].poses)
        np.testing.assert_array_equal(r1[name].actions, r2[name].actions)
