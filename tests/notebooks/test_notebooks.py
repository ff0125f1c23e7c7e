"""The notebooks run top to bottom in a Jupyter kernel (nbclient, as Jupyter runs them),
each in a folder of its own; they are saved without outputs and define no library code."""

import json
import os
import re
import sys

import pytest

NOTEBOOKS = os.path.join(os.path.dirname(__file__), "..", "..", "notebooks")
NAMES = sorted(f for f in os.listdir(NOTEBOOKS) if f.endswith(".ipynb"))
# the notebooks that cover the three ways the project is used
EXPECTED = {"experiment.ipynb", "integrator.ipynb", "compare_reports.ipynb", "quick_tour.ipynb"}


def _code_cells(name):
    nb = json.load(open(os.path.join(NOTEBOOKS, name)))
    return [c for c in nb["cells"] if c["cell_type"] == "code"]


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory):
    """A kernel spec of this interpreter (the venv's python), named after it, so the notebooks
    run with the same packages as the tests whatever other kernels are installed."""
    name = re.sub(r"[^A-Za-z0-9._-]", "-", f"emu-{os.path.basename(sys.prefix)}-py{sys.version_info[0]}"
                                               f"{sys.version_info[1]}")
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / name
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": f"emu ({sys.executable})", "language": "python"}))
    old = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = os.pathsep.join([str(root)] + ([old] if old else []))
    yield name
    if old is None:
        del os.environ["JUPYTER_PATH"]
    else:
        os.environ["JUPYTER_PATH"] = old


def test_the_three_uses_have_notebooks():
    assert EXPECTED <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_saved_clean(name):
    """No outputs or execution counts are saved, and no function or class is defined:
    the notebooks call the library."""
    for c in _code_cells(name):
        assert c.get("outputs") == [] and c.get("execution_count") is None, f"{name}: saved with outputs"
        src = "".join(c["source"])
        assert not re.search(r"^\s*(def|class)\s", src, re.M), f"{name}: defines code:\n{src}"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, kernel_name, tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(os.path.join(NOTEBOOKS, name), as_version=4)
    client = NotebookClient(nb, kernel_name=kernel_name, timeout=600, allow_errors=False,
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # CellExecutionError (with the cell and its traceback) if any cell fails
