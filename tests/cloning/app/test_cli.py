"""The `emu` command as a user runs it: one argparse tree, consistent flags, each command."""

import argparse
import dataclasses
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from cli_helpers import run_cli

from cloning.app.cli import build_parser, main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
COMMANDS = (["pipeline"], ["dagger"], ["drive"], ["terrain"], ["terrain", "show"], ["actions"], ["instruct"], ["console"],
            ["export"], ["stuck-pf"], ["sysid"], ["simreal"], ["compare"], ["evaluate"], ["view"], ["test"])
# old spellings, accepted (with a warning) but not shown: flag -> the setting it sets
HIDDEN_ALIASES = {"--max-steps": "step_budget", "--package": "model", "--steps": "fit_steps", "--batch": "fit_batch"}
# the commands with progress bars (each has --no-progress), and those without, with why
PROGRESS_COMMANDS = {("pipeline",), ("dagger",), ("instruct",), ("stuck-pf",), ("compare",), ("sysid",), ("simreal",), ("evaluate",), ("view",)}
NO_PROGRESS = {(): "the tree's root", ("terrain",): "a group", ("drive",): "a line per terrain",
               ("terrain", "show"): "one picture", ("actions",): "one table", ("console",): "a server",
               ("export",): "one fit (a tree or the MLP)", ("test",): "pytest's own output"}


def _parsers(parser, path=()):
    """(command path, parser) for the tree's root and every subcommand below it."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


def _options(parser):
    return [a for a in parser._actions if a.option_strings]


def test_the_tree_holds_every_command():
    paths = {path for path, _ in _parsers(build_parser())}
    assert paths == {()} | {tuple(c) for c in COMMANDS}


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_every_command_has_help_from_the_one_tree(command, capsys):
    with pytest.raises(SystemExit) as e:
        main(command + ["-h"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: emu {' '.join(command)}") and "options:" in out


def test_version_is_the_package_version(capsys):
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"emu {version} (emu-stepfield)"


def test_pyproject_is_a_distribution_of_its_own_with_ranges_pinned_in_constraints():
    """The distribution is emu-stepfield ("emu" on PyPI is someone else's), its metadata
    full; pyproject holds ranges only, and constraints.txt pins every requirement of it
    (extras included) to one version inside its range."""
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    from cloning.deploy.export import DISTRIBUTION

    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    assert project["name"] == DISTRIBUTION == "emu-stepfield" and project["scripts"] == {"emu": "cloning.app.cli:main"}
    assert project["authors"] and project["keywords"] and len(project["classifiers"]) >= 5
    assert {"Homepage", "Source", "Issues", "Documentation"} <= set(project["urls"])
    pins = {}
    with open(os.path.join(ROOT, "constraints.txt")) as f:
        for line in f:
            if line.split("#")[0].strip():
                name, version = line.split("#")[0].strip().split("==")
                pins[canonicalize_name(name)] = version
    requirements = [Requirement(r) for r in project["dependencies"]]
    requirements += [Requirement(r) for extra in project["optional-dependencies"].values() for r in extra]
    assert len(requirements) > 25
    for r in requirements:
        assert not any(s.operator in ("==", "===") for s in r.specifier), f"{r}: an exact pin belongs in constraints.txt"
        assert r.specifier, f"{r}: no range"
        pin = pins.get(canonicalize_name(r.name))
        assert pin is not None and r.specifier.contains(pin), (str(r), pin)
    extras = project["optional-dependencies"]
    names = lambda extra: {canonicalize_name(Requirement(r).name) for r in extras[extra]}
    assert "jupyterlab" in names("notebooks") and "jupyterlab" not in names("dev")  # dev stays light
    assert "pandas" in names("dev") and pins["pandas"] == "3.1.2"


def test_every_flag_has_help_and_one_spelling_per_idea():
    spelling = {}  # dest -> its flag, over the whole tree
    for path, parser in _parsers(build_parser()):
        assert issubclass(parser.formatter_class, argparse.ArgumentDefaultsHelpFormatter), path
        for a in _options(parser):
            flag = max(a.option_strings, key=len)
            if a.help == argparse.SUPPRESS:
                assert HIDDEN_ALIASES.get(flag) == a.dest, (path, flag)
                continue
            assert a.help and a.help.strip(), (path, flag)
            assert flag == "--" + a.dest.replace("_", "-"), (path, flag, a.dest)
            assert spelling.setdefault(a.dest, flag) == flag, (path, flag)
            if a.dest == "out":
                assert a.metavar == "DIR", (path, "--out is always a folder")
            if a.dest in ("terrains", "step_budget", "seed"):
                assert a.type is int, (path, flag)
    assert not {"max_steps", "n_terrains", "output", "out_dir", "outdir"} & set(spelling)
    assert {"terrains", "step_budget", "out", "seed", "backend", "no_progress"} <= set(spelling)


def test_defaults_show_in_help_and_overrides_say_what_they_fall_back_to():
    from cloning.app.config import PipelineConfig

    tree = dict(_parsers(build_parser()))
    drive = " ".join(tree[("drive",)].format_help().split())
    assert "(default: 40)" in drive and "(default: out/drive)" in drive and "(default: None)" not in drive
    pipeline = " ".join(tree[("pipeline",)].format_help().split())
    small, full = PipelineConfig(), PipelineConfig.full()
    assert f"(default: the config's {small.train_terrains}, or {full.train_terrains} with --full)" in pipeline
    assert f"(default: the config's {small.step_budget}, or {full.step_budget} with --full)" in pipeline
    assert "(default: None)" not in pipeline


def test_old_spellings_still_parse_and_say_the_new_one(capsys):
    tree = dict(_parsers(build_parser()))
    for path in (("drive",), ("console",)):
        assert tree[path].parse_args(["--max-steps", "7"]).step_budget == 7
        assert tree[path].parse_args([]).step_budget == tree[path].get_default("step_budget")
    assert "--max-steps is deprecated; use --step-budget" in capsys.readouterr().err
    sysid = tree[("sysid",)].parse_args(["--logs", "L", "--steps", "3", "--batch", "5"])
    assert (sysid.fit_steps, sysid.fit_batch, sysid.cem_steps) == (3, 5, None)  # CEM: as many as the fit's steps
    assert "--steps is deprecated; use --fit-steps" in capsys.readouterr().err
    old = tree[("stuck-pf",)].parse_args(["out/run", "--package", "dagger-{extractor}-2"])  # before: RUN_DIR, --package
    new = tree[("stuck-pf",)].parse_args(["--run", "out/run", "--model", "dagger-{extractor}-2"])
    assert vars(old) == vars(new) and new.run == "out/run" and new.model == "dagger-{extractor}-2"
    err = capsys.readouterr().err
    assert "a bare RUN_DIR is deprecated; use --run DIR" in err and "--package is deprecated; use --model" in err
    assert tree[("stuck-pf",)].parse_args(["--run", "r"]).model == "{extractor}-stuck"
    assert main(["stuck-pf"]) == 2 and "--run: required" in capsys.readouterr().err


def _help_texts(parser):
    """(flag, its help as printed) of each shown option of ``parser``."""
    formatter = parser._get_formatter()
    return [(max(a.option_strings, key=len), " ".join(formatter._expand_help(a).split()))
            for a in _options(parser) if a.help not in (None, argparse.SUPPRESS)]


def test_help_shows_defaults_as_typed_never_a_tuple_or_twice():
    """No "(default: (0.5, 1.0))", no "(default: ...) (default: ())", no "(default: False)"
    in any command's help; a list default reads as the comma list one would type."""
    from cloning.app.config import PipelineConfig
    from cloning.app.stuck_pf import StuckSweepConfig

    shown = {}
    for path, parser in _parsers(build_parser()):
        for flag, text in _help_texts(parser):
            shown[(path, flag)] = text
            assert text.count("(default:") <= 1, (path, flag, text)
            assert not re.search(r"\(default:[^)]*[(\[]", text), (path, flag, text)
            assert "(default: False)" not in text and "(default: None)" not in text, (path, flag, text)
    assert len(shown) > 120
    pfs = ",".join(f"{v:g}" for v in StuckSweepConfig().pfs)
    assert shown[(("stuck-pf",), "--pf")].endswith(f"(default: {pfs})")
    assert shown[(("stuck-pf",), "--radius")].endswith("(default: each package's own, 0.05)")
    assert shown[(("export",), "--footprint")].endswith("the paper's (default: 0.5 1)")
    beta = ",".join(map(str, PipelineConfig().dagger.beta))
    assert f"(default: the config's {beta}, or none with --full)" in shown[(("pipeline",), "--dagger-beta")]


def test_every_command_with_progress_bars_has_no_progress():
    paths = {path for path, _ in _parsers(build_parser())}
    assert paths == PROGRESS_COMMANDS | set(NO_PROGRESS) and not PROGRESS_COMMANDS & set(NO_PROGRESS)
    for path, parser in _parsers(build_parser()):
        flags = {f: a for a in _options(parser) for f in a.option_strings}
        if path in PROGRESS_COMMANDS:
            a = flags["--no-progress"]  # a switch: off, and on when given
            assert (a.dest, a.nargs, a.default, a.const) == ("no_progress", 0, False, True), path
        else:
            assert "--no-progress" not in flags, (path, "has no progress bar:", NO_PROGRESS[path])


def _numeric_options(parser):
    """The shown options of ``parser`` that take numbers: (flag, action)."""
    numeric = lambda a: a.type in (int, float) or getattr(a.type, "__name__", "") in ("_numbers", "_penalty_factors")
    return [(max(a.option_strings, key=len), a) for a in _options(parser) if a.help != argparse.SUPPRESS and numeric(a)]


def _required_arguments(parser, tmp: str, skip: str) -> list[str]:
    """Stand-ins for ``parser``'s required arguments other than ``skip``: a count of 1, a
    path in ``tmp`` that does not exist, or the first choice."""
    args = []
    for a in parser._actions:
        flag = max(a.option_strings, key=len) if a.option_strings else None
        if flag == skip or a.help == argparse.SUPPRESS or not (a.required or (flag is None and a.nargs in (None, "+"))):
            continue
        value = a.choices[0] if a.choices else "1" if a.type in (int, float) else os.path.join(tmp, "missing")
        args += [flag, str(value)] if flag else [str(value)]
    return args


def test_every_bad_number_is_named_by_its_flag_and_makes_no_folder(tmp_path, monkeypatch, capsys):
    """Every numeric flag of every command, given a value out of its range (-3; NaN for a
    real number): exit status 2, one line on stderr naming the flag, and nothing written (no
    --out folder, nothing in the working folder)."""
    monkeypatch.chdir(tmp_path)
    cases = 0
    for path, parser in _parsers(build_parser()):
        if not path or path in (("terrain",), ("test",)):
            continue
        for flag, action in _numeric_options(parser):
            for bad in ["-3"] + (["nan"] if action.type is not int else []):
                out = tmp_path / ("out-" + "-".join(path) + flag + bad)
                args = [*path, *_required_arguments(parser, str(tmp_path / "in"), flag), flag, *[bad] * (action.nargs or 1)]
                if "--out" in {f for a in _options(parser) for f in a.option_strings}:
                    args += ["--out", str(out)]
                code = main(args)
                err = capsys.readouterr().err.strip().splitlines()
                assert code == 2 and len(err) == 1 and flag in err[0], (args, code, err)
                assert sorted(os.listdir(tmp_path)) == [], (args, os.listdir(tmp_path))
                cases += 1
    assert cases > 60


def test_refused_commands_leave_no_empty_folder_they_made(tmp_path):
    from cloning.app.cli import remove_empty_folders

    (tmp_path / "made" / "a" / "b").mkdir(parents=True)
    (tmp_path / "made" / "c").mkdir()
    remove_empty_folders(str(tmp_path / "made"))
    assert not (tmp_path / "made").exists()
    (tmp_path / "kept" / "empty").mkdir(parents=True)
    (tmp_path / "kept" / "config.json").write_text("{}")
    remove_empty_folders(str(tmp_path / "kept"))
    assert sorted(os.listdir(tmp_path / "kept")) == ["config.json"]


def test_the_no_rerun_hint_names_the_extra_not_a_checkout_file():
    from cloning.evaluate.recordings import recordings_markdown

    text = " ".join(recordings_markdown([], "report", None, 2))
    assert "pip install 'emu-stepfield[vis]'" in text and "constraints.txt" not in text


@pytest.mark.parametrize("module, expect", [("cloning.app.cli", "pipeline"), ("cloning.app.instruct_commands", "--heuristic-weight"),
                                            ("cloning.console.commands", "--step-budget")])
def test_module_entry_points(module, expect):
    r = subprocess.run([sys.executable, "-m", module, "-h"], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": ROOT}, timeout=120)
    assert r.returncode == 0 and expect in r.stdout, r.stderr


def test_instruct_from_the_tree_maps_flags_to_the_instructor_config(tmp_path, capsys):
    from search.astar import SearchConfig
    from search.instructor import InstructorConfig

    out = tmp_path / "run"
    assert main(["instruct", "--terrains", "2", "--seed", "4", "--out", str(out), "--terrain-kind", "small",
                 "--max-expansions", "150", "--no-progress"]) == 0
    assert "terrains solved" in capsys.readouterr().out
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["params"]["instructor"] == InstructorConfig(
        search=SearchConfig(max_expansions=150)).to_dict()
    assert main(["instruct", "--terrains", "2", "--seed", "5", "--out", str(out), "--no-progress"]) == 2
    assert "other parameters" in capsys.readouterr().err


def test_terrain_show_writes_a_png(tmp_path):
    png = tmp_path / "t.png"
    assert main(["terrain", "show", "--seed", "4", "--pose", "1.5,0.5,0.3", "--png", str(png)]) == 0
    assert png.stat().st_size > 10_000


def test_terrain_show_from_a_spec_file_and_a_bad_spec(tmp_path, capsys):
    from emu_mjx import stepfield_spec

    spec = tmp_path / "s.json"
    spec.write_text(stepfield_spec(seed=2).to_json())
    assert main(["terrain", "show", "--spec", str(spec), "--png", str(tmp_path / "s.png")]) == 0
    spec.write_text('{"kind": "stepfield", "levels": 0}')
    assert main(["terrain", "show", "--spec", str(spec), "--png", str(tmp_path / "bad.png")]) == 2
    assert "levels" in capsys.readouterr().err


def test_drive_writes_a_report(tmp_path):
    out = tmp_path / "report"
    assert main(["drive", "--terrains", "2", "--seed", "1", "--step-budget", "6", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["terrains"] == 2 and len(summary["always_forward"]) == 2
    assert (out / "report.md").read_text().startswith("# emu drive report")
    assert all((out / d["picture"]).exists() for d in summary["always_forward"])
    fwd = summary["action_effects_flat"][1]
    assert fwd["action"] == "forward" and fwd["forward_m"][0] > 0.15


def test_console_script_is_installed():
    exe = os.path.join(os.path.dirname(sys.executable), "emu")
    r = subprocess.run([exe, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "pipeline" in r.stdout


def test_the_launcher_passes_arguments_and_the_exit_status_through(tmp_path):
    """`./emu` on a set-up checkout (its venv's stamp newer than pyproject.toml and
    constraints.txt) execs the venv's `emu` with the arguments: --version, and a usage error
    as one line with exit status 2. The venv is this one's `emu` script (EMU_VENV)."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "emu").symlink_to(os.path.join(os.path.dirname(sys.executable), "emu"))
    (venv / ".emu-installed").touch()  # made after the checkout's files: no set-up step runs
    env = {**os.environ, "EMU_VENV": str(venv), "PYTHONPATH": ROOT}  # this checkout's code
    launch = lambda *a: subprocess.run([os.path.join(ROOT, "emu"), *a], capture_output=True, text=True, env=env,
                                       timeout=120)
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    r = launch("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"emu {version} (emu-stepfield)", r.stderr
    r = launch("actions", "--step", "x")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "emu: error: unrecognized arguments: --step x (see emu -h)"], r.stderr


def test_export_command_writes_a_package(tmp_path):
    """`emu export`: dataset -> J48 -> a package that loads with its own runtime."""
    import numpy as np
    import pyarrow as pa

    from cloning.core.features import block_patterns_spec, planes_deviations_spec
    from cloning.evaluate.cloned import load_runtime
    from cloning.learn.dataset import DatasetConfig, feature_columns, write_dataset

    cols = feature_columns(DatasetConfig().features)
    rng = np.random.default_rng(0)
    n = 60
    data = {c: rng.normal(size=n).astype(np.float32) for c in cols}
    data.update(trace=["t"] * n, episode=np.zeros(n, np.int32), terrain_id=np.zeros(n, np.int64),
                step=np.arange(n, dtype=np.int32), instructor=["autonomous"] * n, footprint=np.full(n, 0.7),
                terrain_seed=np.zeros(n, np.int64), seed=np.zeros(n, np.int64), sensor_seed=np.zeros(n, np.int64),
                action=np.where(data[cols[0]] > 0, 1, 3).astype(np.int8), action_name=["x"] * n,
                flags=np.zeros(n, np.int32))
    import json

    meta = {"emu.dataset.format": "emu-dataset", "emu.dataset.version": "1",
            "emu.dataset.feature_specs": json.dumps({"block_patterns": block_patterns_spec().to_dict(),
                                                     "planes_deviations": planes_deviations_spec().to_dict()})}
    table = pa.table(data).replace_schema_metadata(meta)
    ds = tmp_path / "d.parquet"
    write_dataset(str(ds), table)
    out = tmp_path / "pkg"
    assert main(["export", "--dataset", str(ds), "--out", str(out)]) == 0
    import hashlib

    card = (out / "emu_controller" / "MODEL.md").read_text()  # the model card names the dataset and its sizes
    assert f"- dataset sha256: `{hashlib.sha256(ds.read_bytes()).hexdigest()}`" in card
    assert "- examples the tree was fitted on: 60\n- terrains they come from: 1\n" in card and "Not evaluated" in card
    runtime = load_runtime(str(out))
    payload = runtime.load_model_file(str(out / "emu_controller" / "model.json"))
    # as the pipeline ships its clones: Laplace leaves (every action P > 0), the rule at pf 0.3
    assert payload["leaf_estimate"] == "laplace" and payload["stuck"]["pf"] == 0.3
    leaves = lambda t: np.asarray(t["value"])[np.asarray(t["left"]) < 0]  # noqa: E731
    assert np.all(leaves(payload["tree"]) > 0)
    other = tmp_path / "pkg2"
    assert main(["export", "--dataset", str(ds), "--out", str(other), "--leaf-estimate", "frequency",
                 "--stuck-pf", "0.1"]) == 0
    payload = runtime.load_model_file(str(other / "emu_controller" / "model.json"))
    assert payload["leaf_estimate"] == "frequency" and payload["stuck"]["pf"] == 0.1
    assert np.any(leaves(payload["tree"]) == 0)  # a leaf of class 1 or 3 only gives the others P = 0
    # the MLP (its registry defaults, seed 0): the package's P(a|s) is fit_learner's on the dataset's rows
    from cloning.learn.dataset import examples, filter_footprint, read_dataset
    from cloning.learn.learners import fit_learner

    net = tmp_path / "mlp"
    assert main(["export", "--dataset", str(ds), "--out", str(net), "--learner", "mlp"]) == 0
    runtime = load_runtime(str(net))
    payload = runtime.load_model_file(str(net / "emu_controller" / "model.json"))
    assert "tree" not in payload and payload["learner"]["kind"] == "mlp" and payload["stuck"]["pf"] == 0.3
    X, y, _ = examples(filter_footprint(read_dataset(str(ds)), 0.5, 1.0), "planes_deviations")
    np.testing.assert_allclose(runtime.Controller(payload).proba(X), fit_learner("mlp", X, y).predict_proba(X),
                               rtol=0, atol=1e-12)
    assert "- examples the network was fitted on: 60\n" in (net / "emu_controller" / "MODEL.md").read_text()


def test_emu_test_runs_the_suite_with_pytest_flags():
    """`.venv/bin/emu test` is `./emu test`: pytest in the repository, its flags passed through
    in their order, flags with a separate value too (-p no:xdist, the caller's choice of no
    worker processes, keeps the spread over the cores out: its
    flags are test_emu_test_spreads_the_files_over_the_cores_unless_told_otherwise's, and
    `.ci/run` is `./emu test -q` itself; two xdist workers here cost ~12 s of CPU)."""
    r = subprocess.run([sys.executable, "-m", "cloning.app.cli", "test", "-q", "-p", "no:xdist", "-k", "not nothing",
                        "tests/emu_mjx/test_files.py"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "3 passed" in r.stdout and "bringing up nodes" not in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    bad = subprocess.run([sys.executable, "-m", "cloning.app.cli", "actions", "-q"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unrecognized arguments: -q" in bad.stderr


def test_emu_test_spreads_the_files_over_the_cores_unless_told_otherwise():
    from cloning.app.cli import MAX_TEST_WORKERS, pytest_worker_flags

    assert pytest_worker_flags(["-q"], cpu_count=2, have_xdist=True, memory_gb=8) == ["-n", "2", "--dist", "loadgroup"]
    assert pytest_worker_flags([], cpu_count=64, have_xdist=True, memory_gb=512)[1] == str(MAX_TEST_WORKERS)
    for chosen in (["-n", "0"], ["-n4"], ["--numprocesses=3"], ["-p", "no:xdist"], ["-x", "--pdb"], ["--trace"]):
        assert pytest_worker_flags(["-q", *chosen], cpu_count=8, have_xdist=True) == [], chosen
    assert pytest_worker_flags(["-q"], cpu_count=1, have_xdist=True) == []
    assert pytest_worker_flags(["-q"], cpu_count=8, have_xdist=False) == []
    assert pytest_worker_flags(["-q"], cpu_count=8, have_xdist=True, memory_gb=7.0)[1] == "2"  # 3 GB a worker
    assert pytest_worker_flags(["-q"], cpu_count=8, have_xdist=True, memory_gb=5.0) == []
    assert pytest_worker_flags(["-k", "-n_thing"], cpu_count=2, have_xdist=True, memory_gb=8) != []  # a -k expression is not -n


def test_a_bad_stuck_pf_is_one_line_before_any_work(capsys):
    assert main(["pipeline", "--stuck-pf", "1.5", "--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["emu: error: --stuck-pf: StuckParams.pf: expected 0 < pf <= 1, got 1.5"]
    assert main(["pipeline", "--stuck-pf", "0.3,1.5", "--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["emu: error: --stuck-pf: StuckSweepConfig.pfs: expected penalty factors 0 < pf <= 1, got (0.3, 1.5)"]
    assert main(["pipeline", "--stuck-pf", "0.3,0.1", "--stuck-pf-terrains", "0", "--out", "/nonexistent/x"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "emu: error: --stuck-pf-terrains: StuckSweepConfig.terrains: expected >= 1, got 0"]
    assert main(["pipeline", "--stuck-pf", "0.3,0.1", "--train-terrains", "1001", "--out", "/nonexistent/x"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "emu: error: --stuck-pf: PipelineConfig.stuck_sweep: the validation terrains start at training-family id 1000, "
        "but the demonstrations and DAgger use ids 0-1000"]


def _bad_inputs(tmp: str) -> list[tuple[list[str], str]]:
    """(emu arguments, what the one error line must name): files and folders made in ``tmp``."""
    j = lambda *p: os.path.join(tmp, *p)
    os.makedirs(j("folder"), exist_ok=True)
    os.makedirs(j("pkg"), exist_ok=True)
    os.makedirs(j("victim", "sub"), exist_ok=True)  # a user's folder: --overwrite must not delete it
    files = {"a_file": "x\n", os.path.join("victim", "thesis.txt"): "draft\n", "deep.json": "[" * 100_000 + "]" * 100_000,
             "fields.json": '{"kind": "sequence", "fields": [' * 300 + '{"kind": "flat"}' + "]}" * 300,
             "levels.json": '{"kind": "stepfield", "levels": 1e30}',
             "levels_int.json": '{"kind": "stepfield", "levels": 1' + "0" * 30 + "}",
             "huge.json": '{"kind": "stepfield", "nx": 100000000, "ny": 100000000}'}
    for name, text in files.items():
        with open(j(name), "w") as f:
            f.write(text)
    with open(j("binary.json"), "wb") as f:
        f.write(bytes(range(256)))
    show = ["terrain", "show", "--png", j("t.png")]
    return [
        (show + ["--spec", j("missing.json")], "--spec"),
        (show + ["--spec", j("folder")], "--spec"),
        (show + ["--spec", j("deep.json")], "nested too deeply"),
        (show + ["--spec", j("fields.json")], "TerrainSpec.fields[0].kind"),
        (show + ["--spec", j("binary.json")], "not UTF-8 text"),
        (show + ["--spec", j("levels.json")], "TerrainSpec.levels"),
        (show + ["--spec", j("levels_int.json")], "TerrainSpec.levels"),
        (show + ["--spec", j("huge.json")], "TerrainSpec.nx"),
        (["terrain", "show", "--png", j("folder")], "--png"),
        (show + ["--pose", "1,a"], "--pose"),
        (["drive", "--out", j("a_file")], "--out"),
        (["pipeline", "--out", j("a_file")], "--out"),
        (["instruct", "--terrains", "1", "--seed", "1", "--out", j("a_file")], "--out"),
        (["instruct", "--terrains", "1", "--seed", "1", "--out", j("inst"), "--pool", "-1"], "--pool"),
        (["compare", "--run", j("folder"), "--out", j("cmp"), "--episodes", "-3"], "--episodes"),
        (["pipeline", "--seed", "-1", "--out", j("p")], "--seed"),
        (["export", "--dataset", j("d.parquet"), "--out", j("victim"), "--overwrite"], "thesis.txt"),
        (["export", "--dataset", j("d.parquet"), "--out", j("pkg")], "--overwrite"),
        (["export", "--dataset", j("missing.parquet"), "--out", j("new_pkg")], "missing.parquet"),
        (["export", "--dataset", j("d.parquet"), "--out", j("new_pkg"), "--stuck-pf", "1.5"], "pf"),
        (["export", "--dataset", j("d.parquet"), "--out", j("new_pkg"), "--learner", "cart", "--leaf-estimate",
          "laplace"], "--leaf-estimate laplace"),
        (["export", "--dataset", j("d.parquet"), "--out", j("new_pkg"), "--learner", "mlp", "--leaf-estimate",
          "frequency"], "--leaf-estimate: the mlp learner has no leaves"),
        (["drive", "--terrains", "-1", "--out", j("drive")], "--terrains"),
        (["drive", "--terrains", "x"], "--terrains"),
        (["console", "--port", "99999"], "--port"),
        (["pipeline", "--human", j("no_such_folder"), "--out", j("p")], "--human"),
        (["instruct", "--terrains", "1", "--out", j("i")], "--seed"),
        (["sysid", "--logs", j("no_such_logs"), "--lm-steps", "-1"], "--lm-steps"),
        (["sysid", "--logs", j("no_such_logs"), "--tolerance", "5"], "--tolerance"),
        (["sysid", "--logs", j("no_such_logs"), "--tangent-clip", "-1"], "--tangent-clip"),
        (["sysid", "--logs", j("no_such_logs"), "--timestep", "0"], "--timestep"),
        (["sysid", "--logs", j("no_such_logs"), "--timestep", "fine"], "--timestep"),
    ]


def test_bad_input_is_one_line_naming_the_flag_or_file_with_status_2(tmp_path):
    """Run through the `emu` command's own `main` (`run_cli`; the process-level contract, that
    `python -m cloning.app.cli` and the launchers exit with main's status 2 and one stderr line,
    is test_config_reads_back_what_a_run_wrote's, test_emu_test_runs_the_suite_with_pytest_flags'
    and test_the_launcher_passes_arguments_and_the_exit_status_through's): exit status 2,
    one line on stderr, no traceback."""
    wrong = []
    for args, names in _bad_inputs(str(tmp_path)):
        r = run_cli(args, cwd=tmp_path)
        if r.code != 2 or len(r.err_lines) != 1 or names not in r.err_lines[0]:
            wrong.append((" ".join(args[:4]), r.code, r.err[-400:]))
    assert not wrong, wrong
    assert not os.path.exists(tmp_path / "p") and not os.path.exists(tmp_path / "drive")  # refused before any work
    assert not os.path.exists(tmp_path / "inst") and not os.path.exists(tmp_path / "cmp")
    assert (tmp_path / "victim" / "thesis.txt").read_text() == "draft\n" and (tmp_path / "victim" / "sub").is_dir()


def test_config_files_of_older_runs_read_as_the_same_settings(tmp_path):
    """config.json files written before PipelineConfig composed its parts (flat keys: one
    written by that code for each of the three starting configurations, data/flat_configs.json)
    read as today's configurations, and today's nested ones read back the same."""
    import json

    from cloning.app.cli import read_pipeline_config
    from cloning.app.config import PipelineConfig

    old = json.loads((Path(__file__).parent / "data" / "flat_configs.json").read_text())
    for name, cfg in (("small", PipelineConfig()), ("full", PipelineConfig.full()),
                      ("small_dagger", PipelineConfig.small_dagger())):
        assert "max_expansions" in old[name] and "search" not in old[name]  # the flat form
        (tmp_path / f"{name}.json").write_text(json.dumps({"pipeline": old[name]}))
        assert read_pipeline_config(str(tmp_path / f"{name}.json")) == cfg, name
        assert PipelineConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg, name
    for pool in (-1, 0, 2.5, True):  # {"instruct_pool": -1} once made the instructor spin for ever (issue 40)
        with pytest.raises(ValueError, match="PipelineConfig.instruct_pool"):
            PipelineConfig.from_dict({"instruct_pool": pool})
    # settings that once failed after the instructor stage, or ran to a report of zeros (issue 40)
    for bad, field in (({"step_budget": -5}, "step_budget"), ({"step_budget": 0}, "step_budget"),
                       ({"eval_episodes": 0}, "eval_episodes"), ({"extractors": ["nope"]}, "extractors"),
                       ({"select_fractions": [2, -1]}, "select_fractions"), ({"train_seed": 2**70}, "train_seed"),
                       ({"stuck_variants": []}, "stuck_variants"), ({"recordings": -1}, "recordings")):
        with pytest.raises(ValueError, match=f"PipelineConfig.{field}"):
            PipelineConfig.from_dict(bad)
    # --seed S: every seed of the run from one, the terrain families kept apart
    seeded = PipelineConfig().with_seed(5)
    assert (seeded.train_seed, seeded.eval_seed, seeded.select_seed, seeded.dagger.seed) == (5, 6, 7, 8)
    assert dataclasses.replace(seeded, train_seed=11, eval_seed=22, select_seed=33,
                               dagger=PipelineConfig().dagger) == PipelineConfig()  # nothing else changes
    # a flat setting lands in its part, and refusals name the part's own field
    assert PipelineConfig.from_dict({"batch_nodes": 3, "stuck_pf": 0.5}).search.batch_nodes == 3
    with pytest.raises(ValueError, match="StuckParams.pf"):
        PipelineConfig.from_dict({"stuck_pf": 2.0})
    with pytest.raises(ValueError, match=r"PipelineConfig.search: unknown settings \['depth'\]"):
        PipelineConfig.from_dict({"search": {"depth": 3}})


def test_a_run_s_extractors_reach_its_dataset_and_a_default_run_s_fingerprints_stay():
    """The pipeline's extractors become its replay's `DatasetConfig.extractors` (the paper's
    two held always, so not repeated); with the paper's two alone neither the dataset's
    stored config nor the stages' fingerprints of the replay gain a key (old run folders
    keep their finished stages)."""
    from cloning.app.config import PipelineConfig
    from cloning.learn.dataset import config_inputs

    run = PipelineConfig(extractors=("planes_deviations", "height_patch", "paper_both"))
    assert run.dataset_config().extractors == ("height_patch", "paper_both")
    assert config_inputs(run.dataset_config())["extractors"] == ("height_patch", "paper_both")
    default = PipelineConfig().dataset_config()
    assert default.extractors == () and "extractors" not in config_inputs(default)
    assert "extractors" not in default.to_dict()
    assert set(config_inputs(default)) == set(dataclasses.asdict(default)) - {"extractors"}


def test_config_reads_back_what_a_run_wrote(tmp_path):
    """--config FILE starts from a written config.json; other flags override it; bad files are one line."""
    import json

    from cloning.app.cli import read_pipeline_config
    from cloning.app.config import PipelineConfig
    from cloning.app.dagger import DaggerConfig

    cfg = PipelineConfig(train_terrains=3, extractors=("block_patterns",), dagger=DaggerConfig(beta=(0.25, 0.1)),
                         footprint=None)
    (tmp_path / "config.json").write_text(json.dumps({"pipeline": cfg.to_dict(), "train_seeds": [1]}))
    assert read_pipeline_config(str(tmp_path / "config.json")) == cfg
    (tmp_path / "bad.json").write_text(json.dumps({"pipeline": {"train_terrain": 3}}))
    r = subprocess.run([sys.executable, "-m", "cloning.app.cli", "pipeline", "--config", str(tmp_path / "bad.json")],
                       capture_output=True, text=True, cwd=ROOT)  # a real process: main's 2 is its exit status
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "unknown settings ['train_terrain']" in lines[0], r.stderr


def test_dagger_labeller_flag_sets_the_dagger_config_s_labeller(tmp_path, monkeypatch, capsys):
    """--dagger-labeller of `emu dagger` / `emu pipeline` lands in `DaggerConfig.labeller`, the
    default "instructor" where it is not given; its help says the default."""
    import cloning.app.pipeline as P
    from cloning.app.config import PipelineConfig

    seen = []
    monkeypatch.setattr(P, "run_pipeline", lambda cfg, out, **kw: seen.append(cfg))  # the settings, not the run
    assert main(["dagger", "--dagger-labeller", "map_astar", "--out", str(tmp_path / "d")]) == 0
    assert main(["pipeline", "--dagger", "1", "--out", str(tmp_path / "p")]) == 0
    small = PipelineConfig.small_dagger()
    assert seen[0] == dataclasses.replace(small, dagger=dataclasses.replace(small.dagger, labeller="map_astar"))
    assert seen[1].dagger.labeller == "instructor"
    help_text = " ".join(dict(_parsers(build_parser()))[("dagger",)].format_help().split())
    assert "{instructor,map_astar,policy}" in help_text and "(default: the config's instructor)" in help_text
    with pytest.raises(SystemExit) as e:
        main(["dagger", "--dagger-labeller", "oracle", "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    assert "--dagger-labeller" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_the_policy_labeller_flags_set_the_teacher_and_the_leaf_budget(tmp_path, monkeypatch):
    """--dagger-labeller policy --dagger-teacher FILE --dagger-max-leaves N land in `DaggerConfig`
    together (the labeller needs its teacher), the teacher's path made absolute."""
    import numpy as np

    import cloning.app.pipeline as P
    from cloning.app.config import PipelineConfig
    from cloning.core.features import planes_deviations_spec
    from cloning.learn.learners import fit_learner
    from cloning.learn.teacher import save_teacher

    X = np.random.default_rng(0).normal(size=(20, len(planes_deviations_spec()))).astype(np.float32)
    save_teacher(str(tmp_path / "t.npz"), fit_learner("mlp", X, np.resize([1, 4], 20), epochs=1), "planes_deviations")
    seen = []
    monkeypatch.setattr(P, "run_pipeline", lambda cfg, out, **kw: seen.append(cfg))
    monkeypatch.chdir(tmp_path)
    assert main(["dagger", "--dagger-labeller", "policy", "--dagger-teacher", "t.npz", "--dagger-max-leaves", "300",
                 "--out", str(tmp_path / "d")]) == 0
    small = PipelineConfig.small_dagger()
    assert seen[0] == dataclasses.replace(small, dagger=dataclasses.replace(
        small.dagger, labeller="policy", teacher=str(tmp_path / "t.npz"), max_leaves=300))
