"""Export a fitted tree learner as ``emu_controller``: a pip-installable, numpy-only package.

``export_controller(model, out_dir)`` writes::

    out_dir/
      pyproject.toml                      setuptools project "emu_controller" (numpy only)
      emu_controller/__init__.py          from cloning/deploy/runtime_template
      emu_controller/runtime.py           Controller, Decision, model-file checks
      emu_controller/model.json           the model file (see runtime.py's docstring)
      emu_controller/array_api.py  world_model.py  features.py  tree.py  stuck.py  sensors.py
                                          copies of cloning/core/* and emu_mjx/sensors.py
      dist/emu_controller-<v>-py3-none-any.whl   the same package as a wheel (installs
                                          with ``pip install --no-index --no-deps``, no
                                          build backend needed on the robot)
      export.json                         what was exported, from where (config beside
                                          the artefact)

The feature pipeline, tree evaluator, stuck rule and camera geometry are the very source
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
import sys
import tempfile
import zipfile

import numpy as np

from cloning.core import features as F
from cloning.core.stuck import StuckParams
from cloning.core.tree import Tree, tree_to_dict
from cloning.learn.learners import Model
from emu_mjx.files import atomic_write

__all__ = ["export_controller", "build_model_payload", "write_model_file", "COPIED_MODULES", "PACKAGE_VERSION",
           "SCHEMA", "SCHEMA_VERSION", "wheel_path"]

SCHEMA = "emu-controller-model"
SCHEMA_VERSION = 2  # 2: payload["leaf_estimate"] (J48's Laplace option); the runtime also reads 1
PACKAGE_VERSION = "1.0.0"
_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(os.path.dirname(_HERE))  # the repository root
TEMPLATE = os.path.join(_HERE, "runtime_template")
# package module name -> source file (relative to the repository root)
COPIED_MODULES = {
    "array_api": "cloning/core/array_api.py",
    "world_model": "cloning/core/world_model.py",
    "features": "cloning/core/features.py",
    "tree": "cloning/core/tree.py",
    "stuck": "cloning/core/stuck.py",
    "sensors": "emu_mjx/sensors.py",
}
_STDLIB_OK = {"__future__", "dataclasses", "typing", "json", "math", "functools", "hashlib", "os"}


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


def build_model_payload(model: Model | Tree, *, extractor: str = "planes_deviations",
                        feature_params: F.FeatureParams = F.FeatureParams(), sensor_params=None,
                        robot_params=None, stuck: StuckParams = StuckParams(), stuck_enabled: bool = True,
                        missing: str | None = None, provenance: dict | None = None,
                        leaf_estimate: str = "frequency") -> dict:
    """The model file's payload (JSON-able dict). ``model``: a tree :class:`Model` (j48, cart)
    or a bare :class:`Tree` (then give ``missing``, and ``leaf_estimate`` if its leaves hold
    Laplace pseudo-counts). For a J48 model the leaf estimate is read from its options."""
    from emu_mjx.robot import ACTION_NAMES, RobotParams
    from emu_mjx.sensors import SensorParams

    if isinstance(model, Model):
        if not model.exportable:
            raise ValueError(f"export: a {model.kind!r} model has no tree; only j48 and cart models export "
                             "to the onboard runtime")
        tree, missing, kind, options = model.tree, model.missing, model.kind, model.options
        leaf_estimate = "laplace" if options.get("laplace") else "frequency"
    elif isinstance(model, Tree):
        if missing not in ("fractional", "one_side"):
            raise ValueError("export: a bare Tree needs missing='fractional' or 'one_side'")
        tree, kind, options = model, "tree", {}
    else:
        raise TypeError(f"export: expected a cloning.learn.learners.Model or cloning.core.tree.Tree, got {type(model).__name__}")
    spec = F.extractor(extractor).spec(feature_params)
    if tree.n_features != len(spec):
        raise ValueError(f"export: the tree has {tree.n_features} features but the {extractor} spec has {len(spec)}")
    if tree.n_classes != len(ACTION_NAMES):
        raise ValueError(f"export: the tree has {tree.n_classes} classes, expected {len(ACTION_NAMES)} actions")
    tree = dataclasses.replace(tree, feature_names=spec.names, units=spec.units, class_names=ACTION_NAMES)
    sp = SensorParams() if sensor_params is None else sensor_params
    rp = RobotParams() if robot_params is None else robot_params
    return _jsonable({
        "extractor": extractor,
        "missing": missing,
        "leaf_estimate": leaf_estimate,
        "learner": {"kind": kind, "options": options},
        "n_classes": len(ACTION_NAMES),
        "class_names": list(ACTION_NAMES),
        "feature_spec": spec.to_dict(),
        "sensor_params": dataclasses.asdict(sp),
        "robot_params": rp.to_dict(),
        "tree": tree_to_dict(tree),
        "stuck": {"enabled": bool(stuck_enabled), **stuck.to_dict()},
        "provenance": provenance or {},
    })


def _canonical(obj) -> bytes:
    # the same definition as emu_controller/runtime.py's canonical_json (the self-check
    # in export_controller loads the file with the runtime's own code)
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def write_model_file(path: str, payload: dict) -> str:
    """Write the model file (schema, version, sha256 over the canonical document) atomically."""
    doc = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "payload": payload}
    doc["sha256"] = hashlib.sha256(_canonical(doc)).hexdigest()
    return atomic_write(path, json.dumps(doc, sort_keys=True, indent=None, separators=(",", ":"), allow_nan=False))


def _write_wheel(pkg_dir: str, dist_dir: str, version: str) -> str:
    """A pure-Python wheel of ``pkg_dir`` (the emu_controller folder), built by hand (PEP 427)."""
    name = "emu_controller"
    dist_info = f"{name}-{version}.dist-info"
    files = {}
    for fn in sorted(os.listdir(pkg_dir)):
        p = os.path.join(pkg_dir, fn)
        if os.path.isfile(p) and (fn.endswith(".py") or fn == "model.json"):
            with open(p, "rb") as f:
                files[f"{name}/{fn}"] = f.read()
    files[f"{dist_info}/METADATA"] = (f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
                                      "Summary: Onboard behavioural-cloning controller for the Emu robot\n"
                                      "Requires-Python: >=3.10\nRequires-Dist: numpy>=1.24\n").encode()
    files[f"{dist_info}/WHEEL"] = b"Wheel-Version: 1.0\nGenerator: emu-export\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
    files[f"{dist_info}/top_level.txt"] = f"{name}\n".encode()
    record = []
    for k, v in files.items():
        h = base64.urlsafe_b64encode(hashlib.sha256(v).digest()).rstrip(b"=").decode()
        record.append(f"{k},sha256={h},{len(v)}")
    record.append(f"{dist_info}/RECORD,,")
    files[f"{dist_info}/RECORD"] = ("\n".join(record) + "\n").encode()
    os.makedirs(dist_dir, exist_ok=True)
    out = os.path.join(dist_dir, f"{name}-{version}-py3-none-any.whl")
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


def _self_check(pkg_dir: str) -> None:
    """Import the written package from its folder and load its model file."""
    tag = "emu_controller_selfcheck_" + hashlib.sha1(pkg_dir.encode()).hexdigest()[:8]
    try:
        import_package(pkg_dir, tag).Controller.load(os.path.join(pkg_dir, "model.json"))
    finally:
        forget_package(tag)


def export_controller(model: Model | Tree, out_dir: str, *, extractor: str = "planes_deviations",
                      feature_params: F.FeatureParams = F.FeatureParams(), sensor_params=None, robot_params=None,
                      stuck: StuckParams = StuckParams(), stuck_enabled: bool = True, missing: str | None = None,
                      provenance: dict | None = None, overwrite: bool = False) -> str:
    """Write the ``emu_controller`` package for ``model`` into ``out_dir`` (see module doc).

    Returns ``out_dir``. Refuses a non-tree learner, a feature-count mismatch, or an
    existing ``out_dir`` unless ``overwrite``.
    """
    out_dir = os.path.abspath(os.fspath(out_dir))
    if os.path.exists(out_dir) and not overwrite:
        raise FileExistsError(f"export: {out_dir!r} exists (pass overwrite=True, or --overwrite to emu export, "
                              "to replace it)")
    payload = build_model_payload(model, extractor=extractor, feature_params=feature_params,
                                  sensor_params=sensor_params, robot_params=robot_params, stuck=stuck,
                                  stuck_enabled=stuck_enabled, missing=missing, provenance=provenance)
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".export-", dir=parent)
    os.chmod(tmp, 0o755)
    try:
        pkg = os.path.join(tmp, "emu_controller")
        os.makedirs(pkg)
        for fn in ("__init__.py", "runtime.py"):
            with open(os.path.join(TEMPLATE, "emu_controller", fn)) as f:
                src = f.read().replace("@VERSION@", PACKAGE_VERSION)
            with open(os.path.join(pkg, fn), "w") as f:
                f.write(src)
        sources = {}
        for mod, rel in COPIED_MODULES.items():
            with open(os.path.join(_ROOT, rel)) as f:
                src = f.read()
            _refuse_stack_imports(src, rel)
            _check_module_imports(src, rel)
            head = f"# Copied from {rel} by cloning.deploy.export. Do not edit.\n"
            with open(os.path.join(pkg, mod + ".py"), "w") as f:
                f.write(head + src)
            sources[mod] = {"from": rel, "sha256": hashlib.sha256(src.encode()).hexdigest()}
        with open(os.path.join(TEMPLATE, "pyproject.toml")) as f:
            pyproject = f.read().replace("@VERSION@", PACKAGE_VERSION)
        with open(os.path.join(tmp, "pyproject.toml"), "w") as f:
            f.write(pyproject)
        write_model_file(os.path.join(pkg, "model.json"), payload)
        _self_check(pkg)
        wheel = _write_wheel(pkg, os.path.join(tmp, "dist"), PACKAGE_VERSION)
        with open(os.path.join(pkg, "model.json"), "rb") as f:
            model_sha = hashlib.sha256(f.read()).hexdigest()
        info = {"package": "emu_controller", "version": PACKAGE_VERSION, "wheel": os.path.relpath(wheel, tmp),
                "model_file_sha256": model_sha, "extractor": extractor, "learner": payload["learner"],
                "stuck": payload["stuck"], "modules": sources, "provenance": payload["provenance"]}
        with open(os.path.join(tmp, "export.json"), "w") as f:
            json.dump(info, f, indent=1, sort_keys=True)
        if os.path.exists(out_dir):
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def wheel_path(out_dir: str) -> str:
    """The wheel inside an exported folder."""
    with open(os.path.join(out_dir, "export.json")) as f:
        return os.path.join(out_dir, json.load(f)["wheel"])
