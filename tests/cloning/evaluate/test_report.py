"""The report's recordings (chosen episodes, simulated again with full attitude and the
controller's sensor views), its learning curve and its figures' marks."""

import json
import os

import numpy as np
import pytest

from cloning.core.features import planes_deviations_spec
from cloning.evaluate.harness import EpisodeConfig, EpisodeResults
from cloning.evaluate.stats import wilson_interval

EC = EpisodeConfig(step_budget=10, seed=5)
CELL = 0.01


def _fake(name, outcomes):
    n = len(outcomes)
    poses = np.zeros((n, 3, 3))
    poses[:, :, 0] = np.linspace(0.5, 1.0, 3)
    return EpisodeResults(name, np.array(outcomes), np.full(n, 2, np.int32), poses, np.ones((n, 2), np.int32))


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A cloned controller whose tree turns on the measured heading error (so its Robot
    Stuck memory and the sensor noise matter) and Always Forward, run by the harness on
    three Irregular terrains (episode order 2, 0, 1, 2), with their rest states."""
    from cloning.deploy.export import export_controller
    from cloning.evaluate.cloned import ClonedController, make_sensor
    from cloning.evaluate.controllers import AlwaysForward
    from cloning.evaluate.harness import run_episodes
    from cloning.learn.learners import fit_learner
    from emu_mjx import build_terrain, make_backend, sequence_spec

    d = len(planes_deviations_spec())
    X = np.random.default_rng(0).normal(scale=0.3, size=(200, d)).astype(np.float32)
    y = np.where(X[:, 2] > 0, 1, 3)  # feature 2: heading_error
    pkg = export_controller(fit_learner("j48", X, y), str(tmp_path_factory.mktemp("pkg") / "tree"),
                            extractor="planes_deviations")
    terrains = [build_terrain(sequence_spec(seed=s, flat_before=0.5)) for s in (101, 102, 103)]  # on the fields at once
    backend = make_backend("native", terrains)
    k = np.array([2, 0, 1, 2])
    sense = make_sensor(terrains, cell=CELL, seed=EC.seed)
    results = {c.name: run_episodes(c, backend, k, EC, sense=sense, record_states=True)
               for c in (ClonedController(pkg, "tree"), AlwaysForward())}
    return terrains, k, results, pkg


def test_pick_recordings_takes_a_success_and_a_failure_per_controller():
    from cloning.evaluate.recordings import pick_recordings

    results = {"A": _fake("A", ["stuck", "goal", "goal", "left_corridor"]),
               "B": _fake("B", ["stuck", "flipped", "stuck"]),
               "Oracle": _fake("Oracle", ["goal"]), "Human": _fake("Human", ["goal", "stuck"])}
    terrains = ["t0", "t1", "t2", "t3"]
    recs = pick_recordings(results, terrains, {"A": [3, 2, 1, 0], "B": [0, 1, 2], "Oracle": [0]}, 2)
    got = [(r.name.split(",")[0], r.outcome, r.terrain) for r in recs]
    # A: its first success (episode 1, terrain 2) and first failure; B: no success, two kinds of
    # failure; the oracle: one episode; the Human (no terrain index) is skipped
    assert got == [("A", "goal", "t2"), ("A", "stuck", "t3"), ("B", "flipped", "t1"), ("B", "stuck", "t0"),
                   ("Oracle", "goal", "t0")]
    assert all(r.replay is None for r in recs)


def test_resimulation_reproduces_the_harness_episode(drive):
    """The recording's episode simulated again from its actions is the harness's: the
    same rest states (so the same roll and pitch), and the package's decisions on the
    re-made frames are the recorded actions, step for step."""
    from cloning.evaluate.recordings import pick_recordings, resimulate

    terrains, k, results, pkg = drive
    recs = pick_recordings(results, terrains, k, 2, episodes=EC, sensor_cell=CELL, packages={"tree": pkg})
    assert {r.name.split(",")[0] for r in recs} == {"tree", "Always Forward"}
    for rec in recs:
        i = rec.replay.episode
        r = results[rec.name.split(",")[0]]
        sim = resimulate(rec)
        steps = int(r.steps[i])
        np.testing.assert_allclose(sim.qpos, r.qpos[i, : steps + 1], rtol=0, atol=1e-9)
        assert sim.deviation < 1e-9
        if rec.replay.package_dir is None:
            assert sim.frames is None
        else:
            assert len(sim.frames) == len(sim.grids) == steps
            np.testing.assert_array_equal(sim.decisions, r.actions[i, :steps])
            assert len(set(sim.decisions.tolist())) > 1  # the test means something: the tree turned and drove
    with pytest.raises(ValueError, match="replay"):
        resimulate(recs[0].__class__(recs[0].name, recs[0].terrain, recs[0].poses))


def _entities(path):
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    return reader, {str(c.entity_path): c for c in reader.stream()}


def test_recording_holds_attitude_views_and_a_blueprint(drive, tmp_path):
    pytest.importorskip("rerun")
    from cloning.evaluate.recordings import pick_recordings, record_episode
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import matrix_to_rpy

    terrains, k, results, pkg = drive
    recs = pick_recordings(results, terrains, k, 1, episodes=EC, sensor_cell=CELL, packages={"tree": pkg})
    tree = next(r for r in recs if r.name.startswith("tree"))
    path = record_episode(str(tmp_path / "tree.rrd"), tree)
    reader, ents = _entities(path)
    assert len(reader.blueprints()) == 1
    for e in ("/sensors/range", "/sensors/reflectance", "/world_model/height_map", "/features/heading_error",
              "/attitude/roll_deg", "/attitude/pitch_deg", "/world/robot", "/world/recorded_track"):
        assert e in ents, e
    # roll as logged == roll of the harness's rest states
    i = tree.replay.episode
    steps = int(results["tree"].steps[i])
    rolls = []
    for c in reader.stream():
        if str(c.entity_path) == "/attitude/roll_deg":
            batch = c.to_record_batch()
            col = next(n for n in batch.schema.names if "scalar" in n.lower())
            rolls += [float(np.asarray(v).ravel()[0]) for v in batch.column(col).to_pylist()]
    want = [np.rad2deg(matrix_to_rpy(R)[0]) for R in quat_to_matrix(results["tree"].qpos[i, : steps + 1, 3:7], np)]
    np.testing.assert_allclose(sorted(rolls), sorted(want), atol=1e-4)
    assert np.ptp(want) > 0.1  # the terrain tilts the robot
    af = next(r for r in recs if r.name.startswith("Always Forward"))
    _, ents = _entities(record_episode(str(tmp_path / "af.rrd"), af))
    assert "/attitude/roll_deg" in ents and "/sensors/range" not in ents  # Always Forward sees nothing


def test_report_has_a_learning_curve_and_says_how_to_open_recordings(tmp_path, drive):
    pytest.importorskip("rerun")
    from cloning.evaluate.recordings import pick_recordings
    from cloning.evaluate.report import write_report
    from cloning.evaluate.tables import selection_curves

    terrains, k, results, pkg = drive
    selection = {"planes_deviations": [{"fraction": 0.5, "examples": 20, "success_rate": 2 / 6},
                                       {"fraction": 1.0, "examples": 40, "success_rate": 5 / 6}],
                 "block_patterns": [{"fraction": 1.0, "examples": 40, "success_rate": None}]}
    curves = selection_curves(selection, 6)
    assert curves == {"Planes and Deviations": [{"examples": 20, "fraction": 0.5, "successes": 2, "n": 6},
                                                {"examples": 40, "fraction": 1.0, "successes": 5, "n": 6}],
                      "Block Patterns": []}
    recs = pick_recordings({"tree": results["tree"]}, terrains, k, 1, episodes=EC, sensor_cell=CELL,
                           packages={"tree": pkg})
    paths = write_report({"tree": results["tree"], "Always Forward": results["Always Forward"]}, str(tmp_path), {},
                         None, recs, learning_curve=curves)
    assert open(paths["learning_curve"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    md = open(paths["summary"]).read()
    lo, hi = wilson_interval(5, 6)
    assert f"| Planes and Deviations | 40 | 5/6 (83.3 %) | {100 * lo:.1f} % - {100 * hi:.1f} % |" in md
    assert "![learning curve](learning_curve.png)" in md
    rel = os.path.relpath(paths["recordings"][0], tmp_path)
    assert f"`rerun {rel}`" in md
    got = json.load(open(paths["results"]))["learning_curve"]
    assert [(r["tree"], r["examples"], r["successes"]) for r in got] == [("Planes and Deviations", 20, 2),
                                                                         ("Planes and Deviations", 40, 5)]
    # one size per tree: no learning curve
    paths = write_report({"tree": results["tree"]}, str(tmp_path / "one"), {}, None, None,
                         learning_curve={"Planes and Deviations": curves["Planes and Deviations"][:1]})
    assert "learning_curve" not in paths and "Learning curve" not in open(paths["summary"]).read()


def test_success_chart_marks_bars_of_another_n(tmp_path):
    """The oracle's 4 episodes among bars of 8 are hatched and starred; bars alike are not."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cloning.evaluate.charts import success_chart
    from cloning.evaluate.tables import summary_rows

    rows = summary_rows({"Always Forward": _fake("Always Forward", ["goal", "stuck"] * 4),
                         "A* Oracle": _fake("A* Oracle", ["goal"] * 4),
                         "tree": _fake("tree", ["goal"] * 6 + ["stuck"] * 2)})
    figs = []
    close = plt.close
    try:
        plt.close = lambda fig=None: figs.append(fig)  # keep the figure to look at it
        success_chart(rows, str(tmp_path / "s.png"))
    finally:
        plt.close = close
    ax = figs[0].axes[0]
    hatches = [p.get_hatch() for p in ax.patches]
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert hatches == [None, "//", None]
    assert labels == ["Always Forward\n(n=8)", "A* Oracle\n(n=4 *)", "tree\n(n=8)"]
    close(figs[0])
