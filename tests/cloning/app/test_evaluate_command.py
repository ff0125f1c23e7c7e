"""`emu evaluate`: a package of another run folder repeats that run's held-out episodes
(from the run's settings, and from the same seed, count and budget given as flags), height
grids give the episodes of the built-in kind they copy, and bad values are refused by
their flag before any folder is made."""

import json
import os
import shutil

import numpy as np
import pytest

from cloning.app.cli import main
from cloning.app.run import fingerprint, load_results

CLONE = "Autonomous / Planes and Deviations / Robot Stuck"  # the run's name of models/planes_deviations-stuck


@pytest.fixture(scope="module")
def run(tiny_pipeline_run):
    """A finished tiny pipeline run (tests/cloning/app/conftest.py): its folder."""
    return tiny_pipeline_run


def _episodes(folder, name):
    """A controller's episodes as the evaluation stage saved them (`evaluate_controllers`)."""
    return load_results(str(folder / "eval" / "evaluation" / f"{fingerprint(name)[:16]}.npz"))


def _same_episodes(a, b):
    assert list(a.outcome) == list(b.outcome)
    np.testing.assert_array_equal(a.steps, b.steps)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.poses, b.poses)  # bit for bit, NaN after the end included


def test_a_package_of_another_run_repeats_that_runs_held_out_episodes(run, tiny_run_config, tmp_path, capsys):
    CFG = tiny_run_config
    pkg = str(run / "models" / "planes_deviations-stuck")
    out = tmp_path / "ev"
    assert main(["evaluate", pkg, "--run", str(run), "--baselines", "--out", str(out), "--no-progress"]) == 0
    for theirs, ours in ((CLONE, "planes_deviations-stuck"), ("Always Forward",) * 2, ("Default MDP",) * 2):
        _same_episodes(_episodes(run, theirs), _episodes(out, ours))
    outcomes = {o for name in ("Always Forward", CLONE) for o in _episodes(run, name).outcome}
    assert len(outcomes) > 1  # the episodes end in different ways: the comparison can tell them apart
    # the report's numbers are the run's report's, row for row
    want = {r["name"]: r for r in json.loads((run / "report" / "results.json").read_text())["controllers"]}
    got = {r["name"]: r for r in json.loads((out / "results.json").read_text())["controllers"]}
    for theirs, ours in ((CLONE, "planes_deviations-stuck"), ("Always Forward",) * 2, ("Default MDP",) * 2):
        assert {**got[ours], "name": theirs} == want[theirs]
    # and its rules are the run's rules.txt entry of that tree
    rules = (run / "models" / "rules.txt").read_text().split(f"== {CLONE}\n")[1].split("\n\n== ")[0]
    assert (out / "rules" / "planes_deviations_stuck.txt").read_text().strip() == rules.strip()
    for f in ("summary.md", "success_rate.png", "failures.png", "config.json"):
        assert (out / f).stat().st_size > 0
    config = json.loads((out / "config.json").read_text())["evaluate"]
    export = json.loads((run / "models" / "planes_deviations-stuck" / "export.json").read_text())
    assert config["packages"][0]["code_sha256"] == export["code_sha256"] and config["seed"] == CFG.eval_seed
    # the same seed, count and budget as flags, without the run: the same episodes
    alone = tmp_path / "alone"
    assert main(["evaluate", pkg, "--seed", str(CFG.eval_seed), "--terrains", str(CFG.eval_episodes),
                 "--step-budget", str(CFG.step_budget), "--recordings", "0", "--out", str(alone),
                 "--no-progress"]) == 0
    _same_episodes(_episodes(run, CLONE), _episodes(alone, "planes_deviations-stuck"))
    # started again on the same folder, the finished episodes are read back
    capsys.readouterr()
    assert main(["evaluate", pkg, "--run", str(run), "--baselines", "--out", str(out), "--no-progress"]) == 0
    assert capsys.readouterr().out.count("finished before") == 3


def test_height_grids_give_the_episodes_of_the_terrains_they_copy(run, tmp_path, capsys):
    """Two .npy grids holding the blocks of the first two "stepfield" terrains of a seed,
    at their 10 cm cell: the same episodes as --terrain-kind stepfield on that seed."""
    from emu_mjx import draw_terrain_specs
    from emu_mjx.terrain import field_blocks

    pkg = str(run / "models" / "planes_deviations-stuck")
    grids = []
    for i, spec in enumerate(draw_terrain_specs("stepfield", 2, 5)):
        grids += ["--grid", str(tmp_path / f"g{i}.npy")]
        np.save(grids[-1], field_blocks(spec))
    common = [pkg, "--baselines", "--seed", "5", "--step-budget", "10", "--recordings", "0"]
    assert main(["evaluate", *common, *grids, "--grid-cell", "0.1", "--out", str(tmp_path / "grid")]) == 0
    assert "episode" in capsys.readouterr().err  # a progress bar over the episodes
    assert main(["evaluate", *common, "--terrain-kind", "stepfield", "--terrains", "2", "--out",
                 str(tmp_path / "kind"), "--no-progress"]) == 0
    for name in ("Always Forward", "Default MDP", "planes_deviations-stuck"):
        _same_episodes(_episodes(tmp_path / "kind", name), _episodes(tmp_path / "grid", name))


def _tampered(run, tmp_path) -> str:
    """A copy of the run's package whose runtime is not the code it was exported with."""
    pkg = tmp_path / "tampered"
    shutil.copytree(run / "models" / "planes_deviations-stuck", pkg)
    with open(pkg / "emu_controller" / "runtime.py", "a") as f:
        f.write("\n# edited\n")
    return str(pkg)


def _exit_code(argv) -> int:
    """`emu`'s exit status for `argv` (argparse's own errors exit through SystemExit)."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("args, named", [
    (["{pkg}", "--terrains", "0"], "--terrains"),
    (["{pkg}", "--seed", "-1"], "--seed"),
    (["{pkg}", "--step-budget", "0"], "--step-budget"),
    (["{pkg}", "--sensor-cell", "0"], "--sensor-cell"),
    (["{pkg}", "--recordings", "-1"], "--recordings"),
    (["{pkg}", "--terrain-kind", "moon"], "--terrain-kind"),
    (["{pkg}", "--grid-cell", "0.1"], "--grid-cell"),
    (["{pkg}", "--grid", "{tmp}/missing.npy", "--grid-cell", "0.1"], "--grid"),
    (["{pkg}", "--grid", "{grid}"], "--grid-cell"),
    (["{pkg}", "--grid", "{grid}", "--grid-cell", "0.1", "--terrains", "2"], "--terrains"),
    (["{pkg}", "--run", "{tmp}/nowhere"], "--run"),
    (["{pkg}", "{pkg}"], "given twice"),
    (["{tmp}"], "PACKAGE"),
    (["{tampered}"], "differs from the code this package was exported with"),
    (["{pkg}", "--out", "{run}"], "--out"),
])
def test_bad_values_are_named_by_their_flag_and_leave_no_folder(run, tmp_path, capsys, args, named):
    np.save(tmp_path / "g.npy", np.zeros((11, 11)))
    fill = {"grid": str(tmp_path / "g.npy"), "tmp": str(tmp_path), "run": str(run),
            "pkg": str(run / "models" / "planes_deviations-stuck")}
    if "{tampered}" in args:
        fill["tampered"] = _tampered(run, tmp_path)
    args = [a.format(**fill) for a in args]
    out = tmp_path / "out"
    before = sorted(os.listdir(run))
    code = _exit_code(["evaluate", *args, *([] if "--out" in args else ["--out", str(out)]), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and named in err, err
    assert not out.exists() and sorted(os.listdir(run)) == before
