"""DAgger's labeller "policy" (cloning.app.policy_labels): a teacher labels the visited states,
against references computed apart: the teacher's features made frame by frame with
`cloning.core.features.step_extractor` from the harness's own frames, its `predict_proba` on them."""

import dataclasses
import json
import os

import numpy as np
import pytest

from cloning.app import dagger as D
from cloning.app.config import PipelineConfig
from cloning.app.run import fingerprint, prepare_run
from cloning.app.training import TrainingSet, fit_table
from cloning.core import features as F
from cloning.core import world_model as W
from cloning.evaluate.cloned import ClonedController, make_sensor
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.evaluate.learner_controller import camera_of
from cloning.learn.dataset import examples, frame_rng
from cloning.learn.learners import fit_learner
from cloning.learn.teacher import load_teacher, save_teacher
from emu_mjx import build_terrain, make_backend
from search import SearchConfig

CFG = PipelineConfig(train_terrains=1, eval_episodes=1, select_episodes=1, step_budget=6,
                     search=SearchConfig(max_expansions=300, heuristic_weight=2.0, batch_nodes=4),
                     extractors=("planes_deviations",), stuck_variants=(True,))
TEACHER_EXTRACTOR = "height_patch"  # the student tree's is planes_deviations: the row must hold both


def _package(folder) -> str:
    """An exported J48 package (planes_deviations) of random features -> forward / turns."""
    from cloning.deploy.export import export_controller

    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, len(F.planes_deviations_spec()))).astype(np.float32)
    return export_controller(fit_learner("j48", X, np.resize([1, 1, 1, 4], 40)), str(folder),
                             extractor="planes_deviations")


def _teacher_file(path, X, seed: int = 0) -> str:
    """A small MLP on height_patch features X (n, d) whose choice depends on them: forward where
    the most varying known feature is above its median, else a turn (and reverse on a third)."""
    known = ~np.isnan(X)
    col = int(np.argmax([X[known[:, j], j].var() if known[:, j].sum() > 1 else -1.0 for j in range(X.shape[1])]))
    v = np.nan_to_num(X[:, col], nan=np.nanmedian(X[:, col]))
    y = np.where(v > np.median(v), 1, 4)
    y[::3] = 6
    Xs = np.concatenate([X] * 20)
    return save_teacher(str(path), fit_learner("mlp", Xs, np.concatenate([y] * 20), epochs=30, hidden=(16,), seed=seed),
                        TEACHER_EXTRACTOR)


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("policy")
    dc = D.DaggerConfig(iterations=2, terrains=2, beta=(0.0,), labeller="policy", teacher=str(tmp / "teacher.npz"),
                        weighting="viper")
    run = prepare_run(dataclasses.replace(CFG, dagger=dc), str(tmp / "run"), progress=False)
    specs = D.dagger_specs(CFG.train_terrains, CFG.train_seed, dc)[:2]
    ids = np.arange(CFG.train_terrains, CFG.train_terrains + 2)
    pkg = _package(tmp / "pkg")
    _teacher_file(dc.teacher, _reference(run, specs, ids, pkg, dc.seed * 1000 + 1)[0])  # trained on these very states
    it = D.collect_iteration(run, pkg, specs, ids, 1, dc, D.label_search_config(run))
    return run, dc, specs, ids, pkg, it


def _reference(run, specs, ids, pkg, seed):
    """(visited states' teacher features (V, d), by step_extractor on the harness's frames; the episodes)."""
    terrains = [build_terrain(s) for s in specs]
    dcfg = run.cfg.dataset_config()
    sense = make_sensor(terrains, cell=CFG.dataset.sensor_cell, rng=lambda b, t: frame_rng(dcfg.seed, ids[b], seed, t))
    ref = run_episodes(ClonedController(pkg, "ref"), make_backend("native", terrains), np.arange(len(specs)),
                       EpisodeConfig(step_budget=CFG.step_budget, seed=seed), sense=sense, record_states=True)
    cam, rows = camera_of(dcfg.sensors), []
    for b in range(len(specs)):
        world = W.init_state(dcfg.features.world, np)
        for t in range(int(ref.steps[b])):
            frame = sense(np.arange(len(specs)), ref.qpos[:, t], t, [b])[b]
            world, _, x = F.step_extractor(world, frame, cam, TEACHER_EXTRACTOR, dcfg.features, np)
            rows.append(x)
    return np.stack(rows), ref


def test_the_labels_are_the_teachers_argmax_on_its_own_features_of_each_visited_state(setting):
    run, dc, specs, ids, pkg, it = setting
    X, ref = _reference(run, specs, ids, pkg, dc.seed * 1000 + 1)
    assert len(it.cycle) == int(ref.steps.sum()) == len(X) > 4
    proba = load_teacher(dc.teacher).model.predict_proba(X)
    assert np.array_equal(it.labels.action, np.argmax(proba, axis=1))
    assert len(set(it.labels.action.tolist())) > 1  # the teacher's choice varies: the check is not vacuous
    top = np.sort(proba, axis=1)
    np.testing.assert_allclose(it.labels.weight, top[:, -1] - top[:, -2], rtol=1e-12)  # the documented margin
    assert set(it.labels.status) == {"teacher"} and it.labels.labelled.all()
    # every state a row, the class the teacher's, the student's features and the teacher's both held
    assert it.table.num_rows == len(X)
    np.testing.assert_array_equal(examples(it.table, TEACHER_EXTRACTOR)[0], X)
    Xs, y, _ = examples(it.table, "planes_deviations")
    assert np.array_equal(y, it.labels.action) and Xs.shape == (len(X), len(F.planes_deviations_spec()))
    names = it.table.column("action_name").to_pylist()
    from emu_mjx.robot import ACTION_NAMES

    assert names == [ACTION_NAMES[a] for a in it.labels.action]


def test_viper_weights_are_the_margins_normalised_over_dagger_rows_and_aggregation_keeps_the_demo_columns(setting):
    run, dc, specs, ids, pkg, it = setting
    base = _demonstration_columns(run, it.table)
    assert base.schema.names != it.table.schema.names  # the iteration's rows hold the teacher's columns too
    table, w = D.aggregate_iterations(base, [it], dc)
    assert table.schema.names == base.schema.names and table.num_rows == 2 * it.table.num_rows
    margin = it.labels.weight
    np.testing.assert_allclose(w, np.concatenate([np.ones(base.num_rows), margin / margin.mean()]))
    assert D.aggregate_iterations(base, [it], dataclasses.replace(dc, weighting="none"))[1] is None


def test_beta_executes_the_teachers_action_which_is_its_label(setting):
    run, dc, specs, ids, pkg, it = setting
    mixed = D.collect_iteration(run, pkg, specs, ids, 1, dataclasses.replace(dc, beta=(1.0,)), D.label_search_config(run))
    assert len(mixed.cycle) > 4 and np.array_equal(mixed.executed, mixed.labels.action)
    X, _ = _reference_of(run, mixed, specs, ids)
    assert np.array_equal(mixed.labels.action, load_teacher(dc.teacher).model.predict(X))


def _reference_of(run, it, specs, ids):
    """step_extractor's teacher features of a stored iteration's states, the frames re-sensed from its qpos."""
    terrains = [build_terrain(s) for s in specs]
    dcfg = run.cfg.dataset_config()
    seed = run.cfg.dagger.seed * 1000 + 1
    sense = make_sensor(terrains, cell=CFG.dataset.sensor_cell, rng=lambda b, t: frame_rng(dcfg.seed, ids[b], seed, t))
    cam, rows, worlds = camera_of(dcfg.sensors), [], {}
    for j in range(len(it.cycle)):
        b = int(it.terrain_id[j] - ids[0])
        qpos = np.repeat(it.qpos[[j]], len(specs), axis=0)
        frame = sense(np.arange(len(specs)), qpos, int(it.cycle[j]), [b])[b]
        world = worlds.get(b, W.init_state(dcfg.features.world, np))
        worlds[b], _, x = F.step_extractor(world, frame, cam, TEACHER_EXTRACTOR, dcfg.features, np)
        rows.append(x)
    return np.stack(rows), worlds


def _demonstration_columns(run, table):
    """`table` with the columns of the run's own dataset only (no teacher columns): a demonstrations' table."""
    from cloning.learn.dataset import PROVENANCE, feature_columns

    dcfg = run.cfg.dataset_config()
    return table.select([*PROVENANCE, *feature_columns(dcfg.features, dcfg.extractors)])


def test_distilled_trees_keep_to_the_leaf_budget(setting):
    run, dc, specs, ids, pkg, it = setting
    base = fit_table(_demonstration_columns(run, it.table), "planes_deviations", True)
    training = TrainingSet("Autonomous", "", None, {"planes_deviations": 1.0}, {"planes_deviations": {}}, {})
    unbounded = D.run_dagger(run, dataclasses.replace(dc, iterations=1), training, "planes_deviations", base)
    assert unbounded[1]["leaves"] > 2  # the budget below binds
    curve = D.run_dagger(run, dataclasses.replace(dc, iterations=1, max_leaves=2), training, "planes_deviations", base)
    assert [c["iteration"] for c in curve] == [0, 1] and curve[1]["leaves"] <= 2
    opts = curve[1]["clone"].fit.model.options
    assert (opts["min_num_obj"], opts["confidence"]) != (2, 0.25)  # not the plain fit: the budget moved -M or -C


def test_the_config_round_trips_and_the_defaults_stay_unwritten(setting, tmp_path):
    run, dc, specs, ids, pkg, it = setting
    cfg = dataclasses.replace(CFG, dagger=dataclasses.replace(dc, max_leaves=300))
    assert PipelineConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert cfg.to_dict()["dagger"]["teacher"] == dc.teacher and cfg.to_dict()["dagger"]["max_leaves"] == 300
    assert D.DaggerConfig.__dataclass_fields__["teacher"].default is None and {"teacher", "max_leaves"} <= set(
        D.LATER_SETTINGS)
    default = PipelineConfig().to_dict()["dagger"]
    assert "teacher" not in default and "max_leaves" not in default
    # the stage inputs: the teacher's file digest and extractor (another teacher file: another fingerprint)
    inputs = D.iteration_inputs(run, dc, 1, pkg, specs, ids)
    assert inputs["dagger"]["labeller"] == "policy" and inputs["dagger"]["teacher"]["extractor"] == TEACHER_EXTRACTOR
    other = _teacher_file(tmp_path / "other.npz", examples(it.table, TEACHER_EXTRACTOR)[0], seed=1)
    d2 = D.iteration_inputs(run, dataclasses.replace(dc, teacher=other), 1, pkg, specs, ids)
    assert fingerprint(d2) != fingerprint(inputs) and d2["dagger"]["teacher"]["sha256"] != inputs["dagger"]["teacher"]["sha256"]
    plain = D.iteration_inputs(run, D.DaggerConfig(iterations=2, terrains=2, beta=(0.0,)), 1, pkg, specs, ids)
    assert plain["dagger"] == {"seed": dc.seed, "beta": 0.0}


@pytest.mark.parametrize("kw, field", [({"labeller": "policy"}, "DaggerConfig.teacher"),
                                       ({"teacher": "t.npz"}, "DaggerConfig.teacher"),
                                       ({"labeller": "policy", "teacher": "t.npz", "label_searches": 3},
                                        "DaggerConfig.label_searches"),
                                       ({"max_leaves": 0}, "DaggerConfig.max_leaves"),
                                       ({"max_leaves": True}, "DaggerConfig.max_leaves")])
def test_bad_settings_are_refused_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        D.DaggerConfig(**kw)


def test_a_missing_or_mismatched_teacher_is_one_line_before_any_work(setting, tmp_path, capsys):
    from cloning.app.cli import main

    run, dc, specs, ids, pkg, it = setting
    out = str(tmp_path / "never")
    assert main(["dagger", "--dagger-labeller", "policy", "--out", out]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "emu: error: --dagger-labeller: DaggerConfig.teacher: the labeller 'policy' needs a teacher file "
        "(--dagger-teacher PATH)"]
    assert main(["dagger", "--dagger-labeller", "policy", "--dagger-teacher", str(tmp_path / "no.npz"), "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("emu: error: --dagger-teacher: DaggerConfig.teacher: ") and "no.npz" in err[0]
    with np.load(dc.teacher) as z:  # a teacher of another feature version
        arrays = {k: z[k] for k in z.files}
    spec = json.loads(str(arrays["spec"]))
    arrays["spec"] = np.array(json.dumps({**spec, "version": "hp-0.9"}))
    np.savez(tmp_path / "old.npz", **arrays)
    assert main(["dagger", "--dagger-labeller", "policy", "--dagger-teacher", str(tmp_path / "old.npz"), "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hp-0.9" in err[0] and "retrain" in err[0]
    assert main(["dagger", "--dagger-max-leaves", "0", "--out", out]) == 2
    assert "DaggerConfig.max_leaves" in capsys.readouterr().err
    assert not os.path.exists(out)
