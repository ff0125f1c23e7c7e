"""Exported controller package: installed into a FRESH virtual environment (no jax, sklearn,
mujoco) it returns the learner's actions (NaN features included; trees and the MLP) and the
JAX pipeline's features; corrupt / truncated / mismatched model files and bad frames get clear errors."""

import glob
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from cloning.core import features as F
from cloning.core import world_model as W
from cloning.core.stuck import StuckParams, stuck_act, stuck_init
from cloning.deploy.export import COPIED_MODULES, export_controller, wheel_path
from cloning.learn.learners import fit_learner
from cloning.learn.neural import MLPConfig, fit_mlp
from emu_mjx import sensors as S

FP = F.FeatureParams()
SPEC = F.planes_deviations_spec(FP)
CAM = W.Camera(*S.camera_arrays(S.SensorParams()))
GOAL = np.array([-0.5, 0.5, 0.0], np.float32)
REPO = str(Path(__file__).resolve().parents[3])


def labelled(n, seed, nan_frac):
    """Synthetic examples in the Planes-and-Deviations layout: the class depends on a few
    features, and a fraction of all values is unknown."""
    g = np.random.default_rng(seed)
    X = g.normal(0, 0.05, size=(n, len(SPEC))).astype(np.float32)
    y = np.where(X[:, 0] > 0.02, 1, np.where(X[:, 6] > 0, 0, np.where(X[:, -1] > 0.03, 2, 4)))
    X[g.random(X.shape) < nan_frac] = np.nan
    return X, y


def make_frames(n=5, seed=0):
    """A short drive over random 10 cm blocks (noisy numpy sensors): Frame fields stacked."""
    g = np.random.default_rng(seed)
    blocks = (g.integers(0, 3, (12, 20)) * 0.04).astype(np.float32)
    h = np.repeat(np.repeat(blocks, 20, 0), 20, 1)
    frames = []
    for k in range(n):
        yaw = 0.05 * k
        R = S.rpy_to_matrix(0.0, 0.0, yaw)
        frames.append(S.sense_numpy(g, h, 0.005, np.array([-0.5, -0.6]), np.array([0.08 * k, 0.01 * k, 0.14]),
                                    R, GOAL))
    return {name: np.stack([getattr(f, name) for f in frames]) for name in ("range", "attitude", "pose", "goal")}


@pytest.fixture(scope="module")
def models():
    X, y = labelled(1500, 0, 0.15)
    return {"j48": fit_learner("j48", X, y), "cart": fit_learner("cart", X, y, seed=1)}


@pytest.fixture(scope="module")
def exported(models, tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    out = {}
    for kind, m in models.items():
        out[kind] = export_controller(m, str(root / kind), provenance={"test": kind})
    return out


def _numpy_wheels():
    """A numpy wheel for the fresh venv: a local cache, else `pip download` from PyPI."""
    cache = os.environ.get("EMU_WHEEL_CACHE", os.path.join(tempfile.gettempdir(), "emu-wheel-cache"))
    os.makedirs(cache, exist_ok=True)
    if not glob.glob(os.path.join(cache, f"numpy-{np.__version__}-*.whl")):
        r = subprocess.run([sys.executable, "-m", "pip", "download", f"numpy=={np.__version__}", "--no-deps",
                            "--only-binary", ":all:", "-d", cache, "-q"], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"no numpy wheel in {cache} and pip download failed: {r.stderr[-300:]}")
    return cache


@pytest.fixture(scope="session")
def fresh_venv(tmp_path_factory):
    """A new virtual environment (no system site-packages) with numpy from a wheel only."""
    d = str(tmp_path_factory.mktemp("venv") / "env")
    subprocess.run([sys.executable, "-m", "venv", d], check=True)
    py = os.path.join(d, "bin", "python")
    subprocess.run([py, "-m", "pip", "install", "-q", "--no-index", "--find-links", _numpy_wheels(),
                    f"numpy=={np.__version__}"], check=True)
    return py


def run_in(py, code, cwd):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return subprocess.run([py, "-c", code], cwd=cwd, capture_output=True, text=True, env=env)


VENV_SCRIPT = r"""
import json, sys
import numpy as np
import emu_controller as ec
from emu_controller import Controller
d = np.load("inputs.npz")
out = {}
for kind, path in json.loads(open("models.json").read()).items():
    ctl = Controller.load(path)
    p = ctl.proba(d["X"])
    out[kind + "_proba"] = p
    out[kind + "_actions"] = np.array([ctl.decide(x).action for x in d["X"]])
ctl = Controller.load()  # the packaged model (j48)
feats, acts, probas, pens = [], [], [], []
for k in range(len(d["range"])):
    dec = ctl.act({"range": d["range"][k], "attitude": d["attitude"][k], "pose": d["pose"][k], "goal": d["goal"][k]})
    feats.append(dec.features); acts.append(dec.action); probas.append(dec.proba); pens.append(dec.penalty)
    assert dec.rules_fired and dec.rules_fired[0]["conditions"] is not None
out["frame_features"] = np.stack(feats); out["frame_actions"] = np.array(acts)
out["frame_proba"] = np.stack(probas); out["frame_penalty"] = np.stack(pens)
ctl.reset()
stuck = [ctl.decide(d["X"][0], pose=np.zeros(3, np.float32), explain=False).action for _ in range(12)]
out["stuck_actions"] = np.array(stuck)
out["module_file"] = np.array(ec.__file__)
np.savez("outputs.npz", **out)
print("OK")
"""


@pytest.fixture(scope="module")
def venv_run(exported, fresh_venv, tmp_path_factory):
    py = fresh_venv
    r = subprocess.run([py, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--force-reinstall",
                        wheel_path(exported["j48"])], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    work = str(tmp_path_factory.mktemp("venv_work"))
    X, _ = labelled(400, 7, 0.3)
    frames = make_frames()
    np.savez(os.path.join(work, "inputs.npz"), X=X, **frames)
    with open(os.path.join(work, "models.json"), "w") as f:
        json.dump({k: os.path.join(v, "emu_controller", "model.json") for k, v in exported.items()}, f)
    r = run_in(py, VENV_SCRIPT, work)
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]
    return py, work, X, frames, dict(np.load(os.path.join(work, "outputs.npz")))


# in the venv: the installed distribution's README, from its metadata, followed to a decision
README_SCRIPT = r"""
import dataclasses, json, re
from importlib import metadata
import numpy as np
import emu_controller
readme = metadata.metadata("emu_controller").get_payload()
example = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
exec(example)
np.save("readme_features.npy", d.features)
open("readme.md", "w").write(readme)
print(json.dumps([f.name for f in dataclasses.fields(emu_controller.Decision)]))
"""


def test_the_installed_readme_says_what_it_reads_and_its_example_decides(venv_run, models):
    """The README comes from importlib.metadata in the numpy-only venv; its example runs
    there and prints the action the learner gives for the frame's features; its frame,
    action, Decision and rule tables are the sensor's, the simulator's, the runtime's and
    the rule's settings."""
    from emu_mjx.robot import ACTION_NAMES, RobotParams, wheel_speeds
    from emu_mjx.scene import PhysicsParams

    py, work = venv_run[0], venv_run[1]
    r = run_in(py, README_SCRIPT, work)
    assert r.returncode == 0, r.stderr[-3000:]
    printed, fields = r.stdout.strip().splitlines()
    index, name = printed.split()
    features = np.load(os.path.join(work, "readme_features.npy"))
    assert np.isfinite(features).mean() > 0.3  # the floor was seen: a decision on features, not on unknowns
    assert name == ACTION_NAMES[int(index)] and int(index) == models["j48"].predict(features[None])[0]
    readme = open(os.path.join(work, "readme.md")).read()
    sp = S.SensorParams()
    assert f"| `range` | ({sp.height}, {sp.width}) | m |" in readme
    for field in ("attitude", "pose", "goal", "reflectance"):
        assert f"| `{field}` |" in readme
    rows = re.findall(r"^\| (\d) \| `(\w+)` \| ([^|]+) \| ([^|]+) \|", readme, re.M)
    assert [(int(i), n) for i, n, _, _ in rows] == list(enumerate(ACTION_NAMES))
    for i, _, _, rad in rows:
        assert tuple(float(v) for v in rad.split(",")) == wheel_speeds(int(i), RobotParams())
    assert f"for {PhysicsParams().drive_time:g} s, then brakes them for {PhysicsParams().settle_time:g} s" in readme
    decision = readme[readme.index("## `Decision`"):readme.index("## Actions")]
    assert re.findall(r"^\| `(\w+)` \|", decision, re.M) == json.loads(fields)
    st = StuckParams()  # the export's default rule
    for key, value in (("pf", st.pf), ("radius", f"{st.radius:g} m"), ("heading_tol_deg", f"{st.heading_tol_deg:g} deg"),
                       ("capacity", st.capacity)):
        assert f"| `{key}` | {value:g} |" in readme if isinstance(value, float) else f"| `{key}` | {value} |" in readme


@pytest.mark.parametrize("mod", ["jax", "sklearn", "mujoco", "cloning", "emu_mjx", "scipy"])
def test_fresh_venv_has_numpy_only(venv_run, mod):
    py, work = venv_run[0], venv_run[1]
    assert run_in(py, "import numpy", work).returncode == 0
    r = run_in(py, f"import {mod}", work)
    assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr


def test_installed_package_returns_the_learners_actions(venv_run, models):
    _, _, X, _, out = venv_run
    assert "site-packages" in str(out["module_file"])  # the installed copy, not a source tree
    for kind, m in models.items():
        want = m.predict_proba(X)
        assert np.isnan(X).any(axis=1).mean() > 0.9  # NaN features in nearly every row
        np.testing.assert_allclose(out[kind + "_proba"], want, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(out[kind + "_actions"], m.predict(X))


# in the venv: an MLP package (model kind "mlp") installed beside nothing but numpy
MLP_SCRIPT = r"""
import sys
sys.path.insert(0, sys.argv[1])  # the MLP wheel, pip-installed --target there
import numpy as np
import emu_controller as ec
d = np.load("inputs.npz")
ctl = ec.Controller.load()  # the packaged model: the network
out = {"kind": np.array(ctl.kind), "proba": ctl.proba(d["X"]), "module_file": np.array(ec.__file__)}
feats, acts, pens, rules = [], [], [], 0
for k in range(len(d["range"])):
    dec = ctl.act({"range": d["range"][k], "attitude": d["attitude"][k], "pose": d["pose"][k], "goal": d["goal"][k]})
    feats.append(dec.features); acts.append(dec.action); pens.append(dec.penalty); rules += len(dec.rules_fired)
out["frame_features"], out["frame_actions"], out["frame_penalty"] = np.stack(feats), np.array(acts), np.stack(pens)
out["rules_fired"] = np.array(rules)
ctl.reset()
out["stuck_actions"] = np.array([ctl.decide(d["X"][0], pose=np.zeros(3, np.float32)).action for _ in range(12)])
out["foreign"] = np.array([m for m in sys.modules if m.split(".")[0] in ("jax", "cloning", "emu_mjx", "scipy")])
np.savez("mlp_outputs.npz", **out)
print("OK")
"""


def test_installed_mlp_package_gives_the_networks_decisions(venv_run, tmp_path):
    """The MLP's wheel installed where only numpy is: P(a|s) is the learner's on rows with
    unknowns, its decisions on frames the learner's on the runtime's features (no rules
    fired), and the Robot Stuck rule's sequence at one pose that of `cloning.core.stuck`."""
    py, work, X, frames, _ = venv_run
    model = fit_mlp(*labelled(1500, 0, 0.15), MLPConfig(hidden=(16, 8), epochs=3))
    pkg = export_controller(model, str(tmp_path / "mlp"), stuck=StuckParams(pf=0.5))
    site = str(tmp_path / "site")
    r = subprocess.run([py, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--target", site,
                        wheel_path(pkg)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([py, "-c", MLP_SCRIPT, site], cwd=work, capture_output=True, text=True,
                       env={k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")})
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]
    out = dict(np.load(os.path.join(work, "mlp_outputs.npz")))
    assert str(out["kind"]) == "mlp" and str(out["module_file"]).startswith(site) and out["foreign"].size == 0
    assert np.isnan(X).any(axis=1).mean() > 0.9
    np.testing.assert_allclose(out["proba"], model.predict_proba(X), rtol=0, atol=1e-12)
    assert np.isfinite(out["frame_features"]).mean() > 0.5 and int(out["rules_fired"]) == 0
    np.testing.assert_array_equal(out["frame_penalty"], 1.0)  # a drive without revisits
    np.testing.assert_array_equal(out["frame_actions"], model.predict(out["frame_features"]))
    p, s, want = model.predict_proba(X[:1])[0], stuck_init(StuckParams().capacity), []
    for _ in range(12):
        a, _, s = stuck_act(s, np.zeros(3, np.float32), p, np, StuckParams(pf=0.5))
        want.append(int(a))
    np.testing.assert_array_equal(out["stuck_actions"], want)
    assert len(set(want)) > 1


def test_installed_features_equal_the_jax_pipeline(venv_run, models):
    import jax
    import jax.numpy as jnp

    _, _, _, frames, out = venv_run
    step = F.jax_step_fn(CAM, FP, batched=False)
    st = W.init_state(FP.world, jnp)
    for k in range(len(frames["range"])):
        fr = S.Frame(jnp.asarray(frames["range"][k]), jnp.zeros((144, 176), jnp.float32),
                     jnp.asarray(frames["attitude"][k]), jnp.asarray(frames["pose"][k]), jnp.asarray(frames["goal"][k]))
        st, _, _, pd = step(st, fr)
        a, b = out["frame_features"][k], np.asarray(pd)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=0, atol=1e-5)
        assert np.isfinite(a).mean() > 0.5
    # decisions on those frames are the learner's (no revisits: the stuck penalty stays 1)
    np.testing.assert_array_equal(out["frame_penalty"], 1.0)
    np.testing.assert_array_equal(out["frame_actions"], models["j48"].predict(out["frame_features"]))
    np.testing.assert_allclose(out["frame_proba"], models["j48"].predict_proba(out["frame_features"]), atol=1e-12)
    del jax


def test_installed_stuck_rule_matches_cloning_stuck(venv_run, models):
    _, _, X, _, out = venv_run
    p = models["j48"].predict_proba(X[:1])[0]
    s, acts = stuck_init(StuckParams().capacity), []
    for _ in range(12):
        a, _, s = stuck_act(s, np.zeros(3, np.float32), p)
        acts.append(int(a))
    np.testing.assert_array_equal(out["stuck_actions"], acts)


# ---------------------------------------------------------------- errors (in-process import)


@pytest.fixture(scope="module")
def ec(exported):
    sys.path.insert(0, exported["j48"])
    try:
        import emu_controller

        yield emu_controller
    finally:
        sys.path.remove(exported["j48"])
        for k in [k for k in sys.modules if k == "emu_controller" or k.startswith("emu_controller.")]:
            del sys.modules[k]


def _model(exported):
    return os.path.join(exported["j48"], "emu_controller", "model.json")


def _resign(doc):
    body = {k: doc[k] for k in ("schema", "schema_version", "payload")}
    doc["sha256"] = hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    return doc


def test_core_imports_with_numpy_only(fresh_venv, tmp_path):
    """`cloning.core` (the modules that ship onboard) imports and runs in a venv with numpy alone."""
    code = (f"import sys; sys.path.insert(0, {REPO!r}); import numpy as np; import cloning.core as C\n"
            "spec = C.block_patterns_spec(C.FeatureParams()); assert len(spec) > 0\n"
            "assert not [m for m in sys.modules if m.split('.')[0] in ('jax', 'emu_mjx', 'search', 'scipy')]\n"
            "print('OK', len(spec))")
    r = run_in(fresh_venv, code, str(tmp_path))
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-2000:]


def test_package_layout_and_copies(exported):
    pkg = os.path.join(exported["j48"], "emu_controller")
    for mod, rel in COPIED_MODULES.items():
        with open(os.path.join(pkg, mod + ".py")) as f:
            copy = f.read()
        with open(os.path.join(REPO, rel)) as f:
            src = f.read()
        assert not re.search(r"^\s*(from|import) (cloning|emu_mjx|search)\b", copy, flags=re.M), mod
        # the copy IS the source, byte for byte, after a one-line header
        head, rest = copy.split("\n", 1)
        assert head.startswith(f"# Copied from {rel}") and rest == src, mod
    info = json.load(open(os.path.join(exported["j48"], "export.json")))
    assert info["package"] == "emu_controller" and os.path.exists(wheel_path(exported["j48"]))
    assert "numpy" in open(os.path.join(exported["j48"], "pyproject.toml")).read()


def test_model_file_errors(ec, exported, tmp_path):
    good = open(_model(exported)).read()
    doc = json.loads(good)
    assert doc["schema"] == "emu-controller-model" and doc["payload"]["feature_spec"]["version"] == F.PD_VERSION
    ec.Controller.load(_model(exported))

    def write(text):
        p = tmp_path / "m.json"
        p.write_text(text)
        return str(p)

    with pytest.raises(ec.ModelFileError, match="not complete JSON"):
        ec.Controller.load(write(good[: len(good) // 2]))
    i = good.index('"threshold":[') + len('"threshold":[')
    j = next(k for k in range(i, len(good)) if good[k].isdigit())
    corrupt = good[:j] + ("1" if good[j] != "1" else "2") + good[j + 1:]
    with pytest.raises(ec.ModelFileError, match="checksum mismatch"):
        ec.Controller.load(write(corrupt))
    d = json.loads(good)
    d["schema_version"] = 4
    with pytest.raises(ec.ModelFileError, match=r"schema_version 4, this runtime reads versions \[1, 2, 3\]"):
        ec.Controller.load(write(json.dumps(_resign(d))))
    d = json.loads(good)
    d["payload"]["leaf_estimate"] = "m-estimate"
    with pytest.raises(ec.ModelFileError, match="leaf_estimate 'm-estimate'"):
        ec.Controller.load(write(json.dumps(_resign(d))))
    # a version-1 file (before leaf_estimate) is read with the behaviour it was exported with
    d = json.loads(good)
    d["schema_version"] = 1
    del d["payload"]["leaf_estimate"]
    old = ec.Controller.load(write(json.dumps(_resign(d))))
    new = ec.Controller.load(write(good))
    assert old.leaf_estimate == "frequency"
    X = np.random.default_rng(0).normal(size=(20, old.tree.n_features))
    np.testing.assert_array_equal(old.proba(X), new.proba(X))
    d = json.loads(good)
    d["payload"]["feature_spec"]["version"] = "pd-0.9"
    with pytest.raises(ec.ModelFileError, match="version 'pd-0.9'"):
        ec.Controller.load(write(json.dumps(_resign(d))))
    d = json.loads(good)
    d["payload"]["feature_spec"]["features"].pop()
    with pytest.raises(ec.ModelFileError, match="feature spec mismatch"):
        ec.Controller.load(write(json.dumps(_resign(d))))
    d = json.loads(good)
    d["schema"] = "something-else"
    with pytest.raises(ec.ModelFileError, match="schema 'something-else'"):
        ec.Controller.load(write(json.dumps(d)))
    with pytest.raises(ec.ModelFileError, match="cannot be read"):
        ec.Controller.load(str(tmp_path / "nope.json"))


def test_bad_frames(ec):
    ctl = ec.Controller.load()
    f = make_frames(1)
    ok = {k: v[0] for k, v in f.items()}
    ctl.act(ok)
    with pytest.raises(ec.FrameError, match=r"frame.range has shape \(144, 170\)"):
        ctl.act({**ok, "range": ok["range"][:, :170]})
    with pytest.raises(ec.FrameError, match="frame.pose must be finite"):
        ctl.act({**ok, "pose": np.array([0.0, np.nan, 0.0])})
    with pytest.raises(ec.FrameError, match="frame.goal is missing"):
        ctl.act({k: v for k, v in ok.items() if k != "goal"})
    bad = ok["range"].copy()
    bad[3, 4] = -1.0
    with pytest.raises(ec.FrameError, match="invalid pixels"):
        ctl.act({**ok, "range": bad})
    with pytest.raises(ec.FrameError, match="features: expected shape"):
        ctl.decide(np.zeros(5))


def test_export_refusals(models, tmp_path):
    X, y = labelled(200, 3, 0.0)
    with pytest.raises(ValueError, match="only j48, cart, mlp models export"):
        export_controller(fit_learner("knn", X, y), str(tmp_path / "k"))
    with pytest.raises(ValueError, match="features but the block_patterns spec"):
        export_controller(models["j48"], str(tmp_path / "b"), extractor="block_patterns")
    export_controller(models["j48"], str(tmp_path / "j"))
    with pytest.raises(FileExistsError):
        export_controller(models["j48"], str(tmp_path / "j"))
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".export-")]  # nothing half-written
    shutil.rmtree(tmp_path / "j")


def test_overwrite_replaces_only_a_folder_this_exporter_wrote(models, tmp_path):
    """--overwrite once deleted whatever --out named (issue 40): now an exported package is
    replaced, and a user's folder, a package folder holding files of its own, a folder
    whose export.json is not this tool's and a symlink are refused, untouched."""
    model = models["j48"]
    pkg = export_controller(model, str(tmp_path / "pkg"))
    again = export_controller(model, pkg, overwrite=True)  # a package it wrote: replaced
    assert again == pkg and json.loads((tmp_path / "pkg" / "export.json").read_text())["package"] == "emu_controller"

    victim = tmp_path / "victim"
    (victim / "sub").mkdir(parents=True)
    (victim / "thesis.txt").write_text("draft")
    (tmp_path / "pkg" / "notes.txt").write_text("mine")  # a file of the user's inside a package folder
    forged = tmp_path / "forged"
    forged.mkdir()
    (forged / "export.json").write_text(json.dumps({"package": "something_else"}))
    link = tmp_path / "link"
    link.symlink_to(victim)
    for folder, why in ((victim, "sub, thesis.txt"), (tmp_path / "pkg", "notes.txt"), (forged, "export.json"),
                        (link, "symbolic link")):
        before = sorted(p.name for p in Path(folder).iterdir())
        with pytest.raises(FileExistsError, match=f"refusing to replace.*{re.escape(why)}"):
            export_controller(model, str(folder), overwrite=True)
        assert sorted(p.name for p in Path(folder).iterdir()) == before
    assert (victim / "thesis.txt").read_text() == "draft" and (victim / "sub").is_dir()

