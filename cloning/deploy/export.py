"""Export a fitted learner (a tree, or the MLP) as ``emu_controller``: a pip-installable,
numpy-only package.

``export_controller(model, out_dir)`` writes::

    out_dir/
      pyproject.toml                      setuptools project <name> <version> (numpy only)
      README.md                           identity, provenance and install line (the wheel's
                                          long description)
      emu_controller/__init__.py          from cloning/deploy/runtime_template (``__version__``)
      emu_controller/runtime.py           Controller, Decision, model-file checks
      emu_controller/model.json           the model file (see runtime.py's docstring)
      emu_controller/array_api.py  world_model.py  features.py  tree.py  policy_net.py  stuck.py
                       sensors.py         copies of cloning/core/* and emu_mjx/sensors.py
      dist/<name>-<version>-py3-none-any.whl   the same package as a wheel (installs
                                          with ``pip install --no-index --no-deps``, no
                                          build backend needed on the robot)
      export.json                         what was exported, from where (config beside
                                          the artefact)

Identity. Each package is a distribution of its own: by default the name ``emu_controller``
at version ``1.0.0+m<model>.c<code>``, a PEP 440 local version whose labels are the first
12 hex digits of the model file's sha256 and the first 8 of the shipped code's (the .py
files, ``__init__.py`` before its version is filled in); or the ``name`` / ``version`` given
(``emu export --name/--version``). The import package is always ``emu_controller``. A second
model installed where one is installed is the same distribution at another version, so pip
uninstalls the old one and installs the new one (never "Requirement already satisfied");
the same model and code give the same version, so re-exporting them changes nothing
installed. A name of one's own is another distribution over the same ``emu_controller``
files: uninstall the other one first. A version given twice for two models is the
user's to avoid (pip would keep the first; ``--force-reinstall`` replaces it).

Provenance. The model file's ``provenance`` holds what the caller gives and, with
``dataset``, the dataset file's sha256. The emu version and the git commit of the source
tree (None outside a checkout) go into export.json, README.md and the wheel's METADATA,
not into the model file: the model file, and so its hash, depends on the model alone.

Model kinds. A tree learner's model (j48, cart; or a bare `Tree`) is written as the payload's
``tree`` (schema version 2, byte for byte the files of before the network kind); the MLP
(`cloning.learn.neural.MLPPolicy`) as its ``mlp``, `cloning.core.policy_net.net_to_dict`
(schema version 3): hidden sizes, mean and scale, each layer's W and b as base64 of
little-endian float32, so the package's P(a|s) is the learner's bit for bit.

The feature pipeline, tree evaluator, network forward pass, stuck rule and camera geometry are the very source
files of the training stack (`cloning/core/`, and `emu_mjx/sensors.py` for the camera),
copied byte for byte at export time: they import each other relatively. Each copied
module is checked to import nothing at module level beyond the standard library, numpy
and its siblings, and nothing of the training stack anywhere. Before returning, the written
package is imported from ``out_dir`` and loads its own model file (self-check).

Everything is written into a temporary folder beside ``out_dir`` and renamed into place.
"""

from __future__ import annotations

import ast
import base64
import dataclasses
import hashlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile

import numpy as np

from cloning.core import features as F
from cloning.core.policy_net import check_net, net_to_dict
from cloning.core.stuck import StuckParams
from cloning.core.tree import Tree, tree_to_dict
from cloning.deploy.contract import model_card, package_readme
from cloning.learn.learners import Model, exportable_learners
from cloning.learn.neural import MLPPolicy
from emu_mjx.files import FileError, atomic_write, atomic_write_json, read_json

__all__ = ["export_controller", "build_model_payload", "write_model_file", "COPIED_MODULES", "DISTRIBUTION", "PACKAGE_NAME",
           "PACKAGE_VERSION", "SCHEMA", "SCHEMA_VERSION", "EXPORTED_ENTRIES", "check_name", "check_replaceable",
           "check_version", "describe_package", "emu_version", "git_commit", "MODEL_CARD", "share_wheels",
           "shipped_code_sha", "verify_package_code", "wheel_path", "write_model_card"]

SCHEMA = "emu-controller-model"
DISTRIBUTION = "emu-stepfield"  # this project's distribution on PyPI (pyproject.toml; "emu" there is another's)
SCHEMA_VERSION = 3  # the newest: 2 added payload["leaf_estimate"] (J48's Laplace option), 3 the "mlp" kind
# the version each model kind is written with: a tree's stays 2, so its file and hash are as before
KIND_VERSIONS = {"tree": 2, "mlp": 3}
PACKAGE_NAME = "emu_controller"  # the import package, always; the default distribution name
MODEL_CARD = "MODEL.md"  # the model card, inside the import package (so the wheel ships it)
PACKAGE_VERSION = "1.0.0"  # the public part of the default version (its local part names model and code)
# PEP 508 distribution names; PEP 440 versions in canonical form (public part of Appendix B,
# local labels lower case, numeric ones without leading zeros), as pip and wheel names write them
_NAME_RE = re.compile(r"^([A-Z0-9]|[A-Z0-9][A-Z0-9._-]*[A-Z0-9])$", re.IGNORECASE)
_LOCAL_LABEL = r"([a-z0-9]*[a-z][a-z0-9]*|0|[1-9][0-9]*)"
_VERSION_RE = re.compile(r"^([1-9][0-9]*!)?(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*((a|b|rc)(0|[1-9][0-9]*))?"
                         r"(\.post(0|[1-9][0-9]*))?(\.dev(0|[1-9][0-9]*))?"
                         rf"(\+{_LOCAL_LABEL}(\.{_LOCAL_LABEL})*)?$")
_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(os.path.dirname(_HERE))  # the repository root
TEMPLATE = os.path.join(_HERE, "runtime_template")
# package module name -> source file (relative to the repository root)
COPIED_MODULES = {
    "array_api": "cloning/core/array_api.py",
    "world_model": "cloning/core/world_model.py",
    "features": "cloning/core/features.py",
    "tree": "cloning/core/tree.py",
    "policy_net": "cloning/core/policy_net.py",
    "stuck": "cloning/core/stuck.py",
    "sensors": "emu_mjx/sensors.py",
}
_STDLIB_OK = {"__future__", "dataclasses", "typing", "json", "math", "functools", "hashlib", "os", "base64",
              "binascii"}


def _refuse_stack_imports(src: str, name: str) -> None:
    """The shipped modules import their siblings relatively (``from . import world_model``),
    so they are copied byte for byte; an absolute import of the training stack, at module
    level or inside a function, would fail on the robot and is refused here."""
    hit = re.search(r"^\s*(from|import) (cloning|emu_mjx|search)\b.*$", src, flags=re.M)
    if hit:
        raise ValueError(f"export: {name} imports the training stack ({hit.group(0).strip()!r}); the shipped "
                         "modules may import only the standard library, numpy and each other (relatively)")


def _check_module_imports(src: str, name: str) -> None:
    """Module-level imports must be stdlib (a small allow-list), numpy or relative."""
    for node in ast.parse(src).body:
        if isinstance(node, ast.Import):
            roots = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            roots = [] if node.level else [(node.module or "").split(".")[0]]
        else:
            continue
        for r in roots:
            if r != "numpy" and r not in _STDLIB_OK:
                raise ValueError(f"export: {name} imports {r!r} at module level; the runtime may only "
                                 "depend on numpy")


def _jsonable(o):
    if dataclasses.is_dataclass(o):
        return _jsonable(dataclasses.asdict(o))
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o


def _model_fields(model, spec, missing: str | None, leaf_estimate: str) -> tuple[dict, dict]:
    """(the payload's fields of the model's kind, its "learner" entry) of ``model`` for the
    feature spec ``spec``: a tree's "tree", "missing" and "leaf_estimate", or the network's
    "mlp" (`build_model_payload`)."""
    from emu_mjx.robot import ACTION_NAMES

    if isinstance(model, MLPPolicy):
        try:
            net = check_net(model.net, len(spec), len(ACTION_NAMES), "the MLP")
        except ValueError as e:
            raise ValueError(f"export: {e} (the {spec.extractor} spec has {len(spec)} features and the robot "
                             f"{len(ACTION_NAMES)} actions)") from None
        return {"mlp": net_to_dict(net)}, {"kind": model.kind, "options": model.options}
    if not isinstance(model, Tree) and getattr(model, "exportable", None) is False:  # any registered learner's
        raise ValueError(f"export: a {getattr(model, 'kind', type(model).__name__)!r} model has no tree or network; "
                         f"only {', '.join(exportable_learners())} models export to the onboard runtime")
    if isinstance(model, Model):
        tree, missing, kind, options = model.tree, model.missing, model.kind, model.options
        leaf_estimate = "laplace" if options.get("laplace") else "frequency"
    elif isinstance(model, Tree):
        if missing not in ("fractional", "one_side"):
            raise ValueError("export: a bare Tree needs missing='fractional' or 'one_side'")
        tree, kind, options = model, "tree", {}
    else:
        raise TypeError("export: expected a cloning.learn.learners.Model, cloning.learn.neural.MLPPolicy or "
                        f"cloning.core.tree.Tree, got {type(model).__name__}")
    if tree.n_features != len(spec):
        raise ValueError(f"export: the tree has {tree.n_features} features but the {spec.extractor} spec has "
                         f"{len(spec)}")
    if tree.n_classes != len(ACTION_NAMES):
        raise ValueError(f"export: the tree has {tree.n_classes} classes, expected {len(ACTION_NAMES)} actions")
    tree = dataclasses.replace(tree, feature_names=spec.names, units=spec.units, class_names=ACTION_NAMES)
    return ({"missing": missing, "leaf_estimate": leaf_estimate, "tree": tree_to_dict(tree)},
            {"kind": kind, "options": options})


def build_model_payload(model: Model | Tree | MLPPolicy, *, extractor: str = "planes_deviations",
                        feature_params: F.FeatureParams = F.FeatureParams(), sensor_params=None,
                        robot_params=None, stuck: StuckParams = StuckParams(), stuck_enabled: bool = True,
                        missing: str | None = None, provenance: dict | None = None,
                        leaf_estimate: str = "frequency") -> dict:
    """The model file's payload (JSON-able dict). ``model``: a model of an exportable
    learner (``LearnerSpec.exportable``: j48, cart, mlp; any other learner's model is
    refused, naming the exportable ones), or a bare :class:`Tree` (then give ``missing``,
    and ``leaf_estimate`` if its leaves hold Laplace pseudo-counts). For a J48 model the leaf
    estimate is read from its options; an MLP's payload holds its network (``"mlp"``) instead
    of a tree, missing mode and leaf estimate (`cloning.core.policy_net`)."""
    from emu_mjx.robot import ACTION_NAMES, RobotParams
    from emu_mjx.sensors import SensorParams

    spec = F.extractor(extractor).spec(feature_params)
    fields, learner = _model_fields(model, spec, missing, leaf_estimate)
    sp = SensorParams() if sensor_params is None else sensor_params
    rp = RobotParams() if robot_params is None else robot_params
    return _jsonable({
        "extractor": extractor,
        **fields,
        "learner": learner,
        "n_classes": len(ACTION_NAMES),
        "class_names": list(ACTION_NAMES),
        "feature_spec": spec.to_dict(),
        "sensor_params": dataclasses.asdict(sp),
        "robot_params": rp.to_dict(),
        "stuck": {"enabled": bool(stuck_enabled), **stuck.to_dict()},
        "provenance": provenance or {},
    })


def _canonical(obj) -> bytes:
    # the same definition as emu_controller/runtime.py's canonical_json (the self-check
    # in export_controller loads the file with the runtime's own code)
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def write_model_file(path: str, payload: dict) -> str:
    """Write the model file (schema, version, sha256 over the canonical document) atomically;
    its version the model kind's (`KIND_VERSIONS`: a tree 2, a network 3)."""
    doc = {"schema": SCHEMA, "schema_version": KIND_VERSIONS["mlp" if "mlp" in payload else "tree"],
           "payload": payload}
    doc["sha256"] = hashlib.sha256(_canonical(doc)).hexdigest()
    return atomic_write(path, json.dumps(doc, sort_keys=True, indent=None, separators=(",", ":"), allow_nan=False))


def check_name(name: str) -> str:
    """``name`` if it is a distribution name (PEP 508: letters, digits, ``.``, ``_``, ``-``,
    starting and ending with a letter or digit; pip compares names PEP 503-normalised)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"export: --name {name!r} is not a distribution name (letters, digits, '.', '_', '-', "
                         "starting and ending with a letter or digit)")
    return name


def check_version(version: str) -> str:
    """``version`` if it is a PEP 440 version in canonical form (as pip writes it back)."""
    if not isinstance(version, str) or not _VERSION_RE.match(version):
        raise ValueError(f"export: --version {version!r} is not a PEP 440 version in canonical form "
                         "(e.g. 1.2.0, 2.0rc1, 1.0.0.post1, 1.0.0+robot.a)")
    return version


def _dist_info_stem(name: str, version: str) -> str:
    """``<name>-<version>`` as wheel and .dist-info names spell it: the name's runs of -_.
    as one _, lower case; the version canonical (it has no -)."""
    return f"{re.sub(r'[-_.]+', '_', name).lower()}-{version}"


def emu_version() -> str | None:
    """The emu-stepfield distribution's version (`DISTRIBUTION`): its installed metadata,
    else the source tree's pyproject.toml (what `emu --version` prints); None where neither
    can be read. (An installed distribution called "emu" is someone else's, never read.)"""
    from importlib import metadata

    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        pass
    try:
        with open(os.path.join(_ROOT, "pyproject.toml"), "rb") as f:
            return str(tomllib.load(f)["project"]["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return None


def git_commit(root: str = _ROOT) -> str | None:
    """HEAD of the git checkout whose top folder is ``root`` (the source tree the shipped
    modules are copied from); None where git is missing, ``root`` is not the top of a
    checkout (an installed emu), or the command fails. Uncommitted edits are not marked:
    export.json's module sha256s say what was shipped."""
    try:
        r = subprocess.run(["git", "-C", root, "rev-parse", "--show-toplevel", "HEAD"], capture_output=True,
                           text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    lines = r.stdout.splitlines()
    if r.returncode != 0 or len(lines) != 2 or os.path.realpath(lines[0]) != os.path.realpath(root):
        return None
    return lines[1] if re.fullmatch(r"[0-9a-f]{40,64}", lines[1]) else None


def _write_wheel(pkg_dir: str, dist_dir: str, name: str, version: str, readme: str) -> str:
    """A pure-Python wheel of ``pkg_dir`` (the emu_controller folder) as the distribution
    ``name`` ``version``, built by hand (PEP 427: METADATA, WHEEL, RECORD with sha256s)."""
    dist_info = f"{_dist_info_stem(name, version)}.dist-info"
    files = {}
    for fn in sorted(os.listdir(pkg_dir)):
        p = os.path.join(pkg_dir, fn)
        if os.path.isfile(p) and (fn.endswith(".py") or fn in ("model.json", MODEL_CARD)):
            with open(p, "rb") as f:
                files[f"{PACKAGE_NAME}/{fn}"] = f.read()
    files[f"{dist_info}/METADATA"] = (f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
                                      "Summary: Onboard behavioural-cloning controller for the Emu robot\n"
                                      "Requires-Python: >=3.10\nRequires-Dist: numpy>=1.24\n"
                                      f"Description-Content-Type: text/markdown\n\n{readme}").encode()
    files[f"{dist_info}/WHEEL"] = b"Wheel-Version: 1.0\nGenerator: emu-export\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
    files[f"{dist_info}/top_level.txt"] = f"{PACKAGE_NAME}\n".encode()
    record = []
    for k, v in files.items():
        h = base64.urlsafe_b64encode(hashlib.sha256(v).digest()).rstrip(b"=").decode()
        record.append(f"{k},sha256={h},{len(v)}")
    record.append(f"{dist_info}/RECORD,,")
    files[f"{dist_info}/RECORD"] = ("\n".join(record) + "\n").encode()
    os.makedirs(dist_dir, exist_ok=True)
    out = os.path.join(dist_dir, f"{_dist_info_stem(name, version)}-py3-none-any.whl")
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in files.items():
            zi = zipfile.ZipInfo(k, date_time=(2020, 1, 1, 0, 0, 0))  # reproducible
            zi.compress_type = zipfile.ZIP_DEFLATED
            zi.external_attr = 0o644 << 16
            z.writestr(zi, v)
    return out


def import_package(pkg_dir: str, name: str):
    """Import the ``emu_controller`` folder ``pkg_dir`` as the package ``name`` (its own
    modules, not those of any other emu_controller in the process); returns the package.
    On an import error nothing of it stays in ``sys.modules``."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(pkg_dir, "__init__.py"),
                                                  submodule_search_locations=[pkg_dir])
    sys.modules[name] = module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except BaseException:
        forget_package(name)
        raise
    return module


def forget_package(name: str) -> None:
    """Remove the package ``name`` and its modules from ``sys.modules``."""
    for k in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
        del sys.modules[k]


def _self_check(pkg_dir: str, info: dict, payload: dict) -> str:
    """Import the written package from its folder, check its ``__version__``, load its model
    file; returns its README (`contract.package_readme`, from the package's own code)."""
    tag = "emu_controller_selfcheck_" + hashlib.sha1(pkg_dir.encode()).hexdigest()[:8]
    try:
        module = import_package(pkg_dir, tag)
        if module.__version__ != info["version"]:
            raise RuntimeError(f"export: the written package says version {module.__version__!r}, "
                               f"not {info['version']!r}")
        module.Controller.load(os.path.join(pkg_dir, "model.json"))
        return package_readme(info, payload, module)
    finally:
        forget_package(tag)


def _write_code(pkg: str) -> dict:
    """runtime.py and the copied modules into ``pkg``; returns module -> {from, sha256} of
    every shipped .py file (``__init__`` as its template, before the version is filled in)."""
    sources = {}
    for fn in ("__init__.py", "runtime.py"):  # __init__.py is written, with its version, by _write_identity
        rel = os.path.relpath(os.path.join(TEMPLATE, "emu_controller", fn), _ROOT)
        with open(os.path.join(TEMPLATE, "emu_controller", fn)) as f:
            src = f.read()
        sources[fn[:-3]] = {"from": rel, "sha256": hashlib.sha256(src.encode()).hexdigest()}
        if fn == "runtime.py":
            atomic_write(os.path.join(pkg, fn), src)
    for mod, rel in COPIED_MODULES.items():
        with open(os.path.join(_ROOT, rel)) as f:
            src = f.read()
        _refuse_stack_imports(src, rel)
        _check_module_imports(src, rel)
        head = f"# Copied from {rel} by cloning.deploy.export. Do not edit.\n"
        atomic_write(os.path.join(pkg, mod + ".py"), head + src)
        sources[mod] = {"from": rel, "sha256": hashlib.sha256((head + src).encode()).hexdigest()}
    return sources


def shipped_code_sha(sources: dict) -> str:
    """sha256 over the shipped modules' names and sha256s (sorted)."""
    return hashlib.sha256("".join(f"{m}\0{v['sha256']}\n" for m, v in sorted(sources.items())).encode()).hexdigest()


def verify_package_code(package_dir: str) -> bool:
    """Check the .py files of the exported package in ``package_dir`` against its
    export.json (each module's sha256 and ``code_sha256``) before anything runs them.

    Returns True when they are the code the export shipped, False when the folder has no
    export.json to check against (a package assembled by hand: the caller says it runs
    unverified code). Raises ValueError naming the first file that differs, is missing or
    was added, or an export.json that does not read."""
    pkg = os.path.join(package_dir, PACKAGE_NAME)
    path = os.path.join(package_dir, "export.json")
    if not os.path.isfile(path):
        return False
    try:
        info = read_json(path, dict, ("modules", "version", "code_sha256"))
        modules, version, want = info["modules"], info["version"], info["code_sha256"]
        if not (isinstance(modules, dict) and all(isinstance(v, dict) and "sha256" in v for v in modules.values())):
            raise ValueError("modules: expected an object of {sha256} per module")
    except FileError as e:
        raise FileError(path, f"not an export record ({e.problem})") from None
    except (ValueError, TypeError) as e:
        raise FileError(path, f"not an export record ({type(e).__name__}: {str(e)[:120]})") from None
    present = {fn[:-3] for fn in os.listdir(pkg) if fn.endswith(".py")}
    for extra in sorted(present - set(modules)):
        raise ValueError(f"{os.path.join(pkg, extra + '.py')}: a module the export did not ship")
    shipped = {}
    for mod in sorted(modules):
        file = os.path.join(pkg, f"{mod}.py")
        if not os.path.isfile(file):
            raise ValueError(f"{file}: missing (export.json lists it)")
        with open(file) as f:
            src = f.read()
        if mod == "__init__":  # recorded as its template, before its version was filled in
            src = src.replace(f'__version__ = "{version}"', '__version__ = "@VERSION@"', 1)
        shipped[mod] = {"sha256": hashlib.sha256(src.encode()).hexdigest()}
        if shipped[mod]["sha256"] != modules[mod]["sha256"]:
            raise ValueError(f"{file}: differs from the code this package was exported with (its sha256); "
                             "export it again")
    if shipped_code_sha(shipped) != want:
        raise ValueError(f"{path}: code_sha256 does not match the modules it lists")
    return True


def _write_identity(tmp: str, info: dict, payload: dict) -> None:
    """__init__.py (its ``__version__``), then, after the self-check, pyproject.toml,
    README.md, emu_controller/MODEL.md and the wheel (``info["wheel"]``) of the identity in
    ``info`` (name, version) into the folder ``tmp``."""
    with open(os.path.join(TEMPLATE, "emu_controller", "__init__.py")) as f:
        atomic_write(os.path.join(tmp, PACKAGE_NAME, "__init__.py"), f.read().replace("@VERSION@", info["version"]))
    readme = _self_check(os.path.join(tmp, PACKAGE_NAME), info, payload)
    with open(os.path.join(TEMPLATE, "pyproject.toml")) as f:
        pyproject = f.read().replace("@NAME@", info["name"]).replace("@VERSION@", info["version"])
    atomic_write(os.path.join(tmp, "pyproject.toml"), pyproject)
    atomic_write(os.path.join(tmp, "README.md"), readme)
    _write_card_and_wheel(tmp, info, payload, readme)


def _write_card_and_wheel(folder: str, info: dict, payload: dict, readme: str) -> None:
    """emu_controller/MODEL.md (`contract.model_card` of ``info``) and the wheel of ``folder``."""
    atomic_write(os.path.join(folder, PACKAGE_NAME, MODEL_CARD), model_card(info, payload))
    _write_wheel(os.path.join(folder, PACKAGE_NAME), os.path.join(folder, "dist"), info["name"], info["version"], readme)


def export_controller(model: Model | Tree, out_dir: str, *, extractor: str = "planes_deviations",
                      feature_params: F.FeatureParams = F.FeatureParams(), sensor_params=None, robot_params=None,
                      stuck: StuckParams = StuckParams(), stuck_enabled: bool = True, missing: str | None = None,
                      provenance: dict | None = None, overwrite: bool = False, name: str = PACKAGE_NAME,
                      version: str | None = None, dataset: str | None = None) -> str:
    """Write the package for ``model`` into ``out_dir`` (see module doc).

    name, version: the distribution's identity (default: ``emu_controller`` at
    ``1.0.0+m<model sha256[:12]>.c<code sha256[:8]>``). dataset: the dataset file the model
    was trained on; its sha256 (and path, unless given) go into the model's provenance. A
    ``provenance["dataset_sha256"]`` given instead is recorded as the dataset hash.

    Returns ``out_dir``. Refuses a bad name or version, a non-tree learner, a feature-count
    mismatch, or an existing ``out_dir`` unless ``overwrite``.
    """
    check_name(name)
    if version is not None:
        check_version(version)
    out_dir = os.path.abspath(os.fspath(out_dir))
    if os.path.lexists(out_dir) and not overwrite:
        raise FileExistsError(f"export: {out_dir!r} exists (pass overwrite=True, or --overwrite to emu export, "
                              "to replace it)")
    if os.path.lexists(out_dir):
        check_replaceable(out_dir)
    provenance = dict(provenance or {})
    if dataset is not None:
        with open(dataset, "rb") as f:
            provenance["dataset_sha256"] = hashlib.file_digest(f, "sha256").hexdigest()
        provenance.setdefault("dataset", os.path.abspath(dataset))
    payload = build_model_payload(model, extractor=extractor, feature_params=feature_params,
                                  sensor_params=sensor_params, robot_params=robot_params, stuck=stuck,
                                  stuck_enabled=stuck_enabled, missing=missing, provenance=provenance)
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".export-", dir=parent)
    os.chmod(tmp, 0o755)
    try:
        pkg = os.path.join(tmp, PACKAGE_NAME)
        os.makedirs(pkg)
        write_model_file(os.path.join(pkg, "model.json"), payload)
        sources = _write_code(pkg)
        with open(os.path.join(pkg, "model.json"), "rb") as f:
            model_sha = hashlib.file_digest(f, "sha256").hexdigest()
        code_sha = shipped_code_sha(sources)
        version = version or f"{PACKAGE_VERSION}+m{model_sha[:12]}.c{code_sha[:8]}"
        info = {"package": PACKAGE_NAME, "name": name, "version": version,
                "wheel": os.path.join("dist", f"{_dist_info_stem(name, version)}-py3-none-any.whl"),
                "model_file_sha256": model_sha, "code_sha256": code_sha,
                "dataset_sha256": payload["provenance"].get("dataset_sha256"), "emu_version": emu_version(),
                "git_commit": git_commit(), "extractor": extractor, "learner": payload["learner"],
                "stuck": payload["stuck"], "modules": sources, "provenance": payload["provenance"]}
        _write_identity(tmp, info, payload)
        atomic_write_json(os.path.join(tmp, "export.json"), info, indent=1, sort_keys=True)
        if os.path.exists(out_dir):
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


# What an export writes at the top of its folder: an existing folder is replaced only when
# it holds these names and nothing else, and its export.json names this tool's package
EXPORTED_ENTRIES = frozenset({PACKAGE_NAME, "dist", "export.json", "pyproject.toml", "README.md"})


def check_replaceable(out_dir: str) -> None:
    """Refuse (FileExistsError, one line) to replace ``out_dir`` unless it is a package folder
    this exporter wrote: a real directory (no symlink) whose entries are among
    :data:`EXPORTED_ENTRIES` and whose export.json records ``"package": "emu_controller"``
    with a model sha256. Anything else (a user's folder, a half-finished copy with files of
    its own) is left untouched."""
    def refuse(why: str):
        raise FileExistsError(f"export: refusing to replace {out_dir!r}: {why}; only a folder emu export wrote "
                              "is replaced (choose another --out, or remove it yourself)")

    if os.path.islink(out_dir) or not os.path.isdir(out_dir):
        refuse("it is not a directory" if not os.path.islink(out_dir) else "it is a symbolic link")
    foreign = sorted(set(os.listdir(out_dir)) - EXPORTED_ENTRIES)
    if foreign:
        refuse(f"it holds {', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}, which no export writes")
    try:
        info = read_json(os.path.join(out_dir, "export.json"), dict)
    except FileError:
        refuse("it has no readable export.json")
    if not (isinstance(info, dict) and info.get("package") == PACKAGE_NAME and "model_file_sha256" in info):
        refuse("its export.json is not one emu export wrote")


def wheel_path(out_dir: str) -> str:
    """The wheel of an exported folder: inside it, or another folder's of the same model
    (`share_wheels`)."""
    path = os.path.join(out_dir, "export.json")
    wheel = read_json(path, dict, ("wheel",))["wheel"]
    if not isinstance(wheel, str):
        raise FileError(path, f"expected \"wheel\" to be a path, got {type(wheel).__name__}")
    return os.path.normpath(os.path.join(out_dir, wheel))


def _read_export(package_dir: str) -> tuple[dict, dict]:
    """(export.json, the model file's payload) of an exported folder."""
    info = read_json(os.path.join(package_dir, "export.json"), dict)
    return info, read_json(os.path.join(package_dir, PACKAGE_NAME, "model.json"), dict, ("payload",))["payload"]


def write_model_card(package_dir: str, evaluation: list[dict] | None) -> str:
    """Record ``evaluation`` (entries with controller, rule, n, successes, ci_low, ci_high,
    terrains, report; None or []: not evaluated) in the exported folder ``package_dir``'s
    export.json, write its emu_controller/MODEL.md again and rebuild its wheel in its dist/
    (same name and version: the model and code are unchanged; a folder that shared another's
    wheel has its own again). Returns the card's path."""
    info, payload = _read_export(package_dir)
    if evaluation:
        info["evaluation"] = [dict(e) for e in evaluation]
    else:
        info.pop("evaluation", None)
    with open(os.path.join(package_dir, "README.md")) as f:
        readme = f.read()
    if info.pop("wheel_shared_with", None):  # its own wheel again (`share_wheels` may share it anew)
        own = os.path.join("dist", os.path.basename(info["wheel"]))
        readme, info["wheel"] = readme.replace(info["wheel"], own), own
        atomic_write(os.path.join(package_dir, "README.md"), readme)
    _write_card_and_wheel(package_dir, info, payload, readme)
    atomic_write_json(os.path.join(package_dir, "export.json"), info, indent=1, sort_keys=True)
    return os.path.join(package_dir, PACKAGE_NAME, MODEL_CARD)


def share_wheels(package_dirs: list[str]) -> dict[str, str]:
    """One wheel per distinct model among the exported folders ``package_dirs``: folders
    whose distribution name, version and model file are the same keep the wheel of the
    first of them (in the order given); the others' dist/ is removed and their export.json
    ``wheel`` (and README.md's install line) points at it, relative, so `wheel_path` finds
    it, with ``wheel_shared_with`` naming that folder. Returns folder -> the path of its wheel."""
    first: dict = {}
    out = {}
    for d in package_dirs:
        d = os.path.abspath(d)
        info, _ = _read_export(d)
        key = (info["name"], info["version"], info["model_file_sha256"])
        owner = first.setdefault(key, d)
        if owner != d:
            wheel = os.path.join(owner, "dist", os.path.basename(info["wheel"]))
            if not os.path.isfile(wheel):
                raise FileNotFoundError(f"share_wheels: {owner!r} has no wheel {os.path.basename(wheel)!r}")
            own, info["wheel"] = info["wheel"], os.path.relpath(wheel, d)
            info["wheel_shared_with"] = os.path.basename(owner)
            with open(os.path.join(d, "README.md")) as f:  # its install line names the wheel it has now
                atomic_write(os.path.join(d, "README.md"), f.read().replace(own, info["wheel"]))
            atomic_write_json(os.path.join(d, "export.json"), info, indent=1, sort_keys=True)
            shutil.rmtree(os.path.join(d, "dist"), ignore_errors=True)
        out[d] = wheel_path(d)
    return out


def describe_package(package_dir: str) -> dict:
    """What an exported folder is, for listings: folder (its name), name, version, extractor,
    learner, stuck (on/off), pf, model_sha256, examples, provenance, wheel (its path),
    shared_with (the folder whose wheel it uses, or None)."""
    info, payload = _read_export(package_dir)
    return {"folder": os.path.basename(os.path.abspath(package_dir)), "name": info["name"], "version": info["version"],
            "extractor": info["extractor"], "learner": info["learner"]["kind"], "stuck": bool(info["stuck"]["enabled"]),
            "pf": float(info["stuck"]["pf"]), "model_sha256": info["model_file_sha256"],
            "examples": payload["provenance"].get("examples"), "provenance": payload["provenance"],
            "wheel": wheel_path(package_dir),
            "shared_with": info.get("wheel_shared_with")}
