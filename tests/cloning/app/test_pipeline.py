"""The main job end to end on a tiny configuration (the README's first command runs the
same code on the small default).

Each test that adds to, resumes, damages or locks a run starts from a copy of the session's
tiny finished run (`tiny_pipeline_run`, tests/cloning/app/conftest.py, itself a run from
scratch) instead of a fresh run of its own: the claims are about what a run does with the
folder it finds, and the demonstrations (most of a run's time) are the same either way."""

import dataclasses
import json
import shutil

from cloning.app.config import PipelineConfig
from cloning.app.pipeline import run_pipeline
from cloning.app.stuck_pf import StuckSweepConfig
from cloning.learn.dataset import read_dataset


def _human_demonstrations(folder):
    """Solved demonstrations written as a person's runs would be (instructor "human",
    no sensing footprint), in the shared trace format, from the A* instructor on small
    fields with seeds disjoint from the pipeline's."""
    import dataclasses
    import glob

    import numpy as np

    from search.batch import run_batch
    from search.traces import read_traces, table_to_episodes, write_traces

    run_batch(str(folder / "a"), 2, seed=77, terrain_kind="small", progress=False)
    eps = [e for f in sorted(glob.glob(str(folder / "a" / "shards" / "*.parquet")))
           for e in table_to_episodes(read_traces(f)) if e.status == "solved"]
    human = [dataclasses.replace(e, instructor="human", footprint=np.full_like(e.footprint, np.nan)) for e in eps]
    (folder / "human" / "train").mkdir(parents=True)
    write_traces(str(folder / "human" / "train" / "runs.parquet"), human)
    return folder / "human", len(human)


def _training_arff_is_the_training_set(out, prefix: str, package: str):
    """dataset.<prefix>planes_deviations.arff holds exactly the examples the package's tree
    was trained on: as many as its provenance says, and J48 on them builds its tree."""
    import numpy as np

    from cloning.core.tree import tree_from_dict, tree_to_dict
    from cloning.learn.arff import read_arff
    from cloning.learn.learners import fit_learner

    path = out / f"dataset.{prefix}planes_deviations.arff"
    text = path.read_text()
    assert text.startswith("% emu ") and "% units of the features:" in text
    data = read_arff(str(path))
    info = json.loads((out / "models" / package / "export.json").read_text())
    assert len(data.y) == info["provenance"]["examples"]
    model = json.loads((out / "models" / package / "emu_controller" / "model.json").read_text())["payload"]
    laplace = model["leaf_estimate"] == "laplace"
    refit = fit_learner("j48", data.X, data.y, **({"laplace": True} if laplace else {}))
    shipped = tree_from_dict(model["tree"])
    assert tree_to_dict(refit.tree)["feature"] == tree_to_dict(shipped)["feature"]
    np.testing.assert_allclose(np.asarray(refit.tree.value), np.asarray(shipped.value))


def _copy_of_tiny_run(tiny_pipeline_run, tmp_path):
    """A copy of the session's tiny finished run, in tmp_path (the original is never changed)."""
    shutil.copytree(tiny_pipeline_run, tmp_path, dirs_exist_ok=True)
    return tmp_path


def test_pipeline_end_to_end(tiny_pipeline_run, tiny_run_config, tmp_path):
    """The tiny run from scratch (the fixture), then the same run with a person's
    demonstrations added: both instructors' controllers are cloned, exported, carded,
    evaluated and reported."""
    human_dir, n_human = _human_demonstrations(tmp_path / "demos")
    assert n_human > 0
    cfg = dataclasses.replace(tiny_run_config, human_train_dir=str(human_dir))
    tmp_path = _copy_of_tiny_run(tiny_pipeline_run, tmp_path / "run")
    run_pipeline(cfg, str(tmp_path), progress=False)
    summary = (tmp_path / "report" / "summary.md").read_text()
    for name in ("Always Forward", "Default MDP", "Autonomous / Planes and Deviations / Robot Stuck",
                 "Human / Planes and Deviations / Robot Stuck"):
        assert name in summary
    results = json.loads((tmp_path / "report" / "results.json").read_text())
    assert results  # one entry per controller, with its episodes' outcomes
    assert (tmp_path / "report" / "success_rate.png").stat().st_size > 10_000
    assert (tmp_path / "models" / "planes_deviations-stuck" / "emu_controller" / "model.json").exists()
    _training_arff_is_the_training_set(tmp_path, "", "planes_deviations-stuck")
    _training_arff_is_the_training_set(tmp_path, "human-", "human-planes_deviations-stuck")
    config = json.loads((tmp_path / "config.json").read_text())
    assert set(config["train_seeds"]).isdisjoint(config["eval_seeds"])
    # each instructor's controllers are cloned alike; the package records how it was trained
    rules = (tmp_path / "models" / "rules.txt").read_text()
    assert [line for line in rules.splitlines() if line.startswith("== ")] == [
        "== Autonomous / Planes and Deviations / Robot Stuck", "== Human / Planes and Deviations / Robot Stuck"]
    n_human_examples = read_dataset(str(tmp_path / "dataset.human.parquet")).num_rows
    assert 0 < n_human_examples
    human = json.loads((tmp_path / "models" / "human-planes_deviations-stuck" / "export.json").read_text())
    human_sha = _sha(tmp_path / "dataset.human.parquet")
    assert human["provenance"] == {"instructor": "human", "examples": n_human_examples, "terrains": n_human,
                                   "dataset": "dataset.human.parquet", "dataset_sha256": human_sha}
    selection = json.loads((tmp_path / "selection.json").read_text())
    auto = json.loads((tmp_path / "models" / "planes_deviations-stuck" / "export.json").read_text())
    auto_sha = _sha(tmp_path / "dataset.parquet")
    assert auto["provenance"] == {"train_seed": cfg.train_seed, "fraction": 1.0,
                                  "examples": selection["planes_deviations"][0]["examples"],
                                  "terrains": cfg.train_terrains, "dataset": "dataset.parquet",
                                  "dataset_sha256": auto_sha}
    _packages_are_carded_and_listed(tmp_path, results, {"planes_deviations-stuck": auto_sha,
                                                        "human-planes_deviations-stuck": human_sha})


def _sha(path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _packages_are_carded_and_listed(out, results, dataset_sha):
    """Every package's MODEL.md (in its wheel too) names its dataset file's sha256 and the
    held-out success of report/results.json; the kept size-selection candidate, the same
    model as the shipped package, shares its wheel; the report lists every folder."""
    import zipfile

    from cloning.deploy import wheel_path

    summary = (out / "report" / "summary.md").read_text()
    listed = {r["folder"]: r for r in results["packages"]}
    folders = {p.name for p in (out / "models").iterdir() if (p / "export.json").exists()}
    assert set(listed) == folders and {"planes_deviations-1", "planes_deviations-stuck"} <= folders
    for folder in folders:
        assert f"| `{folder}` |" in summary
    ctl = {r["name"]: r for r in results["controllers"]}
    for folder, sha in dataset_sha.items():
        name = listed[folder]["controller"]
        card = (out / "models" / folder / "emu_controller" / "MODEL.md").read_text()
        assert f"- dataset sha256: `{sha}`" in card
        r = ctl[name]
        assert (f"| {name} | on, pf 0.3 | {r['n']} | {r['successes']} | {100 * r['rate']:.1f} % | "
                f"{100 * r['ci_low']:.1f} % - {100 * r['ci_high']:.1f} % |") in card
        with zipfile.ZipFile(wheel_path(str(out / "models" / folder))) as z:
            assert z.read("emu_controller/MODEL.md").decode() == card
    shared = listed["planes_deviations-1"]
    assert shared["shared_with"] == "planes_deviations-stuck" and shared["wheel"] == listed["planes_deviations-stuck"]["wheel"]
    assert not (out / "models" / "planes_deviations-1" / "dist").exists()
    assert len({r["wheel"] for r in listed.values()}) == len({r["model_sha256"] for r in listed.values()})


def _the_chosen_pf_ships_in_the_package(out, cfg: PipelineConfig) -> float:
    """The shipped Robot Stuck tree was driven with each candidate pf on the validation
    terrains, the choice rule picked one, and its package was exported again with it: the
    package driven as shipped (no override) repeats the sweep's episodes at that pf; the
    rule-off package keeps the fixed pf. Returns the chosen pf."""
    from cloning.app.evaluation import episodes_of
    from cloning.app.stuck_pf import choose_setting, validation_terrains
    from cloning.evaluate.cloned import ClonedController, make_sensor
    from cloning.evaluate.harness import EpisodeConfig
    from emu_mjx import build_terrain, make_backend

    sweep = json.loads((out / "stuck_pf.json").read_text())
    n = cfg.stuck_sweep.terrains
    assert [(r["tree"], r["pf"], r["n"]) for r in sweep["rows"]] == [
        ("planes_deviations-stuck", pf, n) for pf in cfg.stuck_sweep.pfs]
    pf = choose_setting(sweep["rows"])["planes_deviations-stuck"]["pf"]
    pkg = out / "models" / "planes_deviations-stuck"
    model = json.loads((pkg / "emu_controller" / "model.json").read_text())["payload"]
    assert model["stuck"]["pf"] == pf and model["stuck"]["enabled"]
    assert model["provenance"]["stuck_pf_choice"]["candidates"] == list(cfg.stuck_sweep.pfs)
    nostuck = json.loads((out / "models" / "planes_deviations-nostuck" / "emu_controller" / "model.json")
                         .read_text())["payload"]
    assert nostuck["stuck"]["pf"] == cfg.stuck.pf and "stuck_pf_choice" not in nostuck["provenance"]
    assert json.loads((out / "report" / "config.json").read_text())["stuck_pf_chosen"] == {"planes_deviations-stuck": pf}
    terrains = [build_terrain(s) for s in validation_terrains(cfg, cfg.stuck_sweep, str(out))]
    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=cfg.train_seed)
    r, = episodes_of([ClonedController(str(pkg), "as shipped")], make_backend("native", terrains), terrains, ec,
                     make_sensor(terrains, cell=cfg.dataset.sensor_cell, seed=cfg.train_seed), cfg, False, None)
    row = next(x for x in sweep["rows"] if x["pf"] == pf)
    assert (r.successes, r.breakdown()) == (row["successes"], row["outcomes"])
    return pf


def test_pipeline_resumes_finished_stages_and_ships_the_pf_chosen_on_validation_terrains(
        tiny_pipeline_run, tiny_run_config, tmp_path, capsys):
    """Started again on the same folder, a run reuses its dataset, the Robot Stuck pf sweep
    and the episodes (same numbers); a changed evaluation setting runs the sweep and the
    episodes again but keeps the dataset. The first run is the tiny run's folder (copied)
    with the rule-off tree, the pf sweep and shorter held-out episodes (its dataset reused)."""
    cfg = dataclasses.replace(tiny_run_config, eval_episodes=2, step_budget=6, stuck_variants=(True, False),
                              stuck_sweep=StuckSweepConfig(pfs=(1.0, 0.05), terrains=3))
    _copy_of_tiny_run(tiny_pipeline_run, tmp_path)
    run_pipeline(cfg, str(tmp_path), progress=False)
    pf = _the_chosen_pf_ships_in_the_package(tmp_path, cfg)
    first = json.loads((tmp_path / "report" / "results.json").read_text())
    stages = (tmp_path / "stages.json").read_text()
    sweep = (tmp_path / "stuck_pf.json").read_text()
    model = tmp_path / "models" / "planes_deviations-stuck" / "emu_controller" / "model.json"
    model_bytes = model.read_bytes()
    capsys.readouterr()
    run_pipeline(cfg, str(tmp_path), progress=False)
    log = capsys.readouterr().out
    assert log.count("(finished before)") == 1 + 4 + 1  # the dataset, four controllers' episodes, the sweep
    assert f"Autonomous / Planes and Deviations / Robot Stuck: pf {pf:g} (finished before)" in log, log
    assert json.loads((tmp_path / "report" / "results.json").read_text()) == first
    assert (tmp_path / "stages.json").read_text() == stages
    assert (tmp_path / "stuck_pf.json").read_text() == sweep
    assert model.read_bytes() == model_bytes  # training and both exports are redone, to the same bytes
    run_pipeline(dataclasses.replace(cfg, step_budget=cfg.step_budget + 1), str(tmp_path), progress=False)
    log = capsys.readouterr().out
    assert log.count("(finished before)") == 1  # only the dataset


def test_held_out_evaluation_on_mjx_runs_every_controller_in_one_jax_batch(tmp_path, monkeypatch):
    """On MJX the held-out evaluation runs Always Forward, Default MDP and every cloned
    controller in one `run_policies_jax` call on the held-out backend with its one
    `CompiledEpisodes` (trees of any size class share one program); nothing goes through
    the Python harness."""
    import numpy as np

    import emu_mjx
    from cloning.app.run import prepare_run
    from cloning.app.stages import evaluate_held_out
    from cloning.core.features import planes_deviations_spec
    from cloning.deploy.export import export_controller
    from cloning.evaluate import episodes_jax, harness
    from cloning.evaluate.cloned import ClonedController
    from cloning.learn.learners import fit_learner

    cfg = PipelineConfig(train_terrains=1, eval_episodes=2, select_episodes=0, backend="mjx", step_budget=3)
    run = prepare_run(cfg, str(tmp_path), progress=False)
    d = len(planes_deviations_spec())
    cloned = [ClonedController(export_controller(fit_learner("j48", np.zeros((4, d), np.float32), np.full(4, a)),
                                                 str(tmp_path / f"pkg{a}")), f"tree {a}") for a in (1, 3)]
    backend, calls = object(), []  # nothing runs on the backend: the episode loops are recorded

    def episodes(name, n=2):
        return harness.EpisodeResults(name, np.array(["budget"] * n), np.full(n, 3, np.int32), np.zeros((n, 4, 3)),
                                      np.ones((n, 3), np.int32))

    def jax_loop(policies, be, terrains, ec, *, sensor_cell, compiled):
        calls.append(("jax", [p.name for p in policies], be, compiled))
        return [episodes(p.name) for p in policies]

    def python_harness(c, be, idx, ec, *, sense, progress):
        calls.append(("harness", c.name, be, None))
        return episodes(c.name)

    monkeypatch.setattr(emu_mjx, "make_backend", lambda kind, terrains: backend)
    monkeypatch.setattr(episodes_jax, "run_policies_jax", jax_loop)
    monkeypatch.setattr(harness, "run_episodes", python_harness)
    results, _ = evaluate_held_out(run, cloned)
    assert [(k, n) for k, n, _, _ in calls] == [("jax", ["Always Forward", "Default MDP", "tree 1", "tree 3"])]
    _, _, be, compiled = calls[0]
    assert be is backend and isinstance(compiled, episodes_jax.CompiledEpisodes) and compiled.backend is backend
    assert sorted(results) == ["Always Forward", "Default MDP", "tree 1", "tree 3"]


def test_edited_or_broken_outputs_are_redone_never_reused_and_a_second_run_is_refused(
        tiny_pipeline_run, tiny_run_config, tmp_path, capsys):
    """Issue 40: a stage's record holds its outputs' sha256, so a dataset rewritten with
    every action 0, a truncated episodes file and a stages.json that is not a record are
    each redone (one line on stderr naming the file), to the numbers of the first run (the
    tiny run, copied); while a run holds the folder, a second one is refused naming the
    first one's PID."""
    import glob
    import os

    import pyarrow as pa
    import pyarrow.parquet as pq
    import pytest

    from search.shards import folder_lock

    cfg = tiny_run_config
    _copy_of_tiny_run(tiny_pipeline_run, tmp_path)  # the first run
    first = json.loads((tmp_path / "report" / "results.json").read_text())
    dataset = tmp_path / "dataset.parquet"
    labels = read_dataset(str(dataset)).column("action").to_pylist()
    assert len(set(labels)) > 1
    t = pq.read_table(dataset)
    zeros = t.set_column(t.schema.get_field_index("action"), t.schema.field("action"),
                         pa.array([0] * t.num_rows, t.schema.field("action").type))
    pq.write_table(zeros.replace_schema_metadata(t.schema.metadata), dataset)
    episodes = sorted(glob.glob(str(tmp_path / "eval" / "*" / "*.npz")))
    with open(episodes[0], "r+b") as f:
        f.truncate(os.path.getsize(episodes[0]) // 2)
    capsys.readouterr()
    run_pipeline(cfg, str(tmp_path), progress=False)
    out, err = capsys.readouterr()
    assert "dataset.parquet changed since stage 'dataset' wrote it" in err, err
    assert f"{os.path.relpath(episodes[0], tmp_path)} changed since stage" in err, err
    assert read_dataset(str(dataset)).column("action").to_pylist() == labels
    assert "(finished before)" in out  # the untouched controllers' episodes are still reused
    assert json.loads((tmp_path / "report" / "results.json").read_text()) == first

    (tmp_path / "stages.json").write_text("[]")
    run_pipeline(cfg, str(tmp_path), progress=False)
    out, err = capsys.readouterr()
    assert "stages.json: unreadable (expected a JSON object, got list); every stage is redone" in err, err
    assert "(finished before)" not in out
    assert json.loads((tmp_path / "report" / "results.json").read_text()) == first

    with folder_lock(str(tmp_path), "pipeline.lock", "emu pipeline"):
        with pytest.raises(ValueError, match=rf"in use by another emu pipeline \(pid {os.getpid()}"):
            run_pipeline(cfg, str(tmp_path), progress=False)
    assert not (tmp_path / "pipeline.lock").exists()
