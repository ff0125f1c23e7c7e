"""The main job end to end on a tiny configuration (the README's first command runs the
same code on the small default)."""

import json

from cloning.pipeline import PipelineConfig, run_pipeline


def test_pipeline_end_to_end(tmp_path):
    cfg = PipelineConfig(train_terrains=2, eval_episodes=2, select_episodes=0, step_budget=8, max_expansions=600,
                         extractors=("planes_deviations",), stuck_variants=(True,))
    run_pipeline(cfg, str(tmp_path), progress=False)
    summary = (tmp_path / "report" / "summary.md").read_text()
    for name in ("Always Forward", "Default MDP", "Autonomous / Planes and Deviations / Robot Stuck"):
        assert name in summary
    results = json.loads((tmp_path / "report" / "results.json").read_text())
    assert results  # one entry per controller, with its episodes' outcomes
    assert (tmp_path / "report" / "success_rate.png").stat().st_size > 10_000
    assert (tmp_path / "models" / "planes_deviations-stuck" / "emu_controller" / "model.json").exists()
    assert (tmp_path / "dataset.planes_deviations.arff").read_text().startswith("%") or \
        "@relation" in (tmp_path / "dataset.planes_deviations.arff").read_text().lower()
    config = json.loads((tmp_path / "config.json").read_text())
    assert set(config["train_seeds"]).isdisjoint(config["eval_seeds"])
