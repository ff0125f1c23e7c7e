"""Cloned controllers run each exported package's own runtime (cloning.evaluate.cloned)."""

import os
import sys

import numpy as np
import pytest

from cloning.core.features import planes_deviations_spec
from cloning.deploy.export import export_controller
from cloning.evaluate.cloned import ClonedController, load_runtime
from cloning.learn.learners import fit_learner


def _export(path, action: int) -> str:
    """A package whose tree always picks `action` (a one-leaf J48 tree)."""
    d = len(planes_deviations_spec())
    X = np.random.default_rng(action).normal(size=(20, d)).astype(np.float32)
    return export_controller(fit_learner("j48", X, np.full(20, action)), str(path), extractor="planes_deviations")


def _mark(pkg: str, marker: str) -> None:
    """Append a constant to the package's copied runtime.py (its code now differs)."""
    with open(os.path.join(pkg, "emu_controller", "runtime.py"), "a") as f:
        f.write(f"\nMARKER = {marker!r}\n")


@pytest.fixture()
def packages(tmp_path):
    a, b = _export(tmp_path / "a", 1), _export(tmp_path / "b", 3)
    _mark(a, "a")
    _mark(b, "b")
    yield a, b
    for k in [k for k in sys.modules if k == "emu_controller" or k.startswith("emu_controller.")]:
        del sys.modules[k]


def test_two_packages_in_one_process_run_their_own_runtime_and_model(packages):
    a, b = packages
    # a plain `emu_controller` imported first (as an installed wheel would be) must not
    # stand in for the packages loaded afterwards
    sys.path.insert(0, a)
    try:
        import emu_controller.runtime as first
    finally:
        sys.path.remove(a)
    assert first.MARKER == "a"
    ra, rb = load_runtime(a), load_runtime(b)
    assert (ra.MARKER, rb.MARKER) == ("a", "b")
    assert os.path.dirname(ra.__file__) == os.path.join(a, "emu_controller")
    assert os.path.dirname(rb.__file__) == os.path.join(b, "emu_controller")
    x = np.zeros((1, len(planes_deviations_spec())))
    # Controller.load() with no path: the model file shipped next to each runtime
    assert int(np.argmax(ra.Controller.load().proba(x))) == 1
    assert int(np.argmax(rb.Controller.load().proba(x))) == 3
    ca, cb = ClonedController(a, "a").reset(2), ClonedController(b, "b").reset(1)
    assert len(ca.controllers) == 2 and all(type(c) is ra.Controller for c in ca.controllers)
    assert type(cb.controllers[0]) is rb.Controller
    assert ca.plain.tolist() == [-1, -1]  # no decision yet


def test_an_unchanged_folder_loads_once_and_an_edited_one_again(packages):
    a, _ = packages
    r1 = load_runtime(a)
    assert load_runtime(a) is r1
    _mark(a, "a2")
    r2 = load_runtime(a)
    assert r2 is not r1 and (r1.MARKER, r2.MARKER) == ("a", "a2")


def test_a_folder_without_a_model_file_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="model.json"):
        load_runtime(str(tmp_path))
