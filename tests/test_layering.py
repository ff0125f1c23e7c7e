"""The layout holds the data flow of docs/design.md: import rules (import-linter) and lint (ruff).

The contracts live in pyproject.toml ([tool.importlinter]): emu_mjx <- search <- cloning;
inside cloning core <- learn <- deploy <- evaluate | console <- app; and cloning.core
imports only the standard library, numpy and its siblings.
"""

import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tool(name):
    path = shutil.which(name, path=os.path.dirname(sys.executable)) or shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is not installed; it is in the dev extra (pip install -e '.[dev]')")
    return path


def test_import_contracts_hold():
    r = subprocess.run([_tool("lint-imports"), "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "3 kept, 0 broken" in r.stdout


def test_a_forbidden_import_is_caught(tmp_path):
    """The contracts can fail: a copy of the tree whose core imports emu_mjx is refused."""
    for pkg in ("emu_mjx", "search", "cloning"):
        shutil.copytree(os.path.join(ROOT, pkg), tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "static"))
    shutil.copy(os.path.join(ROOT, "pyproject.toml"), tmp_path)
    with open(tmp_path / "cloning" / "core" / "stuck.py", "a") as f:
        f.write("\nfrom emu_mjx.robot import ACTION_NAMES  # noqa: E402,F401\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    r = subprocess.run([_tool("lint-imports"), "--no-cache"], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert r.returncode != 0 and "cloning.core.stuck -> emu_mjx.robot" in r.stdout, r.stdout[-3000:]


def test_ruff_is_clean():
    r = subprocess.run([_tool("ruff"), "check", "."], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-4000:]
