"""The pipeline's work on workers (issue 18): with a `Scale` of 2 local worker processes,
the evaluation stage's episodes and a DAgger iteration's labels equal those of the run in
one process (the reference: the same stage without workers, in another folder), and
`emu pipeline --workers/--ray` refuses bad values in one line before any work."""

import dataclasses

import numpy as np
import pytest

from cloning.app import dagger as D
from cloning.app.cli import main
from cloning.app.config import PipelineConfig
from cloning.app.evaluation import evaluate_controllers
from cloning.app.run import prepare_run
from cloning.evaluate.cloned import ClonedController
from cloning.learn.dataset import DatasetConfig
from emu_mjx import build_terrain, make_backend
from search import SearchConfig
from search.default_mdp import DefaultMDP
from search.distributed import Scale
from search.labels import Labels

CFG = PipelineConfig(train_terrains=1, eval_episodes=3, select_episodes=1, step_budget=5,
                     search=SearchConfig(max_expansions=200, heuristic_weight=2.0, batch_nodes=4),
                     extractors=("planes_deviations",), stuck_variants=(True,), dataset=DatasetConfig(sensor_cell=0.02))
DC = D.DaggerConfig(iterations=1, terrains=2, beta=(0.0,))
FIELDS = ("outcome", "steps", "poses", "actions", "plain_actions")


@pytest.fixture(scope="module")
def package(tmp_path_factory):
    """An exported J48 package fitted on random features (a small tree of several actions)."""
    from cloning.core.features import planes_deviations_spec
    from cloning.deploy.export import export_controller
    from cloning.learn.learners import fit_learner

    X = np.random.default_rng(0).normal(size=(40, len(planes_deviations_spec()))).astype(np.float32)
    return export_controller(fit_learner("j48", X, np.resize([1, 1, 4, 3], 40)),
                             str(tmp_path_factory.mktemp("pkg") / "p"), extractor="planes_deviations")


def _runs(tmp_path_factory):
    """The same run prepared in two folders: in this process, and with 2 worker processes."""
    here = prepare_run(CFG, str(tmp_path_factory.mktemp("here")), progress=False)
    there = prepare_run(CFG, str(tmp_path_factory.mktemp("there")), progress=False, scale=Scale(workers=2))
    return here, there


def test_the_evaluation_stage_on_workers_gives_the_same_episodes(tmp_path_factory, package):
    here, there = _runs(tmp_path_factory)
    terrains = [build_terrain(s) for s in here.eval_specs]
    backend = make_backend("native", terrains)
    controllers = [DefaultMDP(), ClonedController(package, "tree")]
    ref = evaluate_controllers(here, "evaluation", controllers, backend, terrains, CFG.eval_seed, False, None)
    got = evaluate_controllers(there, "evaluation", controllers, backend, terrains, CFG.eval_seed, False, None)
    for c in controllers:
        for name in FIELDS:
            a, b = getattr(got[c.name], name), getattr(ref[c.name], name)
            assert (a is None) == (b is None), (c.name, name)
            assert a is None or np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), (c.name, name)
    assert len(np.unique(ref["tree"].actions[ref["tree"].actions >= 0])) > 1


def test_a_dagger_iterations_labels_on_workers_are_the_single_process_labels(tmp_path_factory, package):
    here, there = _runs(tmp_path_factory)
    specs = D.dagger_specs(CFG.train_terrains, CFG.train_seed, DC)[:2]
    ids = np.arange(CFG.train_terrains, CFG.train_terrains + 2)
    ref = D.collect_iteration(here, package, specs, ids, 1, DC, D.label_search_config(here))
    got = D.collect_iteration(there, package, specs, ids, 1, DC, D.label_search_config(there))
    assert len(ref.labels) > 0
    for f in dataclasses.fields(Labels):
        a, b = getattr(got.labels, f.name), getattr(ref.labels, f.name)
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f.name
    assert got.table.column_names == ref.table.column_names
    for name in ref.table.column_names:  # column by column: unknown features are NaN, and NaN != NaN in Arrow
        a, b = (t[name].to_numpy(zero_copy_only=False) for t in (got.table, ref.table))
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name


def test_bad_worker_flags_are_one_line_with_status_2(tmp_path, capsys):
    assert main(["pipeline", "--out", str(tmp_path / "run"), "--workers", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "workers: expected an integer >= 1" in err, err
    assert not (tmp_path / "run").exists()
