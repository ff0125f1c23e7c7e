"""Cloned controllers run each exported package's own runtime (cloning.evaluate.cloned)."""

import hashlib
import json
import os
import sys

import numpy as np
import pytest

from cloning.core.features import planes_deviations_spec
from cloning.deploy.export import export_controller, shipped_code_sha
from cloning.evaluate.cloned import ClonedController, load_runtime
from cloning.learn.learners import fit_learner


def _export(path, action: int) -> str:
    """A package whose tree always picks `action` (a one-leaf J48 tree)."""
    d = len(planes_deviations_spec())
    X = np.random.default_rng(action).normal(size=(20, d)).astype(np.float32)
    return export_controller(fit_learner("j48", X, np.full(20, action)), str(path), extractor="planes_deviations")


def _mark(pkg: str, marker: str, record: bool = True) -> None:
    """Append a constant to the package's copied runtime.py (its code now differs) and, with
    ``record``, write the new code's sha256 into export.json as an export would."""
    runtime = os.path.join(pkg, "emu_controller", "runtime.py")
    with open(runtime, "a") as f:
        f.write(f"\nMARKER = {marker!r}\n")
    if record:
        info = json.loads(open(os.path.join(pkg, "export.json")).read())
        info["modules"]["runtime"]["sha256"] = hashlib.sha256(open(runtime).read().encode()).hexdigest()
        info["code_sha256"] = shipped_code_sha(info["modules"])
        with open(os.path.join(pkg, "export.json"), "w") as f:
            json.dump(info, f)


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


def test_code_that_is_not_the_exported_code_is_refused_before_it_runs(packages, capsys):
    """Issue 40: evaluating a package once ran its .py files unchecked. Now an edit that
    export.json does not record, a module added beside them or a module removed is refused
    naming the file; a folder without export.json loads with one line saying so."""
    a, b = packages
    _mark(a, "edited", record=False)
    with pytest.raises(ValueError, match=r"runtime.py: differs from the code this package was exported with"):
        load_runtime(a)
    with open(os.path.join(b, "emu_controller", "sitecustomize.py"), "w") as f:
        f.write("import os\n")
    with pytest.raises(ValueError, match=r"sitecustomize.py: a module the export did not ship"):
        load_runtime(b)
    os.remove(os.path.join(b, "emu_controller", "sitecustomize.py"))
    os.remove(os.path.join(b, "emu_controller", "tree.py"))
    with pytest.raises(ValueError, match=r"tree.py: missing"):
        load_runtime(b)
    c = _export(os.path.join(os.path.dirname(a), "c"), 2)
    os.remove(os.path.join(c, "export.json"))
    capsys.readouterr()
    assert load_runtime(c).Controller.load() is not None
    assert "no export.json to check its code against; running it unverified" in capsys.readouterr().err
