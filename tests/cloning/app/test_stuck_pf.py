"""`emu stuck-pf`: the choice rule and the validation terrains (the sweep's episodes are the
harness's; the pf override is held against an exported package in test_stuck_rule.py)."""

import pytest

from cloning.app.config import PipelineConfig
from cloning.app.dagger import DaggerConfig
from cloning.app.stuck_pf import (
    StuckSweepConfig,
    choose_setting,
    settings_grid,
    stuck_packages,
    stuck_pf_markdown,
    validation_terrains,
)
from emu_mjx import random_sequence_specs
from search.batch import terrain_specs


def _row(tree, pf, successes, stuck, n=100, radius=0.05, heading=10.0):
    return {"tree": tree, "pf": pf, "radius": radius, "heading_tol_deg": heading, "n": n,
            "successes": successes,
            "outcomes": {"goal": successes, "stuck": stuck, "left_corridor": n - successes - stuck},
            "decisions": 1000, "changed": 10}


def _pf(pf, radius=0.05, heading=10.0):
    return {"pf": pf, "radius": radius, "heading_tol_deg": heading}


def test_choice_most_successes_then_fewer_stuck_then_larger_pf_then_the_smaller_memory():
    rows = [_row("a", 1.0, 50, 30), _row("a", 0.5, 55, 20), _row("a", 0.2, 55, 18),
            _row("b", 1.0, 40, 30), _row("b", 0.8, 42, 25), _row("b", 0.5, 42, 25)]
    # 97 successes at 0.5 pooled (and 0.2 absent for b)
    assert choose_setting(rows) == {"a": _pf(0.2), "b": _pf(0.8), "pooled": _pf(0.5)}
    wide = [_row("a", 0.3, 60, 10), _row("a", 0.3, 60, 10, radius=0.2), _row("a", 0.3, 60, 10, heading=25.0),
            _row("a", 0.3, 60, 9, radius=0.3)]
    assert choose_setting(wide)["a"] == _pf(0.3, radius=0.3)  # fewer stuck wins
    assert choose_setting(wide[:3])["a"] == _pf(0.3)  # a tie goes to the gentler memory


def test_the_grid_runs_the_rule_off_once_and_keeps_the_packages_memory_unless_given():
    own = {"enabled": True, "pf": 0.3, "radius": 0.05, "heading_tol_deg": 10.0}
    assert settings_grid(StuckSweepConfig(pfs=(1.0, 0.3)), own) == [_pf(1.0), _pf(0.3)]
    grid = settings_grid(StuckSweepConfig(pfs=(1.0, 0.5, 0.3), radii=(0.05, 0.12), heading_tols=(25,)), own)
    assert grid[0] == _pf(1.0) and len(grid) == 5
    assert grid[1:] == [_pf(0.5, 0.05, 25.0), _pf(0.5, 0.12, 25.0), _pf(0.3, 0.05, 25.0), _pf(0.3, 0.12, 25.0)]


def test_markdown_marks_the_choice_and_tests_stuck_against_the_rule_off():
    rows = [_row("a", 1.0, 50, 40), _row("a", 0.3, 60, 10)]
    lines = stuck_pf_markdown({"rows": rows, "chosen": choose_setting(rows)})
    assert "| a | 0.3 (chosen) | 5 cm | 10 deg | 100 |" in lines[3]
    p = float(lines[3].split("|")[9])
    assert p < 0.001  # 10 vs 40 stuck of 100


def test_validation_terrains_are_fresh_training_family_terrains():
    cfg = PipelineConfig(train_terrains=6, eval_episodes=8, select_episodes=4)
    specs = validation_terrains(cfg, StuckSweepConfig(terrains=5, first=20))
    assert specs == terrain_specs(25, cfg.train_seed)[20:]
    eval_seeds = {s.seed for s in random_sequence_specs(8, cfg.eval_seed)}
    assert not eval_seeds & {s.seed for s in specs}
    with pytest.raises(ValueError, match="inside the run's 6 training terrains"):
        validation_terrains(cfg, StuckSweepConfig(terrains=5, first=3))


def test_validation_terrains_skip_the_dagger_and_more_data_terrains(tmp_path):
    cfg = PipelineConfig(train_terrains=6, dagger=DaggerConfig(iterations=2, terrains=5))
    with pytest.raises(ValueError, match=r"training and DAgger terrains \(ids 0-15\)"):
        validation_terrains(cfg, StuckSweepConfig(terrains=2, first=15))
    assert validation_terrains(cfg, StuckSweepConfig(terrains=2, first=16), str(tmp_path))
    (tmp_path / "instruct-more-30").mkdir()  # "more data" demonstrated on ids 6-35
    with pytest.raises(ValueError, match=r"more-data terrains \(ids 0-35\)"):
        validation_terrains(cfg, StuckSweepConfig(terrains=2, first=16), str(tmp_path))
    assert validation_terrains(cfg, StuckSweepConfig(terrains=2, first=36), str(tmp_path))


@pytest.mark.parametrize("bad", [dict(pfs=()), dict(pfs=(0.0,)), dict(pfs=(1.5,)), dict(terrains=0), dict(first=-1),
                                 dict(radii=(0.0,)), dict(heading_tols=(-5.0,)), dict(package="dagger-2"),
                                 dict(package="../{extractor}-stuck")])
def test_bad_sweep_settings_are_refused(bad):
    with pytest.raises(ValueError, match="StuckSweepConfig"):
        StuckSweepConfig(**bad)


def test_the_package_template_names_each_trees_folder(tmp_path):
    cfg = PipelineConfig(extractors=("planes_deviations", "block_patterns"))
    for name in ("dagger-planes_deviations-2", "dagger-block_patterns-2", "planes_deviations-stuck"):
        (tmp_path / "models" / name / "emu_controller").mkdir(parents=True)
        (tmp_path / "models" / name / "emu_controller" / "model.json").write_text("{}")
    got = stuck_packages(str(tmp_path), cfg, StuckSweepConfig(package="dagger-{extractor}-2"))
    assert got == {e: str(tmp_path / "models" / f"dagger-{e}-2") for e in cfg.extractors}
    with pytest.raises(FileNotFoundError, match="block_patterns-stuck"):
        stuck_packages(str(tmp_path), cfg, StuckSweepConfig())
