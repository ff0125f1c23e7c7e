"""DAgger (cloning.app.dagger) against its references: the harness for the visited states,
the 1 m search run alone for the labels, the exported runtime for the features."""

import dataclasses
import os

import numpy as np
import pytest

from cloning.app import dagger as D
from cloning.app.config import PipelineConfig
from cloning.app.run import prepare_run
from cloning.app.training import TrainingSet, fit_table
from cloning.evaluate.cloned import ClonedController, load_runtime, make_sensor
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.learn.dataset import examples, frame_rng
from emu_mjx import build_terrain, make_backend
from search import SearchConfig
from search.labels import label_keys
from search.multiplexer import search

CFG = PipelineConfig(train_terrains=1, eval_episodes=1, select_episodes=1, step_budget=4,
                     search=SearchConfig(max_expansions=300, heuristic_weight=2.0, batch_nodes=4),
                     extractors=("planes_deviations",), stuck_variants=(True,))
DC = D.DaggerConfig(iterations=2, terrains=2, beta=(0.0,))


def _package(folder, actions) -> str:
    """An exported J48 package fitted on random features -> `actions` (its tree is small)."""
    from cloning.core.features import planes_deviations_spec
    from cloning.deploy.export import export_controller
    from cloning.learn.learners import fit_learner

    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, len(planes_deviations_spec()))).astype(np.float32)
    return export_controller(fit_learner("j48", X, np.resize(actions, 40)), str(folder), extractor="planes_deviations")


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    run = prepare_run(CFG, str(tmp_path_factory.mktemp("run")), progress=False)
    specs = D.dagger_specs(CFG.train_terrains, CFG.train_seed, DC)[:2]
    ids = np.arange(CFG.train_terrains, CFG.train_terrains + 2)
    pkg = _package(tmp_path_factory.mktemp("pkg") / "p", [1, 1, 1, 4])
    it = D.collect_iteration(run, pkg, specs, ids, 1, DC, D.label_search_config(run))
    return run, specs, ids, pkg, it


def test_an_iteration_adds_exactly_the_visited_states_labelled_by_the_instructor(setting):
    run, specs, ids, pkg, it = setting
    terrains = [build_terrain(s) for s in specs]
    be = make_backend("native", terrains)
    seed = DC.seed * 1000 + 1
    sense = make_sensor(terrains, cell=CFG.dataset.sensor_cell,
                        rng=lambda b, t: frame_rng(run.cfg.dataset_config().seed, ids[b], seed, t))
    ref = run_episodes(ClonedController(pkg, "ref"), be, np.arange(2), EpisodeConfig(step_budget=CFG.step_budget,
                       seed=seed), sense=sense, record_states=True)
    assert len(it.cycle) == int(ref.steps.sum()) > 0
    ep = np.repeat(np.arange(2), ref.steps)
    assert np.array_equal(it.qpos, ref.qpos[ep, it.cycle]) and np.array_equal(it.terrain_id, ids[ep])
    # labels: the instructor's search from each state, run alone, gives the same first action
    keys = label_keys(seed, ids[ep], it.cycle)
    for j in (0, len(ep) // 2, len(ep) - 1):
        x_end = be.terrains.x_end[ep[j]]
        r = search(be, int(ep[j]), _state(it, j),
                   min(it.pose[j, 0] + 1.0, x_end), keys[j], D.label_search_config(run))
        assert it.labels.action[j] == (r.actions[0] if r.found else -1)
    # rows: one per labelled state, with the features the exported runtime computed there
    lab = it.labels.labelled
    assert it.table.num_rows == int(lab.sum())
    X, y, _ = examples(it.table, "planes_deviations")
    assert np.array_equal(y, it.labels.action[lab])
    runtime = load_runtime(pkg)
    ctrl = runtime.Controller(runtime.load_model_file(os.path.join(pkg, "emu_controller", "model.json")))
    seen = [ctrl.act(sense(np.arange(2), ref.qpos[:, t], t, [0])[0], explain=False).features
            for t in range(int(ref.steps[0]))]
    rows0 = np.flatnonzero(lab[ep == 0])
    np.testing.assert_array_equal(X[: len(rows0)], np.stack(seen)[rows0])


def _state(it, j):
    from emu_mjx.sim import RestState

    return RestState(it.qpos[[j]], it.qvel[[j]])


def test_beta_executes_the_instructors_labels_made_during_the_episode(setting):
    run, specs, ids, pkg, it = setting
    specs, ids = specs[:1], ids[:1]  # the first terrain: the claim is per state
    mixed = D.collect_iteration(run, pkg, specs, ids, 1, dataclasses.replace(DC, beta=(1.0,)), D.label_search_config(run))
    lab = mixed.labels.labelled
    assert lab.any() and np.array_equal(mixed.executed[lab], mixed.labels.action[lab])
    # the labels made during the episodes are those a batch over the same states gives afterwards
    from search.labels import label_states

    be = make_backend("native", [build_terrain(s) for s in specs])
    ep = mixed.terrain_id - ids[0]
    after = label_states(be, ep, _states(mixed), mixed.pose, label_keys(DC.seed * 1000 + 1, mixed.terrain_id,
                                                                       mixed.cycle), D.label_search_config(run))
    assert np.array_equal(after.action, mixed.labels.action)


def _states(it):
    from emu_mjx.sim import RestState

    return RestState(it.qpos, it.qvel)


def test_dagger_terrains_overlapping_selection_or_evaluation_are_refused(setting):
    run, specs, ids, pkg, it = setting
    bad = dataclasses.replace(run, eval_specs=tuple(specs[:1]))
    base = fit_table(it.table, "planes_deviations", True)
    training = TrainingSet("Autonomous", "", None, {"planes_deviations": 1.0}, {"planes_deviations": {}}, {})
    with pytest.raises(ValueError, match="overlap"):
        D.run_dagger(bad, DC, training, "planes_deviations", base)


def test_interrupted_and_restarted_ends_with_the_same_datasets_and_tree(setting, tmp_path, monkeypatch):
    run, specs, ids, pkg, it = setting
    base = fit_table(it.table, "planes_deviations", True)
    training = TrainingSet("Autonomous", "", None, {"planes_deviations": 1.0}, {"planes_deviations": {}}, {})

    dc = dataclasses.replace(DC, terrains=1)  # two iterations of one terrain each: the claim is about iterations

    def fresh(folder):
        return prepare_run(CFG, str(folder), progress=False)

    whole = D.run_dagger(fresh(tmp_path / "a"), dc, training, "planes_deviations", base)
    real = D.collect_iteration

    def dies_in_iteration_2(run_, package_dir, specs_, ids_, i, *a):
        if i == 2:
            raise KeyboardInterrupt("killed during iteration 2")
        return real(run_, package_dir, specs_, ids_, i, *a)

    monkeypatch.setattr(D, "collect_iteration", dies_in_iteration_2)
    with pytest.raises(KeyboardInterrupt):
        D.run_dagger(fresh(tmp_path / "b"), dc, training, "planes_deviations", base)
    monkeypatch.setattr(D, "collect_iteration", real)
    calls = []
    monkeypatch.setattr(D, "collect_iteration", lambda *a: calls.append(a[4]) or real(*a))
    resumed = D.run_dagger(fresh(tmp_path / "b"), dc, training, "planes_deviations", base)
    assert calls == [2]  # iteration 1 was kept
    for i in (1, 2):
        a = tmp_path / "a" / "dagger" / "planes_deviations" / f"iter-{i:02d}.parquet"
        b = tmp_path / "b" / "dagger" / "planes_deviations" / f"iter-{i:02d}.parquet"
        assert a.read_bytes() == b.read_bytes() and D.load_iteration(str(a)).table.num_rows > 0
    assert whole[-1]["clone"].rules == resumed[-1]["clone"].rules
    model = lambda r: open(os.path.join(r[-1]["clone"].controller.package_dir, "emu_controller", "model.json")).read()
    assert model(whole) == model(resumed)


def test_pipeline_with_dagger_reports_each_iteration_and_more_data_alone(tmp_path):
    import json

    from cloning.app.pipeline import run_pipeline

    # no selection terrains: each tree ships its last iteration, evaluated with its rule and without
    cfg = dataclasses.replace(CFG, train_terrains=2, eval_episodes=2, select_episodes=0, step_budget=5,
                              dagger=dataclasses.replace(CFG.dagger, iterations=1, terrains=1), recordings=0,
                              extractors=("planes_deviations", "block_patterns"), stuck_variants=(True, False))
    run_pipeline(cfg, str(tmp_path), progress=False)
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "## DAgger iterations" in summary and "more data alone" in summary
    assert (tmp_path / "report" / "dagger.png").stat().st_size > 10_000
    curve = json.loads((tmp_path / "dagger" / "curves.json").read_text())["Planes and Deviations"]
    assert [c["iteration"] for c in curve] == [0, 1, None] and sum(c["shipped"] for c in curve) == 1
    results = json.loads((tmp_path / "report" / "results.json").read_text())
    pd_rows = [r for r in results["dagger"] if r["tree"] == "Planes and Deviations"]
    assert [r["iteration"] for r in pd_rows] == [0, 1, None] and len(results["dagger"]) == 6
    assert curve[1]["shipped"]
    pairs = {r["tree"]: r for r in results["robot_stuck"]}
    assert set(pairs) == {f"Autonomous / {t}{d}" for t in ("Planes and Deviations", "Block Patterns")
                          for d in ("", " / DAgger 1")}
    assert pairs["Autonomous / Planes and Deviations / DAgger 1"]["n_without"] == 2
    # iteration 1 adds its labelled rows to the demonstrations; "more data" adds as many demonstrated ones
    rows = D.load_iteration(str(tmp_path / "dagger" / "planes_deviations" / "iter-01.parquet")).table.num_rows
    assert curve[1]["examples"] == curve[0]["examples"] + rows
    it1 = D.load_iteration(str(tmp_path / "dagger" / "planes_deviations" / "iter-01.parquet")).summary()
    assert pd_rows[1]["labels_labelled"] == it1["labelled"] == rows
    assert pd_rows[1]["labels_budget"] == it1["budget"] and pd_rows[0]["labels_budget"] is None
    bp = json.loads((tmp_path / "dagger" / "curves.json").read_text())["Block Patterns"]
    assert [c["iteration"] for c in bp] == [0, 1, None]  # one instructor run serves both trees' "more data"
    more = json.loads((tmp_path / "models" / "more-data-planes_deviations" / "export.json").read_text())["provenance"]
    assert more["more_data"]["examples"] == rows == curve[2]["examples"] - curve[0]["examples"]


def test_bad_dagger_settings_are_refused_before_any_work():
    for field, value, match in (("dagger_beta", (2.0,), "DaggerConfig.beta"),
                                ("dagger_iterations", -1, "DaggerConfig.iterations"),
                                ("dagger_weighting", "heavy", "DaggerConfig.weighting"),
                                ("dagger_terrains", 0, "DaggerConfig.terrains")):
        with pytest.raises(ValueError, match=match):
            PipelineConfig.from_dict({field: value})  # the flat keys of older files, validated by their part


def test_on_mjx_the_clone_drives_in_the_jax_loop_and_its_rows_hold_what_it_saw(tmp_path, loop_terrains, loop_backend):
    """On MJX (beta 0) an iteration's episodes run inside the JAX loop, sensing with the
    JAX replay's keys: the visited states replayed through the dataset (JAX) give rows on
    which the tree picks the action the loop's tree picked there (without the rule). On the
    session's MJX backend (tests/conftest.py: its start-state program compiled once for the
    JAX loop tests); a DAgger iteration's terrains are any terrains of the backend."""
    from cloning.core.tree import predict, tree_from_dict
    from cloning.learn.dataset import build_dataset
    from search.traces import Episode

    cfg = dataclasses.replace(CFG, backend="mjx", step_budget=5)
    run = prepare_run(cfg, str(tmp_path / "run"), progress=False)
    assert run.cfg.dataset_config().backend == "jax"
    terrains = loop_terrains
    specs = [t.spec for t in terrains]
    ids = np.arange(1, 3)
    pkg = _package(tmp_path / "pkg", [1, 1, 3, 0, 2])
    clone = ClonedController(pkg, "clone")
    res = D.drive_clone_jax(run, clone, loop_backend, terrains, ids, 1001)
    ep, cyc = D.visited_states(res)
    assert len(ep) == int(res.steps.sum()) > 0 and np.isfinite(res.qpos[ep, cyc]).all()
    episodes = [Episode(int(ids[n]), "autonomous", s.to_json(), int(s.seed), 1001, str(res.outcome[n]),
                        res.qpos[n, :S], res.qvel[n, :S], res.poses[n, :S], res.poses[n, 1:S + 1], res.actions[n, :S],
                        np.zeros(S, np.int8), np.zeros(S), np.zeros(S, np.int16), np.zeros(S), np.zeros((S, 2), np.uint32))
                for n, (s, S) in enumerate(zip(specs, res.steps))]
    X, _, _ = examples(build_dataset([episodes], run.cfg.dataset_config()), "planes_deviations")
    runtime = load_runtime(pkg)
    tree = tree_from_dict(runtime.load_model_file(os.path.join(pkg, "emu_controller", "model.json"))["tree"])
    agree = predict(tree, X) == res.plain_actions[ep, cyc]
    assert agree.mean() >= 0.9, agree


def _map_reference(run, specs, ids, it, seed: int) -> np.ndarray:
    """(V,) the map A*'s action at each visited state of `it`, -1 where it fell back or did
    not plan: `MapAStar` itself driven by hand, every episode's robot in one batch, fed the
    frames the harness sensed for the clone at those states (their noise from `frame_rng`)."""
    from cloning.evaluate.controllers import Observation
    from cloning.evaluate.map_astar import MapAStar
    from search.oracle import OracleConfig

    terrains = [build_terrain(s) for s in specs]
    dcfg = run.cfg.dataset_config()
    sense = make_sensor(terrains, cell=CFG.dataset.sensor_cell, rng=lambda b, t: frame_rng(dcfg.seed, ids[b], seed, t))
    ep = (it.terrain_id - ids[0]).astype(int)
    steps, B = np.bincount(ep, minlength=len(specs)), len(specs)
    planner = MapAStar(oracle=OracleConfig(seed=seed), feature_params=dcfg.features, sensor_params=dcfg.sensors)
    st = planner.reset(len(specs))
    corridors = np.array([[t.corridor.y_min, t.corridor.y_max] for t in terrains])
    want = {}
    for t in range(int(steps.max())):
        active = np.flatnonzero(steps > t)
        qpos = np.stack([it.qpos[(ep == b) & (it.cycle == t)][0] if b in active else it.qpos[0] for b in range(B)])
        pose = np.stack([it.pose[(ep == b) & (it.cycle == t)][0] if b in active else it.pose[0] for b in range(B)])
        searched, fell = st.searches.copy(), st.fallbacks.copy()
        a, st = planner.act(st, Observation(pose, corridors, sense(np.arange(B), qpos, t, active), step=t))
        for b in active:
            planned = st.searches[b] > searched[b] and st.fallbacks[b] == fell[b]
            want[(b, t)] = int(a[b]) if planned else -1
    return np.array([want[(int(e), int(c))] for e, c in zip(ep, it.cycle)])


def test_map_astar_labels_are_the_map_astar_fed_the_frames_the_clone_saw(setting):
    run, specs, ids, pkg, it = setting
    run = dataclasses.replace(run, cfg=dataclasses.replace(run.cfg, step_budget=2))  # each map A* cycle costs seconds
    specs, ids = specs[:1], ids[:1]  # the first terrain: the claim is per state
    dc = dataclasses.replace(DC, labeller="map_astar")
    m = D.collect_iteration(run, pkg, specs, ids, 1, dc, D.label_search_config(run))
    # the same clone drives the same episode (the instructor's first 2 cycles there): only the labels change
    first = (it.cycle < 2) & (it.terrain_id == ids[0])
    assert np.array_equal(m.qpos, it.qpos[first]) and np.array_equal(m.executed, it.executed[first])
    lab = m.labels.labelled
    assert lab.any() and np.array_equal(m.labels.action, _map_reference(run, specs, ids, m, DC.seed * 1000 + 1))
    assert set(m.labels.status[lab]) == {"found"} and not np.isin(m.labels.status[~lab], ["found"]).any()
    assert np.isfinite(m.labels.footprint[lab]).all() and (m.labels.expansions[lab] > 0).all()
    X, y, _ = examples(m.table, "planes_deviations")
    Xi, _, _ = examples(it.table, "planes_deviations")
    assert np.array_equal(y, m.labels.action[lab])  # one row per labelled state, with its map label
    # the rows' features are the clone's, whoever labels them: a state's row in each table holds the same
    idx = np.flatnonzero(first)  # m's states among it's
    row_m, row_i = np.cumsum(lab) - 1, np.cumsum(it.labels.labelled) - 1
    both = np.flatnonzero(lab & it.labels.labelled[idx])
    assert len(both) and np.array_equal(X[row_m[both]], Xi[row_i[idx[both]]], equal_nan=True)  # NaN: unknown
    # with beta 1 the map A*'s labels, made during the episodes, are executed, and are those made by hand after
    mixed = D.collect_iteration(run, pkg, specs, ids, 1, dataclasses.replace(dc, beta=(1.0,)), D.label_search_config(run))
    ml = mixed.labels.labelled
    assert ml.any() and np.array_equal(mixed.executed[ml], mixed.labels.action[ml])
    assert np.array_equal(mixed.labels.action, _map_reference(run, specs, ids, mixed, DC.seed * 1000 + 1))


def test_the_default_labeller_keeps_the_stored_settings_and_fingerprints(setting):
    import json

    from cloning.app.run import fingerprint

    run, specs, ids, pkg, it = setting
    # the settings and an iteration's stage inputs as they were before the labeller existed
    assert D.DaggerConfig().to_dict() == {"iterations": 0, "terrains": 6, "beta": (0.5,), "weighting": "none",
                                          "label_footprint": None, "seed": 44, "pool": None}
    inputs = D.iteration_inputs(run, DC, 1, pkg, specs, ids)
    assert set(inputs) == {"controller", "terrains", "ids", "dagger", "search", "backend", "sensor_cell", "step_budget",
                           "dataset", "iteration"} and inputs["dagger"] == {"seed": DC.seed, "beta": 0.0}
    other = D.iteration_inputs(run, dataclasses.replace(DC, labeller="map_astar"), 1, pkg, specs, ids)
    assert other["dagger"]["labeller"] == "map_astar" and fingerprint(other) != fingerprint(inputs)
    # config files without the key read as the instructor; with it, back as written
    assert PipelineConfig.from_dict({"dagger": {"iterations": 1}}).dagger.labeller == "instructor"
    cfg = dataclasses.replace(CFG, dagger=dataclasses.replace(DC, labeller="map_astar"))
    assert PipelineConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="DaggerConfig.labeller"):
        PipelineConfig.from_dict({"dagger": {"labeller": "oracle"}})


def test_three_label_searches_label_the_same_states_by_their_majority_and_keep_the_agreement(setting, tmp_path):
    from collections import Counter

    from search.labels import repeat_keys

    run, specs, ids, pkg, it = setting
    dc = dataclasses.replace(DC, label_searches=3)
    it3 = D.collect_iteration(run, pkg, specs[:1], ids[:1], 1, dc, D.label_search_config(run))  # the first terrain
    V = len(it3.cycle)
    assert np.array_equal(it3.qpos, it.qpos[:V]) and np.all(it.terrain_id[V:] != ids[0])  # beta 0: the same states
    be = make_backend("native", [build_terrain(specs[0])])
    keys = repeat_keys(label_keys(DC.seed * 1000 + 1, it3.terrain_id, it3.cycle), 3)
    for j in (V - 1,):  # the majority of the three searches run alone (the last state: off the start)
        runs = [search(be, 0, _state(it, j), min(it.pose[j, 0] + 1.0, be.terrains.x_end[0]), keys[r * V + j],
                       D.label_search_config(run)) for r in range(3)]
        outcome = [int(r.actions[0]) if r.found else -1 for r in runs]
        assert outcome[0] == it.labels.action[j]  # repeat 0: the single search's label
        (top, n), = Counter(outcome).most_common(1)
        assert it3.labels.action[j] == (top if 2 * n > 3 else -1) and it3.labels.agreement[j] == pytest.approx(n / 3)
    lab = it3.labels.labelled
    assert it3.table.num_rows == int(lab.sum()) and np.array_equal(examples(it3.table, "planes_deviations")[1],
                                                                   it3.labels.action[lab])
    # the agreement is stored with the labels; an iteration written before it existed reads as one search's
    D.save_iteration(str(tmp_path / "it3.parquet"), it3)
    assert np.array_equal(D.load_iteration(str(tmp_path / "it3.parquet")).labels.agreement, it3.labels.agreement)
    D.save_iteration(str(tmp_path / "old.parquet"), it)
    with np.load(tmp_path / "old.parquet.npz") as z:
        np.savez(tmp_path / "old.parquet.npz", **{k: z[k] for k in z.files if k != "label_agreement"})
    old = D.load_iteration(str(tmp_path / "old.parquet"))
    assert np.array_equal(old.labels.action, it.labels.action) and np.all(old.labels.agreement == 1.0)
    # one search is the default: written nowhere, so earlier runs' config.json and provenance stay as they were
    assert "label_searches" not in PipelineConfig().to_dict()["dagger"]
    assert PipelineConfig.from_dict(dataclasses.replace(CFG, dagger=dc).to_dict()).dagger == dc
    with pytest.raises(ValueError, match="DaggerConfig.label_searches"):
        D.DaggerConfig(label_searches=0)
