"""The main job end to end on a tiny configuration (the README's first command runs the
same code on the small default)."""

import json

from cloning.app.pipeline import PipelineConfig, run_pipeline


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


def test_pipeline_end_to_end(tmp_path):
    human_dir, n_human = _human_demonstrations(tmp_path / "demos")
    assert n_human > 0
    cfg = PipelineConfig(train_terrains=2, eval_episodes=2, select_episodes=0, step_budget=8, max_expansions=600,
                         extractors=("planes_deviations",), stuck_variants=(True,), human_train_dir=str(human_dir))
    run_pipeline(cfg, str(tmp_path), progress=False)
    summary = (tmp_path / "report" / "summary.md").read_text()
    for name in ("Always Forward", "Default MDP", "Autonomous / Planes and Deviations / Robot Stuck",
                 "Human / Planes and Deviations / Robot Stuck"):
        assert name in summary
    results = json.loads((tmp_path / "report" / "results.json").read_text())
    assert results  # one entry per controller, with its episodes' outcomes
    assert (tmp_path / "report" / "success_rate.png").stat().st_size > 10_000
    assert (tmp_path / "models" / "planes_deviations-stuck" / "emu_controller" / "model.json").exists()
    assert (tmp_path / "dataset.planes_deviations.arff").read_text().startswith("%") or \
        "@relation" in (tmp_path / "dataset.planes_deviations.arff").read_text().lower()
    config = json.loads((tmp_path / "config.json").read_text())
    assert set(config["train_seeds"]).isdisjoint(config["eval_seeds"])


def test_pipeline_resumes_finished_stages(tmp_path, capsys):
    """Started again on the same folder, a run reuses its dataset and episodes (same numbers);
    a changed evaluation setting runs the episodes again but keeps the dataset."""
    import dataclasses

    cfg = PipelineConfig(train_terrains=2, eval_episodes=2, select_episodes=0, step_budget=6, max_expansions=400,
                         extractors=("planes_deviations",), stuck_variants=(True,), recordings=0)
    run_pipeline(cfg, str(tmp_path), progress=False)
    first = json.loads((tmp_path / "report" / "results.json").read_text())
    capsys.readouterr()
    run_pipeline(cfg, str(tmp_path), progress=False)
    log = capsys.readouterr().out
    assert log.count("(finished before)") == 1 + 3  # the dataset, then all three controllers' episodes
    assert json.loads((tmp_path / "report" / "results.json").read_text()) == first
    run_pipeline(dataclasses.replace(cfg, step_budget=7), str(tmp_path), progress=False)
    log = capsys.readouterr().out
    assert log.count("(finished before)") == 1  # only the dataset
