"""The notebooks run top to bottom (their code cells executed in order, without Jupyter)."""

import json
import os

import pytest

NOTEBOOKS = os.path.join(os.path.dirname(__file__), "..", "..", "notebooks")


@pytest.mark.parametrize("name", sorted(f for f in os.listdir(NOTEBOOKS) if f.endswith(".ipynb")))
def test_notebook_runs(name, tmp_path, monkeypatch):
    nb = json.load(open(os.path.join(NOTEBOOKS, name)))
    monkeypatch.chdir(tmp_path)
    scope = {}
    for cell in nb["cells"]:
        if cell["cell_type"] != "code":
            continue
        src = "".join(cell["source"])
        # Rich display is Jupyter's business; everything else runs as written.
        src = "\n".join(line for line in src.splitlines() if "IPython" not in line and not line.startswith("Image("))
        exec(compile(src, f"{name} cell", "exec"), scope)
