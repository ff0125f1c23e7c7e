"""Exported packages have an identity of their own (issue 15): two different models exported
with the defaults are the distribution ``emu_controller`` at two versions, so installing the
second where the first is installed makes pip replace it, and the second model is the one
that acts. The wheel is checked as pip and the wheel format see it (names, RECORD hashes),
and its metadata against the dataset file, `emu --version` and `git rev-parse HEAD`.

The environment is a new venv without pip (pip runs from this one, ``pip --python``) that
sees numpy alone: a folder holding links to this environment's numpy, named by a .pth file.
"""

import base64
import hashlib
import json
import os
import re
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from packaging.version import InvalidVersion, Version

from cloning.app.cli import main, package_version
from cloning.core.features import planes_deviations_spec
from cloning.deploy.export import PACKAGE_VERSION, check_version, export_controller, wheel_path
from cloning.learn.learners import fit_learner

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
FRAME = ("{'range': np.full((144, 176), 1.5, np.float32), 'attitude': np.zeros(3, np.float32), "
         "'pose': np.zeros(3, np.float32), 'goal': np.array([-0.5, 0.5, 0.0], np.float32)}")
# in the venv: what acts (the installed package's decision on a frame) and who it says it is
PROBE = f"""
import hashlib, json, numpy as np
from importlib import metadata
import emu_controller as ec
decision = ec.Controller.load().act({FRAME})
dists = [d.metadata["Name"] for d in metadata.distributions() if d.metadata["Name"] != "pip"]
print(json.dumps({{"action": int(decision.action), "version": ec.__version__, "file": ec.__file__,
                  "dist_version": metadata.version("emu_controller"), "dists": dists,
                  "model_sha": hashlib.sha256(open(ec.model_path(), "rb").read()).hexdigest()}}))
"""


def _export(path, action: int, **kw) -> str:
    """A package whose tree always picks `action` (a one-leaf J48 tree on random rows)."""
    X = np.random.default_rng(action).normal(size=(20, len(planes_deviations_spec()))).astype(np.float32)
    return export_controller(fit_learner("j48", X, np.full(20, action)), str(path), extractor="planes_deviations",
                             **kw)


def _info(pkg: str) -> dict:
    with open(os.path.join(pkg, "export.json")) as f:
        return json.load(f)


def _sha(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


@pytest.fixture(scope="module")
def packages(tmp_path_factory):
    """Two models (constant actions 1 and 3), the first with a dataset file."""
    root = tmp_path_factory.mktemp("identity")
    dataset = root / "d.parquet"
    dataset.write_bytes(b"not a real dataset: export only hashes it")
    return _export(root / "a", 1, dataset=str(dataset)), _export(root / "b", 3), str(dataset)


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    """A venv (no pip, no system site-packages) whose only package beside the stdlib is numpy."""
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root / "env")], check=True)
    numpy_only = root / "numpy_only"
    numpy_only.mkdir()
    here = os.path.dirname(os.path.dirname(np.__file__))
    for name in ("numpy", "numpy.libs"):
        if os.path.exists(os.path.join(here, name)):
            os.symlink(os.path.join(here, name), numpy_only / name)
    py = str(root / "env" / "bin" / "python")
    site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], check=True,
                          capture_output=True, text=True).stdout.strip()
    with open(os.path.join(site, "numpy_only.pth"), "w") as f:
        f.write(str(numpy_only) + "\n")
    return py


def _pip_install(py: str, wheel: str) -> str:
    """pip install (offline, no dependencies, as the export's hint says) into `py`'s venv; its output."""
    r = subprocess.run([sys.executable, "-m", "pip", "--python", py, "install", "--no-index", "--no-deps", wheel],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout + r.stderr


def _probe(py: str, cwd: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    r = subprocess.run([py, "-c", PROBE], capture_output=True, text=True, cwd=cwd, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


def test_second_model_installed_after_the_first_is_the_one_that_acts(packages, venv, tmp_path):
    a, b, _ = packages
    ia, ib = _info(a), _info(b)
    _pip_install(venv, wheel_path(a))
    first = _probe(venv, str(tmp_path))
    assert "site-packages" in first["file"]  # the installed copy
    assert (first["action"], first["version"], first["model_sha"]) == (1, ia["version"], ia["model_file_sha256"])
    out = _pip_install(venv, wheel_path(b))
    assert "already installed" not in out and "already satisfied" not in out, out
    assert f"Successfully uninstalled emu_controller-{ia['version']}" in out, out
    second = _probe(venv, str(tmp_path))
    assert second["action"] == 3 and second["model_sha"] == ib["model_file_sha256"] == _sha(
        os.path.join(b, "emu_controller", "model.json"))
    assert second["version"] == second["dist_version"] == ib["version"] != ia["version"]
    assert second["dists"] == ["emu_controller"]  # the first is gone, not installed beside it


def test_versions_name_the_model_and_code(packages, tmp_path):
    a, b, dataset = packages
    ia, ib = _info(a), _info(b)
    for pkg, info in ((a, ia), (b, ib)):
        model_sha = _sha(os.path.join(pkg, "emu_controller", "model.json"))
        assert re.fullmatch(rf"{re.escape(PACKAGE_VERSION)}\+m{model_sha[:12]}\.c[0-9a-f]{{8}}", info["version"])
        assert str(Version(info["version"])) == info["version"]
        assert os.path.basename(wheel_path(pkg)) == f"emu_controller-{info['version']}-py3-none-any.whl"
    assert ia["code_sha256"] == ib["code_sha256"] and ia["model_file_sha256"] != ib["model_file_sha256"]
    again = _info(_export(tmp_path / "a_again", 1, dataset=dataset))  # the same model and code: the same version
    assert again["version"] == ia["version"]


def _git_head() -> str | None:
    try:
        r = subprocess.run(["git", "-C", REPO, "rev-parse", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _wheel_files(wheel: str) -> dict:
    with zipfile.ZipFile(wheel) as z:
        return {n: z.read(n) for n in z.namelist()}


def test_wheel_metadata_and_record(packages):
    a, _, dataset = packages
    info = _info(a)
    files = _wheel_files(wheel_path(a))
    dist_info = f"emu_controller-{info['version']}.dist-info"
    meta = files[f"{dist_info}/METADATA"].decode()
    assert f"\nName: emu_controller\nVersion: {info['version']}\n" in meta
    assert info["dataset_sha256"] == _sha(dataset) == info["provenance"]["dataset_sha256"]
    assert info["emu_version"] == package_version() and info["git_commit"] == _git_head()
    for value in (info["dataset_sha256"], info["emu_version"], info["model_file_sha256"], info["code_sha256"]):
        assert value in meta
    if info["git_commit"]:
        assert info["git_commit"] in meta
    # RECORD lists every other file with its urlsafe-base64 sha256 and size (PEP 376 / 427)
    record = [line.split(",") for line in files[f"{dist_info}/RECORD"].decode().splitlines()]
    assert {r[0] for r in record} == set(files)
    for path, digest, size in record:
        if path != f"{dist_info}/RECORD":
            h = base64.urlsafe_b64encode(hashlib.sha256(files[path]).digest()).rstrip(b"=").decode()
            assert (digest, int(size)) == (f"sha256={h}", len(files[path])), path
    with open(os.path.join(a, "emu_controller", "model.json"), "rb") as f:
        assert files["emu_controller/model.json"] == f.read()


def test_name_and_version_given(tmp_path):
    pkg = _export(tmp_path / "r", 2, name="Robot.A-ctl", version="2.0rc1+robot.a")
    info = _info(pkg)
    assert (info["name"], info["version"]) == ("Robot.A-ctl", "2.0rc1+robot.a")
    wheel = wheel_path(pkg)
    assert os.path.basename(wheel) == "robot_a_ctl-2.0rc1+robot.a-py3-none-any.whl"
    assert "name = \"Robot.A-ctl\"" in open(os.path.join(pkg, "pyproject.toml")).read()
    target = tmp_path / "target"  # pip accepts the wheel (its .dist-info matches the file name)
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-index", "--no-deps", "--target", str(target),
                        wheel], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (target / "robot_a_ctl-2.0rc1+robot.a.dist-info" / "METADATA").exists()
    init = (target / "emu_controller" / "__init__.py").read_text()
    assert '__version__ = "2.0rc1+robot.a"' in init


@pytest.mark.parametrize("v", ["1.0.0", "2", "0.1.dev3", "1.0rc2", "1!2.0.post1", "1.0.0+m0a1b.c99", "1.0+0",
                               "1.0-rc1", "v1.0", "1.0.0+M1", "01.0", "1.0+01", "1.0+", "1..0", "", "1.0 ",
                               "1.0.0+a_b", "1.0RC1", "1.0.0.dev01"])
def test_check_version_accepts_exactly_canonical_pep440(v):
    try:
        canonical = str(Version(v)) == v
    except InvalidVersion:
        canonical = False
    if canonical:
        assert check_version(v) == v
    else:
        with pytest.raises(ValueError, match="--version"):
            check_version(v)


@pytest.mark.parametrize("flags, flag", [(["--name", "bad name"], "--name"), (["--name=-x"], "--name"), (["--name", "ctl_"], "--name"),
                                         (["--version", "1.0-rc1"], "--version")])
def test_bad_name_or_version_is_a_one_line_error_before_any_work(flags, flag, tmp_path, capsys):
    out = tmp_path / "pkg"
    assert main(["export", "--dataset", str(tmp_path / "missing.parquet"), "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and flag in err and "missing.parquet" not in err
    assert not out.exists()


def test_model_card_names_the_training_data_and_ships_in_the_wheel(packages):
    """MODEL.md in the wheel: the dataset file's sha256 (computed here from the file) and
    "not evaluated" for a package `emu export` wrote."""
    a, b, dataset = packages
    card = _wheel_files(wheel_path(a))["emu_controller/MODEL.md"].decode()
    assert f"- dataset sha256: `{_sha(dataset)}`" in card
    assert card == open(os.path.join(a, "emu_controller", "MODEL.md")).read()
    assert "## Held-out evaluation" in card and "Not evaluated" in card
    assert "- dataset sha256: not recorded" in _wheel_files(wheel_path(b))["emu_controller/MODEL.md"].decode()


def test_evaluated_card_and_one_wheel_for_folders_of_one_model(tmp_path):
    """Two folders of the same model (as the pipeline's kept size-selection candidate and
    its shipped package are) share one wheel; the card written after an evaluation carries
    its numbers into that wheel, under the same version (the model did not change)."""
    from cloning.deploy import describe_package, share_wheels, write_model_card

    a, b, c = _export(tmp_path / "a", 1), _export(tmp_path / "b", 1), _export(tmp_path / "c", 3)
    version = _info(a)["version"]
    entry = {"controller": "Autonomous / X / Robot Stuck", "rule": "on, pf 0.8", "n": 16, "successes": 5,
             "ci_low": 0.142, "ci_high": 0.559, "terrains": "16 of seed 22 (native backend)", "report": "/r/summary.md"}
    write_model_card(b, [entry])
    wheels = share_wheels([b, a, c])
    assert wheels[b] == wheels[a] == wheel_path(a) == wheel_path(b) != wheels[c]
    assert not os.path.exists(os.path.join(a, "dist")) and os.path.isfile(wheels[b])
    assert describe_package(a)["shared_with"] == "b" and describe_package(b)["shared_with"] is None
    assert f"pip install --no-index --no-deps {os.path.relpath(wheels[b], a)}\n" in open(os.path.join(a, "README.md")).read()
    card = _wheel_files(wheels[a])["emu_controller/MODEL.md"].decode()
    assert "| Autonomous / X / Robot Stuck | on, pf 0.8 | 16 | 5 | 31.2 % | 14.2 % - 55.9 % |" in card
    assert "`/r/summary.md`" in card and "Not evaluated" not in card
    assert _info(b)["version"] == version and os.path.basename(wheels[b]).startswith(f"emu_controller-{version}-")
    write_model_card(a, None)  # a card written again: the folder has its own wheel, as exported
    own = os.path.join(a, "dist", os.path.basename(wheels[b]))
    assert wheel_path(a) == own and os.path.isfile(own) and describe_package(a)["shared_with"] is None
    assert "pip install --no-index --no-deps dist/" in open(os.path.join(a, "README.md")).read()
    assert "Not evaluated" in _wheel_files(own)["emu_controller/MODEL.md"].decode()
