"""`emu compare`'s numbers: Holm's correction against a hand-computed reference, the Fisher
tests against Default MDP on the same episodes, the table and figure, and the command line."""

import warnings

import numpy as np
import pytest
from scipy.stats import fisher_exact

from cloning.app.cli import build_parser
from cloning.app.compare import CompareConfig, compare_chart, compare_markdown, holm_table
from cloning.evaluate.harness import EpisodeResults
from cloning.evaluate.stats import holm
from search.oracle import OracleConfig as AStarOracleConfig


def test_holm_matches_a_hand_computed_reference():
    # sorted: 0.005 x4 = 0.02; 0.01 x3 = 0.03; 0.03 x2 = 0.06; 0.04 x1 = 0.04 -> max(0.06, 0.04) = 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # capped at 1, monotone in the sorted order, ties keep their order
    assert holm([0.5, 0.4, 0.4]) == pytest.approx([1.0, 1.0, 1.0])
    assert holm([0.2]) == [0.2] and holm([]) == []
    with pytest.raises(ValueError, match="p_values"):
        holm([0.1, 1.5])


def _results(name, outcomes):
    outcomes = np.asarray(outcomes)
    n = len(outcomes)
    return EpisodeResults(name, outcomes, np.full(n, 5), np.zeros((n, 2, 3)), np.zeros((n, 1), np.int32))


@pytest.fixture()
def results():
    g = np.random.default_rng(0)
    out = {}
    for name, p, n in (("Always Forward", 0.35, 60), ("Default MDP", 0.55, 60), ("CART / PD / Robot Stuck", 0.7, 60),
                       ("A* Oracle", 0.95, 20)):
        out[name] = _results(name, np.where(g.random(n) < p, "goal", np.where(g.random(n) < 0.5, "stuck",
                                                                                  "left_corridor")))
    return out


def test_fisher_against_default_mdp_on_the_same_episodes_and_holm(results):
    rows = {r["name"]: r for r in holm_table(results)}
    ref = results["Default MDP"].outcome == "goal"
    ps = []
    for name in ("Always Forward", "CART / PD / Robot Stuck", "A* Oracle"):
        r, n = rows[name], results[name].n
        k = int(np.sum(results[name].outcome == "goal"))
        want = fisher_exact([[k, n - k], [int(ref[:n].sum()), n - int(ref[:n].sum())]])[1]
        assert r["p_value"] == pytest.approx(want) and r["reference_successes"] == int(ref[:n].sum())
        ps.append(want)
    for name, p in zip(("Always Forward", "CART / PD / Robot Stuck", "A* Oracle"), holm(ps)):
        assert rows[name]["p_holm"] == pytest.approx(p)
    assert rows["Default MDP"]["p_value"] is None and rows["Default MDP"]["p_holm"] is None
    assert rows["A* Oracle"]["n"] == 20 and rows["CART / PD / Robot Stuck"]["stuck"] + \
        rows["CART / PD / Robot Stuck"]["left_corridor"] + rows["CART / PD / Robot Stuck"]["successes"] == 60


def test_table_and_figure(results, tmp_path):
    rows = holm_table(results)
    timing = {"CART / PD / Robot Stuck": {"p50_ms": 1.9, "p90_ms": 2.4, "n": 20}}
    md = compare_markdown(rows, {"CART / PD / Robot Stuck": {"size": "12 leaves", "exportable": True, "train_s": 0.5}},
                   timing, "# t")
    line = next(ln for ln in md.splitlines() if ln.startswith("| CART"))
    assert "1.9 (2.4)" in line and "12 leaves (numpy-only package)" in line and "| 60 |" in line
    assert len([ln for ln in md.splitlines() if ln.startswith("| ")]) == 1 + len(results)
    png = compare_chart(rows, timing, str(tmp_path / "c.png"))
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with warnings.catch_warnings():  # --timing-cycles 0: no time panel values, no log-axis warning
        warnings.simplefilter("error")
        compare_chart(rows, {}, str(tmp_path / "untimed.png"))


def test_command_line():
    args = build_parser().parse_args(["compare", "--run", "r", "--episodes", "7", "--learners", "svm,mlp",
                                      "--map-astar-episodes", "3", "--map-unknown", "pessimistic",
                                      "--map-astar-backend", "mjx", "--map-astar-weight", "2"])
    assert (args.episodes, args.learners, args.map_astar_episodes, args.map_unknown,
            args.map_astar_backend, args.map_astar_weight) == (7, "svm,mlp", 3, "pessimistic", "mjx", 2.0)
    with pytest.raises(ValueError, match="--map-astar-backend"):
        CompareConfig("r", "o", map_astar_backend="gpu")
    with pytest.raises(ValueError, match="--map-astar-weight"):
        CompareConfig("r", "o", map_astar_weight=0.5)
    with pytest.raises(ValueError, match="--learners"):
        CompareConfig("r", "o", learners=("lwr",))
    with pytest.raises(ValueError, match="--episodes"):
        CompareConfig("r", "o", episodes=0)


def test_map_astar_weight_reaches_its_searches_and_episode_key():
    """--map-astar-weight sets the map A*'s weighted A* (its name and cached-episode key
    say so); the default keeps the oracle's search and the name and key of before."""
    from cloning.app.compare import controller_entries
    from cloning.app.pipeline import PipelineConfig

    def map_entry(w):
        cfg = CompareConfig("r", "o", learners=(), clones=False, map_astar_episodes=2, map_astar_weight=w)
        return [e for e in controller_entries(cfg, PipelineConfig(), None, None) if e.info["kind"] == "map_astar"][0]

    plain, weighted = map_entry(1.0), map_entry(2.0)
    assert plain.controller.oracle.search.heuristic_weight == 1.0 and plain.controller.name == "A* on its map (flat unknown)"
    assert weighted.controller.oracle.search.heuristic_weight == 2.0
    assert weighted.info["search"]["search"]["heuristic_weight"] == 2.0 and "w=2" in weighted.controller.name
    assert plain.info["search"] == AStarOracleConfig().to_dict()


def test_decision_times_warm_up_and_states():
    """One untimed warm-up decision unless asked not to; the state after each timed one."""
    from cloning.app.compare import decision_times

    class Counter:
        def reset(self, batch):
            return 0

        def act(self, state, obs):
            calls.append(obs)
            return np.ones(1, np.int32), state + 1

    calls, states = [], []
    t = decision_times(Counter(), ["a", "b", "c"], states=states)
    assert calls == ["a", "a", "b", "c"] and states == [1, 2, 3] and t["n"] == 3
    calls.clear()
    assert decision_times(Counter(), ["a", "b"], warm_up=False)["n"] == 2 and calls == ["a", "b"]
