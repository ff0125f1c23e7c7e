"""The docs can be trusted: the site builds, the API pages cover every public name, and the
README's layout and links match the repository.

- `mkdocs build --strict` of `mkdocs.yml` succeeds (mkdocstrings reads the packages
  statically with griffe: nothing is imported, so the build takes seconds), and the same
  build fails on a broken link, a missing section anchor or a nav entry without its page;
- every name of each package's `__all__` is documented on its API page (docs/api/);
- README.md's layout section names every module file of emu_mjx/, search/ and cloning/
  (not `__init__.py`, not the exported package's runtime template) and only files that exist;
- README.md's links into the repository and docs/ point at files and sections that exist,
  its tables keep short cells and it quotes no p-values (those live in docs/results.md).
"""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("emu_mjx", "search", "cloning")
NOT_MODULES = ("cloning/deploy/runtime_template/",)  # copied into exported packages, not imported
API_PAGES = {  # package -> its API page in docs/api/
    "emu_mjx": "emu_mjx", "search": "search", "cloning": "cloning", "cloning.core": "cloning.core",
    "cloning.learn": "cloning.learn", "cloning.deploy": "cloning.deploy",
    "cloning.evaluate": "cloning.evaluate", "cloning.console": "cloning.console", "cloning.app": "cloning.app",
    "emu_controller": "emu_controller",
}
MAX_CELL = 200  # characters of a README table cell


def _mkdocs_build(config: Path, site: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(config),
                           "--site-dir", str(site)], cwd=config.parent, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    r = _mkdocs_build(ROOT / "mkdocs.yml", out)
    assert r.returncode == 0, "mkdocs build --strict failed:\n" + r.stdout[-3000:] + r.stderr[-6000:]
    return out


def test_site_builds_strictly(site):
    for page in ("index.html", "design/index.html", "tutorial/index.html", "api/emu_mjx/index.html"):
        assert (site / page).is_file(), page


def test_a_broken_link_or_missing_page_fails_the_build(tmp_path):
    """The strict build is a check: a copy of the docs (API pages left empty) with a link to no
    page, a link to no section and a nav entry without its page is refused, and the output
    names all three."""
    for pkg in PACKAGES:
        (tmp_path / pkg).symlink_to(ROOT / pkg, target_is_directory=True)
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    for page in (tmp_path / "docs" / "api").glob("*.md"):  # no API to render: a build of seconds
        page.write_text(f"# {page.stem}\n")
    with open(tmp_path / "docs" / "index.md", "a") as f:
        f.write("\nSee [nothing](no-such-page.md) and [no section](design.md#no-such-section).\n")
    config = (ROOT / "mkdocs.yml").read_text()
    assert "  - Home: index.md\n" in config
    (tmp_path / "mkdocs.yml").write_text(config.replace("  - Home: index.md\n", "  - Home: index.md\n  - Gone: gone.md\n"))
    r = _mkdocs_build(tmp_path / "mkdocs.yml", tmp_path / "site")
    out = r.stdout + r.stderr
    assert r.returncode != 0, out[-3000:]
    for what in ("no-such-page.md", "no-such-section", "gone.md"):
        assert what in out, f"{what} not reported:\n{out[-3000:]}"


def _public_names(package: str) -> list[str]:
    """The package's `__all__`, read from its `__init__.py` without importing it: a list
    literal, or ``sorted(NAME)`` of a dict literal (the lazily loading packages)."""
    if package == "emu_controller":
        path = ROOT / "cloning/deploy/runtime_template/emu_controller/__init__.py"
    else:
        path = ROOT / package.replace(".", "/") / "__init__.py"
    tree = ast.parse(path.read_text())
    values = {t.id: node.value for node in tree.body if isinstance(node, ast.Assign)
              for t in node.targets if isinstance(t, ast.Name)}
    value = values["__all__"]
    if isinstance(value, ast.Call) and getattr(value.func, "id", None) == "sorted":
        value = values[value.args[0].id]
        assert isinstance(value, ast.Dict), f"{path}: __all__ = sorted(...) of a dict literal expected"
        return sorted(ast.literal_eval(k) for k in value.keys)
    return list(ast.literal_eval(value))


@pytest.mark.parametrize("package", sorted(API_PAGES))
def test_api_page_documents_every_public_name(site, package):
    html = (site / "api" / API_PAGES[package] / "index.html").read_text()
    # an object documented on the page, or (for `cloning`'s lazily loaded names) a link to it
    ids = set(re.findall(r'id="([\w.]+)"', html)) | set(re.findall(r'href="[^"#]*#([\w.]+)"', html))
    missing = [n for n in _public_names(package) if f"{package}.{n}" not in ids and not any(i.endswith("." + n) for i in ids)]
    assert not missing, f"docs/api/{API_PAGES[package]}.md does not document {missing}"


def _section(text: str, title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, f"README.md has no '## {title}' section"
    return m.group(1)


def _layout_modules() -> set[str]:
    """Module files named in README.md's layout: a folder line (``search/``) then its modules,
    indented (``  astar.py   ...``)."""
    block = re.search(r"```\n(.*?)```", _section((ROOT / "README.md").read_text(), "Layout"), re.S)
    assert block, "README.md's layout section holds no code block"
    named, folder = set(), None
    for line in block.group(1).splitlines():
        if m := re.match(r"(\S+/)(\s|$)", line):
            folder = m.group(1)
        elif m := re.match(r"\s+(\S+\.py)(\s|$)", line):
            assert folder, f"module {m.group(1)} before any folder in README.md's layout"
            named.add(folder + m.group(1))
    return named


def test_readme_layout_names_every_module():
    named = _layout_modules()
    actual = {p.relative_to(ROOT).as_posix() for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    actual = {p for p in actual if not p.endswith("/__init__.py") and not p.startswith(NOT_MODULES)}
    assert not actual - named, f"modules missing from README.md's layout: {sorted(actual - named)}"
    gone = sorted(p for p in named if not (ROOT / p).is_file())
    assert not gone, f"README.md's layout names modules that do not exist: {gone}"


def _anchors(page: Path) -> set[str]:
    """The section anchors of a Markdown page, as the docs site (pymdownx's slugify, the
    mkdocs.yml setting) and GitHub make them."""
    from pymdownx.slugs import slugify

    slug, anchors, fenced = slugify(case="lower"), set(), False
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"#{1,6} (.+)", line)):
            title = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", m.group(1))  # a link's text
            anchors.add(slug(re.sub(r"[`*]", "", title).strip(), "-"))
    return anchors


def test_readme_links_resolve():
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert any(link.startswith("docs/") for link in links), "README.md links nothing in docs/"
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue
        path, _, anchor = link.partition("#")
        target = ROOT / path
        assert target.exists(), f"README.md links {link}: no {path}"
        if anchor:
            assert anchor in _anchors(target), f"README.md links {link}: {path} has no such section"


def test_readme_stays_short():
    """The README orients; the measurements and their tests live in docs/."""
    text = (ROOT / "README.md").read_text()
    for line in text.splitlines():
        if line.startswith("|"):
            long = [c.strip() for c in line.strip("|").split("|") if len(c.strip()) > MAX_CELL]
            assert not long, f"README.md table cell over {MAX_CELL} characters: {long[0][:80]}..."
    assert not re.search(r"\bp [=<>] ?0?\.\d", text), "README.md quotes a p-value; link docs/results.md instead"
