"""Evaluation harness: baselines on both backends, flat ground vs a wall, held-out seeds,
Wilson intervals, the oracle, the Human Expert loader and the report folder.

Cheap by design: one short flat terrain and one walled terrain (2.6 m corridors), native
episodes of at most 30 cycles, MJX with 4 robots and 3 cycles on the session's MJX backend
(`loop_backend` of tests/conftest.py: flat ground and a 15 cm step, whose rollout program
the JAX loop tests compile too), oracle decisions with small search budgets."""

import json
import os

import numpy as np
import pytest

import emu_mjx
from cloning.evaluate.controllers import AlwaysForward, Observation
from cloning.evaluate.harness import EpisodeConfig, EpisodeResults, check_disjoint, run_episodes
from cloning.evaluate.stats import wilson_interval
from emu_mjx import TerrainSpec, build_terrain, flat_spec, random_sequence_specs
from search.astar import SearchConfig
from search.default_mdp import DefaultMDP
from search.oracle import AStarOracle, OracleConfig

FLAT, WALL = 0, 1
STEP = 1  # the MJX tests' second terrain: `loop_terrains`' 15 cm step (their FLAT is flat ground too)
BASELINES = (AlwaysForward(), DefaultMDP())
# small oracle: one 0.5 m weighted search of at most 48 node expansions per decision
SMALL_ORACLE = OracleConfig(search=SearchConfig(best_progress=0.15, batch_nodes=8), ladder=((0.5, 48),))


def _wall_spec():
    """A 0.3 m wall (three wheel radii and more) across the whole corridor at x in [1.2, 1.4) m
    (the grid follows 1 m of flat ground)."""
    h = np.zeros((11, 11))
    h[:, 2:4] = 0.3
    return TerrainSpec(kind="grid", heights=h.tolist())


@pytest.fixture(scope="module")
def terrains():
    return [build_terrain(flat_spec(length=3.1)), build_terrain(_wall_spec())]


@pytest.fixture(scope="module")
def native(terrains):
    return emu_mjx.make_backend("native", terrains)


@pytest.fixture(scope="module")
def mjx(loop_backend):
    """The session's MJX backend on `loop_terrains` (flat ground, a 15 cm step): its batch-8
    rollout program is the one the JAX loop tests' harness runs compile (tests/conftest.py)."""
    return loop_backend


# ---- episodes ------------------------------------------------------------------------


@pytest.mark.parametrize("controller", BASELINES, ids=lambda c: c.name)
def test_baselines_native_flat_and_wall(native, terrains, controller):
    r = run_episodes(controller, native, [FLAT, WALL], EpisodeConfig(step_budget=30))
    assert isinstance(r, EpisodeResults) and r.n == 2
    assert r.outcome[0] == "goal", r.outcome  # flat ground: straight through
    assert r.poses[0, r.steps[0], 0] >= terrains[FLAT].corridor.x_end
    assert r.outcome[1] != "goal"  # the wall cannot be climbed or passed
    assert np.nanmax(r.poses[1, :, 0]) < 1.4


def test_always_forward_flat_succeeds_wall_fails(native):
    r = run_episodes(AlwaysForward(), native, [FLAT, WALL], EpisodeConfig(step_budget=30))
    assert r.outcome[0] == "goal"
    # against the wall it fails; in this simulator the front wheels climb the wall face and
    # the robot tips over backwards (flipped) rather than stalling (stuck)
    assert r.outcome[1] in ("flipped", "stuck")
    assert np.all(r.actions[r.actions >= 0] == 1)
    assert r.steps[0] <= 12  # 2.1 m at ~0.225 m per forward


@pytest.mark.parametrize("controller", BASELINES, ids=lambda c: c.name)
def test_baselines_complete_on_mjx(mjx, controller):
    k = [FLAT, STEP, FLAT, STEP]
    r = run_episodes(controller, mjx, k, EpisodeConfig(step_budget=3))
    assert r.n == 4 and set(r.outcome) <= {"goal", "flipped", "stuck", "left_corridor", "budget"}
    assert np.all(r.steps == 3) and np.all(r.actions >= 0)
    assert np.all(np.isfinite(r.poses))
    assert np.all(r.poses[[0, 2], 3, 0] - r.poses[[0, 2], 0, 0] > 0.3)  # 3 cycles of progress on flat ground


def test_oracle_completes_episodes_native(native):
    oracle = AStarOracle(native, config=SMALL_ORACLE)
    r = run_episodes(oracle, native, [FLAT, WALL], EpisodeConfig(step_budget=2))
    assert r.n == 2 and np.all(r.steps == 2) and np.all(r.actions >= 0)
    assert r.actions[0, 0] == 1  # forward on flat ground


def test_oracle_completes_episodes_mjx(mjx):
    # every backend call cut to the episode batch size (4): reuses the episodes' compilation
    cfg = OracleConfig(search=SearchConfig(best_progress=0.15, batch_nodes=8), ladder=((0.2, 8),), chunk=4)
    r = run_episodes(AStarOracle(mjx, config=cfg), mjx, [FLAT, STEP, FLAT, STEP], EpisodeConfig(step_budget=1))
    assert r.n == 4 and np.all(r.steps == 1) and np.all(r.actions[:, 0] == 1)


# ---- the oracle ----------------------------------------------------------------------


def test_oracle_picks_forward_on_flat_ground(native, terrains):
    import jax

    keys = np.asarray(jax.random.split(jax.random.PRNGKey(0), 1), np.uint32)
    rest = native.teleport(np.array([FLAT]), native.terrains.starts[[FLAT]], keys)
    oracle = AStarOracle(native, np.array([FLAT]), SMALL_ORACLE)
    obs = Observation(pose=rest.pose, corridor=native.terrains.corridors[[FLAT]], step=0, states=rest.state)
    state = oracle.reset(1)
    a, state = oracle.act(state, obs)
    assert a.tolist() == [1]
    assert state.searches.tolist() == [1] and state.fallbacks.tolist() == [0]
    assert 1 <= state.expansions[0] <= 48
    # ended robots (NaN pose) are not searched; no rest states is a clear error
    nan_obs = Observation(pose=np.full((1, 3), np.nan), corridor=obs.corridor, states=rest.state)
    assert oracle.act(oracle.reset(1), nan_obs)[1].searches.tolist() == [0]
    with pytest.raises(ValueError, match="rest states"):
        oracle.act(state, Observation(pose=rest.pose, corridor=obs.corridor))


def test_oracle_config_errors():
    with pytest.raises(ValueError, match="ladder"):
        OracleConfig(ladder=((1.0, 0),))
    with pytest.raises(ValueError, match="fallback_action"):
        OracleConfig(fallback_action=9)


# ---- seeds and statistics ------------------------------------------------------------


def test_training_and_evaluation_seeds_must_be_disjoint():
    train = random_sequence_specs(3, 1)
    check_disjoint(train, random_sequence_specs(3, 2))  # held-out seed: fine
    with pytest.raises(ValueError, match="overlap"):
        check_disjoint(train, random_sequence_specs(5, 1)[2:])
    with pytest.raises(ValueError, match="overlap"):
        check_disjoint(train, [train[0].fields[1]])  # one shared field is enough


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(8, 40)
    # 8/40 by hand: centre (0.2 + z^2/80) / (1 + z^2/40) = 0.2263, half width 0.1213
    assert lo == pytest.approx(0.1050, abs=1e-4) and hi == pytest.approx(0.3476, abs=1e-4)
    for n in (1, 10, 30, 300, 1000):  # exactly 0 and 1 at the ends: 0/300 lies inside 0/10's interval
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


# ---- Human Expert --------------------------------------------------------------------


def _human_episode(tid, status, mode="evaluation", steps=3):
    from search.traces import Episode

    S = steps
    pose = np.stack([0.5 + 0.2 * np.arange(S), np.full(S, 0.55), np.zeros(S)], 1)
    return Episode(tid, "human", flat_spec().to_json(), 0, 2, status, np.zeros((S, 11)), np.zeros((S, 10)), pose,
                   pose + [0.2, 0, 0], np.ones(S, np.int64), np.zeros(S, np.int64), np.full(S, np.nan),
                   np.zeros(S, np.int64), np.full(S, 4.8), np.zeros((S, 2), np.uint32),
                   {"mode": mode, "complete": True})


def test_human_runs_load_as_results(tmp_path):
    from cloning.evaluate.human import load_human_results
    from search.traces import write_traces

    ev = tmp_path / "evaluation"
    for i, (status, mode) in enumerate([("solved", "evaluation"), ("failed:stuck", "evaluation"),
                                        ("failed:steps", "evaluation"), ("solved", "demonstration")]):
        write_traces(ev / f"s2_t{i:05d}_x.parquet", [_human_episode(i, status, mode, steps=3 + i)])
    h = load_human_results(tmp_path)  # the console's --out folder works too
    assert h.results.controller == "Human Expert"
    assert h.results.outcome.tolist() == ["goal", "stuck", "budget"]
    assert h.results.successes == 1 and h.results.steps.tolist() == [3, 4, 5]
    assert len(h.skipped) == 1 and "demonstration" in h.skipped[0][1]
    assert h.results.poses.shape == (3, 6, 3) and np.isnan(h.results.poses[0, 4:]).all()
    assert load_human_results(ev, step_budget=2).results.outcome.tolist() == ["budget", "stuck", "budget"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no finished human evaluation run"):
        load_human_results(tmp_path / "empty")


# ---- the report ----------------------------------------------------------------------


def _fake(name, outcomes):
    n = len(outcomes)
    poses = np.zeros((n, 3, 3))
    poses[:, :, 0] = np.linspace(0.5, 1.0, 3)
    return EpisodeResults(name, np.array(outcomes), np.full(n, 2, np.int32), poses, np.ones((n, 2), np.int32))


def test_report_writes_its_files(tmp_path, terrains):
    from cloning.evaluate.recordings import Recording
    from cloning.evaluate.report import write_report

    results = {"Always Forward": _fake("Always Forward", ["goal", "stuck", "stuck", "flipped"]),
               "Default MDP": _fake("Default MDP", ["goal", "goal", "left_corridor", "budget"]),
               "J48 autonomous": _fake("J48 autonomous", ["goal", "goal", "goal", "stuck"])}
    rec = Recording("J48 autonomous, episode 0", terrains[WALL], results["J48 autonomous"].poses[0],
                    results["J48 autonomous"].actions[0], "goal")
    cfg = {"seeds": {"evaluation": 2, "train": 1}, "episodes": np.int64(4), "episode": EpisodeConfig()}
    paths = write_report(results, str(tmp_path), cfg, {"J48 autonomous": "x <= 0.1: forward\n"}, [rec])
    names = sorted(os.path.relpath(os.path.join(d, f), tmp_path) for d, _, fs in os.walk(tmp_path) for f in fs)
    assert names == ["config.json", "failures.png", "recordings/j48_autonomous_episode_0.rrd", "results.json",
                     "rules/j48_autonomous.txt", "success_rate.png", "summary.md"]  # no temporary files left
    md = open(paths["summary"]).read()
    assert "| Always Forward | baseline | 4 | 1 | 25.0 % |" in md and "| J48 autonomous | learned | 4 | 3 |" in md
    assert "vs Default MDP" in md and "x <= 0.1: forward" in md
    assert json.load(open(paths["config"]))["episode"]["step_budget"] == 60
    res = json.load(open(paths["results"]))
    assert [r["name"] for r in res["controllers"]] == ["Always Forward", "Default MDP", "J48 autonomous"]
    assert len(res["significance"]) == 4
    for p in (paths["success_chart"], paths["failure_chart"]):
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert os.path.getsize(paths["recordings"][0]) > 1000
    with pytest.raises(ValueError, match="JSON"):
        write_report(results, str(tmp_path / "bad"), {"x": object()})


def test_report_is_complete_without_rerun(tmp_path, terrains, monkeypatch):
    """rerun-sdk is optional: without it the report has everything but the recordings,
    and says so once; every file is readable by others (0644)."""
    import stat
    import sys

    from cloning.evaluate.recordings import Recording
    from cloning.evaluate.report import write_report

    monkeypatch.setitem(sys.modules, "rerun", None)  # as if it were not installed
    results = {"Always Forward": _fake("Always Forward", ["goal", "stuck"])}
    rec = Recording("AF, episode 0", terrains[WALL], results["Always Forward"].poses[0],
                    results["Always Forward"].actions[0], "goal")
    with pytest.warns(UserWarning, match="rerun-sdk is not installed"):
        paths = write_report(results, str(tmp_path), {}, None, [rec])
    assert paths["recordings"] == [] and os.path.isfile(paths["summary"])
    for p in (paths["summary"], paths["results"], paths["config"], paths["success_chart"]):
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o644


def test_report_answers_the_papers_question():
    """The report's verdict follows scipy's Fisher test: beats / cannot be told apart /
    is beaten by, for the best learned controller against each baseline."""
    from scipy.stats import fisher_exact

    from cloning.evaluate.tables import answer_lines, significance, summary_rows

    def res(name, k, n):
        return _fake(name, ["goal"] * k + ["stuck"] * (n - k))

    results = {"Always Forward": res("Always Forward", 30, 100), "Default MDP": res("Default MDP", 58, 100),
               "A* Oracle": res("A* Oracle", 20, 20), "tree A": res("tree A", 60, 100),
               "tree B": res("tree B", 45, 100)}
    lines = answer_lines(summary_rows(results), significance(results))
    text = "\n".join(lines)
    assert "**tree A**, 60/100" in text
    p_af = fisher_exact([[60, 40], [30, 70]])[1]
    p_mdp = fisher_exact([[60, 40], [58, 42]])[1]
    assert p_af < 0.05 < p_mdp
    line = {b: next(x for x in lines if x.startswith(f"- vs {b} ")) for b in ("Always Forward", "Default MDP", "A* Oracle")}
    assert "+30.0 points" in line["Always Forward"] and "beats it" in line["Always Forward"]
    assert "Learned controllers that beat it: 2 of 2" in line["Always Forward"]  # 45/100 vs 30/100: p = 0.04
    assert f"p = {p_mdp:.3f}" in line["Default MDP"] and "cannot be told apart" in line["Default MDP"]
    assert "is beaten by it" in line["A* Oracle"] and "fewer episodes" in text
    assert answer_lines(summary_rows({"Always Forward": results["Always Forward"]}), []) == []


def test_report_compares_each_tree_with_and_without_its_stuck_rule():
    """The Robot Stuck section: success and stuck counts with scipy's Fisher test, and the
    rule's changed actions counted from the recorded plain actions and poses."""
    from scipy.stats import fisher_exact

    from cloning.evaluate.harness import EpisodeResults
    from cloning.evaluate.tables import stuck_rule_markdown, stuck_rule_rows

    T = 3
    poses = np.zeros((4, T + 1, 3))
    poses[0, 2, 0] = 0.10  # episode 0 moves 10 cm after its second action
    actions = np.ones((4, T), np.int32)
    actions[0, 1] = 2  # the rule changed the second action of episode 0 ...
    actions[1, 0] = 0  # ... and the first of episode 1, which did not move the robot
    plain = np.ones((4, T), np.int32)
    on = EpisodeResults("Autonomous / PD / Robot Stuck", np.array(["goal", "goal", "stuck", "goal"]),
                        np.full(4, T), poses, actions, plain)
    off = EpisodeResults("Autonomous / PD / no Robot Stuck", np.array(["stuck", "stuck", "stuck", "goal"]),
                         np.full(4, T), poses, np.ones((4, T), np.int32))
    rows = stuck_rule_rows({on.controller: on, off.controller: off, "Always Forward": off})
    assert len(rows) == 1 and rows[0]["tree"] == "Autonomous / PD"
    r = rows[0]
    assert (r["success_with"], r["success_without"], r["stuck_with"], r["stuck_without"]) == (3, 1, 1, 3)
    assert r["p_stuck"] == pytest.approx(fisher_exact([[1, 3], [3, 1]])[1])
    assert (r["decisions"], r["changed"], r["changed_and_moved"]) == (12, 2, 1)
    assert "| Autonomous / PD | 3/4 / 1/4 |" in "\n".join(stuck_rule_markdown(rows))
    assert stuck_rule_rows({off.controller: off}) == []
    # a DAgger iteration ships with the rule: "<tree>" pairs with "<tree> / no Robot Stuck"
    dagger = stuck_rule_rows({"Autonomous / PD / DAgger 1": on, "Autonomous / PD / DAgger 1 / no Robot Stuck": off})
    assert [(d["tree"], d["stuck_with"], d["stuck_without"]) for d in dagger] == [("Autonomous / PD / DAgger 1", 1, 3)]
