"""The house rules of docs/design.md that import-linter cannot state, checked on the source.

- No private name (``_x``, not a dunder) is imported from another module or read off an
  imported module (``mod._x``), in the packages, benchmarks, tests or notebooks: what one
  module needs from another is public in the right room.
- No import circle between modules, counting imports inside functions too (only
  ``if TYPE_CHECKING:`` blocks are left out, as they never run).
- No module of the packages over 800 lines and no function over 80.

Each checker is a function over a source tree, and each is shown to find a planted
violation in a small tree under ``tmp_path``, so that a pass means something.
"""
from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("emu_mjx", "search", "cloning")
SCRIPT_DIRS = ("benchmarks", "tests", "notebooks")
MAX_MODULE_LINES = 800
MAX_FUNCTION_LINES = 80


def module_name(root: Path, path: Path) -> str:
    """Dotted name of ``path`` under ``root`` (``pkg/__init__.py`` -> ``pkg``)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def sources(root: Path, dirs) -> dict[str, str]:
    """Module name -> Python source, for every ``.py`` file (and notebook code cell) under
    ``root/<dir>`` for each dir in ``dirs``. A notebook is one module, its cells joined."""
    out = {}
    for d in dirs:
        for path in sorted((root / d).rglob("*.py")):
            # The runtime template's siblings (features, tree, ...) are copied in at export.
            if ".ipynb_checkpoints" not in path.parts and "runtime_template" not in path.parts:
                out[module_name(root, path)] = path.read_text()
        for path in sorted((root / d).rglob("*.ipynb")):
            cells = json.loads(path.read_text()).get("cells", [])
            code = ["".join(c["source"]) if isinstance(c["source"], list) else c["source"]
                    for c in cells if c.get("cell_type") == "code"]
            # IPython magics are not Python; the checks only need the imports around them.
            lines = [ln for cell in code for ln in cell.splitlines() if not ln.lstrip().startswith(("%", "!"))]
            out[module_name(root, path)] = "\n".join(lines)
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def imports(tree: ast.AST, this: str, is_package: bool):
    """Yield ``(target_module, imported_name_or_None, alias, node)`` for every import that
    runs (``if TYPE_CHECKING:`` bodies skipped), relative imports resolved against ``this``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None, a.asname or a.name.split(".")[0], node
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = this.split(".") if is_package else this.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:
                yield base, a.name, a.asname or a.name, node
        stack.extend(ast.iter_child_nodes(node))


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_crossings(root: Path, dirs) -> list[str]:
    """Every private name one module takes from another module of ``root``, as
    ``"importer: target._name"``: ``from target import _name`` and ``target_alias._name``."""
    src = sources(root, dirs)
    local = {m.split(".")[0] for m in src}
    found = []
    for mod, text in src.items():
        tree = ast.parse(text)
        is_pkg = (root / Path(*mod.split(".")) / "__init__.py").exists()
        module_aliases = {}
        for target, name, alias, _ in imports(tree, mod, is_pkg):
            if target.split(".")[0] not in local or target == mod:
                continue
            if name is None:
                if alias == target or "." not in target or alias != target.split(".")[0]:
                    module_aliases[alias] = target  # `import x` or `import x.y as m`
            elif _private(name):
                found.append(f"{mod}: {target}.{name}")
            elif f"{target}.{name}" in src:
                module_aliases[alias] = f"{target}.{name}"
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and _private(node.attr)
                    and isinstance(node.value, ast.Name) and node.value.id in module_aliases):
                found.append(f"{mod}: {module_aliases[node.value.id]}.{node.attr}")
    return sorted(set(found))


def import_graph(root: Path, dirs) -> dict[str, set[str]]:
    """Module -> the modules of ``root`` it imports (``from pkg import sub`` counts as
    importing ``pkg.sub`` when that is a module, else ``pkg`` itself)."""
    src = sources(root, dirs)
    graph = {m: set() for m in src}
    for mod, text in src.items():
        is_pkg = (root / Path(*mod.split(".")) / "__init__.py").exists()
        for target, name, _, _ in imports(ast.parse(text), mod, is_pkg):
            dest = f"{target}.{name}" if name and f"{target}.{name}" in src else target
            if dest in src and dest != mod:
                graph[mod].add(dest)
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, on_stack, stack, comps = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        while work:
            node, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(comps)


def oversized(root: Path, dirs, max_module_lines: int = MAX_MODULE_LINES,
              max_function_lines: int = MAX_FUNCTION_LINES) -> list[str]:
    """Modules over ``max_module_lines`` lines and functions over ``max_function_lines``
    (from the ``def`` line to the last line of its body, decorators excluded)."""
    found = []
    for mod, text in sources(root, dirs).items():
        n = len(text.splitlines())
        if n > max_module_lines:
            found.append(f"{mod}: {n} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > max_function_lines:
                    found.append(f"{mod}.{node.name} (line {node.lineno}): {length} lines")
    return found


# --- the repository -----------------------------------------------------------------------

def test_no_private_name_crosses_a_module_boundary():
    assert private_crossings(ROOT, PACKAGES + SCRIPT_DIRS) == []


def test_no_import_circle_between_modules():
    assert import_circles(import_graph(ROOT, PACKAGES + SCRIPT_DIRS)) == []


def test_no_module_or_function_too_long_in_the_packages():
    assert oversized(ROOT, PACKAGES) == []


# --- the checkers find what they look for ---------------------------------------------------

@pytest.fixture
def planted(tmp_path):
    """A tiny tree with one of each violation, and clean code beside it."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from pkg.a import public\n__all__ = ['public']\n")
    (pkg / "a.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from pkg.c import C\n"
        "def public():\n    return 1\n"
        "def _helper():\n    return 2\n"
        "def uses_b():\n    from pkg import b\n    return b.VALUE\n")
    (pkg / "b.py").write_text("from pkg.a import _helper\nVALUE = _helper()\n")
    (pkg / "c.py").write_text("import pkg.a as alias\nfrom . import a\nC = alias._helper() + a.__name__.count('x')\n"
                              "def long():\n" + "    x = 1\n" * 90 + "    return x\n")
    (pkg / "d.py").write_text("from pkg.a import public\n")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "nb.ipynb").write_text(json.dumps({"cells": [
        {"cell_type": "markdown", "source": ["from pkg.a import _helper"]},
        {"cell_type": "code", "source": ["%matplotlib inline\n", "from pkg.a import _helper\n"]}]}))
    return tmp_path


def test_private_crossings_are_found_in_from_imports_attributes_and_notebooks(planted):
    assert private_crossings(planted, ("pkg", "tests")) == [
        "pkg.b: pkg.a._helper", "pkg.c: pkg.a._helper", "tests.nb: pkg.a._helper"]


def test_an_import_circle_through_a_lazy_import_is_found_and_type_checking_is_not(planted):
    graph = import_graph(planted, ("pkg",))
    assert graph["pkg.a"] == {"pkg.b"}  # the lazy one; the TYPE_CHECKING import of pkg.c is not run
    assert graph["pkg.c"] == {"pkg.a"}
    assert import_circles(graph) == [["pkg.a", "pkg.b"]]


def test_long_functions_and_modules_are_found(planted):
    assert oversized(planted, ("pkg",)) == ["pkg.c.long (line 4): 92 lines"]
    assert oversized(planted, ("pkg",), max_module_lines=50)[0] == "pkg.c: 95 lines"
