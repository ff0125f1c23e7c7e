"""The MLP exported as the runtime's network model kind ("mlp"): its weights read back bit for
bit, the package gives the learner's P(a|s) and decisions (with the Robot Stuck rule), a
re-signed file with a bad network field is refused with `ModelFileError` naming the field,
and a tree's model file keeps the format of before (schema version 2, its fields).

The harness's decisions against the package's on recorded frames are in
tests/cloning/evaluate/test_learner_controller.py; the package installed in a numpy-only
venv in tests/cloning/deploy/test_export.py."""

import base64
import json
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_model_validation import json_paths  # the same directory: a JSON document's paths, one walker for both fuzzers

from cloning.core import features as F
from cloning.core.stuck import StuckParams, stuck_act, stuck_init
from cloning.deploy.export import export_controller, forget_package, import_package
from cloning.learn.learners import fit_learner
from cloning.learn.neural import MLPConfig, fit_mlp

SPEC = F.planes_deviations_spec(F.FeatureParams())
D = len(SPEC)
HIDDEN = (16, 8)


def labelled(n, seed):
    """Planes-and-Deviations rows whose class follows a few features, 20 % of values unknown."""
    g = np.random.default_rng(seed)
    X = g.normal(0, 0.05, size=(n, D)).astype(np.float32)
    y = np.where(X[:, 0] > 0.02, 1, np.where(X[:, 6] > 0, 0, np.where(X[:, -1] > 0.03, 2, 4)))
    X[g.random(X.shape) < 0.2] = np.nan
    return X, y


@pytest.fixture(scope="module")
def mlp():
    return fit_mlp(*labelled(400, 0), MLPConfig(hidden=HIDDEN, epochs=4, seed=2))


@pytest.fixture(scope="module")
def package(mlp, tmp_path_factory):
    return export_controller(mlp, str(tmp_path_factory.mktemp("mlp") / "pkg"), stuck=StuckParams(pf=0.5),
                             provenance={"examples": 400})


@pytest.fixture(scope="module")
def ec(package):
    name = "emu_controller_mlp_test"
    module = import_package(os.path.join(package, "emu_controller"), name)
    yield module
    forget_package(name)


@pytest.fixture(scope="module")
def good(ec):
    with open(ec.model_path()) as f:
        return json.load(f)


def test_the_weights_read_back_bit_for_bit(ec, mlp, good):
    ctl = ec.Controller.load()
    assert ctl.kind == "mlp" and ctl.tree is None and ctl.net.hidden == HIDDEN and ctl.n_features == D
    assert good["schema_version"] == 3 and good["payload"]["learner"] == {"kind": "mlp", "options": mlp.options}
    pairs = [(ctl.net.mean, mlp.mean), (ctl.net.scale, mlp.scale)]
    pairs += [(a, b) for (W1, b1), (W2, b2) in zip(ctl.net.layers, mlp.weights) for a, b in ((W1, W2), (b1, b2))]
    assert len(pairs) == 2 + 2 * (len(HIDDEN) + 1)
    for got, want in pairs:
        assert got.dtype == np.float32 and got.shape == want.shape
        np.testing.assert_array_equal(got.view(np.uint32), np.asarray(want, np.float32).view(np.uint32))


def test_the_package_gives_the_learners_proba_and_the_rules_decisions(ec, mlp):
    """P(a|s) on held-out rows with unknowns equals predict_proba; decide() with a pose
    applies the Robot Stuck rule as `cloning.core.stuck.stuck_act` does; no rules fired."""
    X, _ = labelled(300, 7)
    ctl = ec.Controller.load()
    np.testing.assert_allclose(ctl.proba(X), mlp.predict_proba(X), rtol=0, atol=1e-12)
    assert [ctl.decide(x, explain=True).action for x in X[:50]] == mlp.predict(X[:50]).tolist()
    p = mlp.predict_proba(X[:1])[0]
    mem, want = stuck_init(StuckParams().capacity), []
    for _ in range(12):
        a, _, mem = stuck_act(mem, np.zeros(3, np.float32), p, np, StuckParams(pf=0.5))
        want.append(int(a))
    got = [ctl.decide(X[0], pose=np.zeros(3, np.float32)) for _ in range(12)]
    assert [d.action for d in got] == want and len(set(want)) > 1  # the rule moved it off its first choice
    assert all(d.rules_fired == [] for d in got) and got[-1].penalty.min() < 1
    with pytest.raises(ec.FrameError, match="features: infinite values are not allowed"):
        ctl.decide(np.where(np.arange(D) == 3, np.inf, X[0]))
    with pytest.raises(ec.FrameError, match=r"features: the network overflowed on values up to 3e\+38"):
        ctl.proba(np.full((1, D), 3e38))
    with pytest.raises(ValueError, match="infinite"):  # as the learner
        mlp.predict_proba(np.where(np.arange(D) == 3, np.inf, X[:1]))


def test_the_model_card_describes_the_network(package, mlp):
    card = open(os.path.join(package, "emu_controller", "MODEL.md")).read()
    assert f"- network: {2 * D}-16-8-8 units (ReLU between), {mlp.n_params:,} weights (float32)" in card
    assert "- examples the network was fitted on: 400" in card
    readme = open(os.path.join(package, "README.md")).read()
    assert "the network gives P(a|s)" in readme and "the tree gives" not in readme


def test_a_tree_model_file_keeps_its_format(tmp_path):
    """Trees are written as before the network kind: version 2, the same payload fields."""
    pkg = export_controller(fit_learner("j48", *labelled(200, 1)), str(tmp_path / "j48"))
    with open(os.path.join(pkg, "emu_controller", "model.json")) as f:
        doc = json.load(f)
    assert doc["schema_version"] == 2
    assert sorted(doc["payload"]) == sorted(["extractor", "missing", "leaf_estimate", "learner", "n_classes",
                                             "class_names", "feature_spec", "sensor_params", "robot_params", "tree",
                                             "stuck", "provenance"])


def test_other_learners_are_still_refused(tmp_path):
    with pytest.raises(ValueError, match=r"'knn' model has no tree or network; only j48, cart, mlp models export"):
        export_controller(fit_learner("knn", *labelled(50, 1)), str(tmp_path / "knn"))


# ---------------------------------------------------------------- bad network fields


def _signed(ec, doc) -> str:
    doc = dict(doc)
    doc["sha256"] = ec.runtime.checksum(doc)
    return json.dumps(doc)


def _array(values, shape=None) -> dict:
    a = np.asarray(values, "<f4")
    return {"dtype": "<f4", "shape": list(a.shape if shape is None else shape),
            "base64": base64.b64encode(a.tobytes()).decode()}


def _cases(good):
    net = good["payload"]["mlp"]
    W0 = np.frombuffer(base64.b64decode(net["layers"][0]["W"]["base64"]), "<f4").reshape(2 * D, 16)
    nan_W0 = W0.copy()
    nan_W0[3, 5] = np.nan
    b1 = net["layers"][1]["b"]
    return [
        (("mlp", "layers", 0, "W"), _array(W0[:, :15]), r"payload.mlp.layers\[0\].W.shape: expected \[200, 16\], "
                                                        r"got \[200, 15\]"),
        (("mlp", "layers", 0, "W"), _array(nan_W0), r"payload.mlp.layers\[0\].W: expected finite values"),
        (("mlp", "layers", 1, "b"), {**b1, "base64": b1["base64"][:-4]}, r"payload.mlp.layers\[1\].b.base64: "
                                                                         "expected the base64 of 32 bytes"),
        (("mlp", "layers", 1, "b"), {**b1, "base64": "!" * len(b1["base64"])}, r"layers\[1\].b.base64: not base64"),
        (("mlp", "layers", 1, "b"), {**b1, "dtype": "<f8"}, r"payload.mlp.layers\[1\].b.dtype: expected '<f4'"),
        (("mlp", "layers", 2, "W"), _array(np.zeros((8, 7))), r"payload.mlp.layers\[2\].W.shape: expected \[8, 8\]"),
        (("mlp", "layers"), net["layers"][:2], r"payload.mlp.layers: expected 3 layers"),
        (("mlp", "layers", 0), {"W": net["layers"][0]["W"]}, r"payload.mlp.layers\[0\]: missing field\(s\) \['b'\]"),
        (("mlp", "hidden"), [16, 0], r"payload.mlp.hidden: expected at most 15 layer widths"),
        (("mlp", "hidden"), [1_000_000, 8], r"payload.mlp.hidden: \[1000000, 8\] makes more than"),
        (("mlp", "mean"), _array(np.zeros(D - 1)), rf"payload.mlp.mean.shape: expected \[{D}\], got \[{D - 1}\]"),
        (("mlp", "scale"), _array(np.zeros(D)), r"payload.mlp.scale: expected values >= 1e-07"),
        (("mlp", "layers", 0, "W"), _array(W0 * 1e6), r"payload.mlp.layers\[0\].W: expected values within \+-10000"),
        (("mlp", "scale"), ..., r"payload.mlp: missing field\(s\) \['scale'\]"),
        (("mlp", "format"), "emu.cloning.mlp/2", r"payload.mlp.format: expected 'emu.cloning.mlp/1'"),
        (("mlp",), [], r"payload.mlp: expected a JSON object"),
        (("missing",), "fractional", r"payload: unknown field\(s\) \['missing'\]"),
        (("tree",), {}, r"payload: unknown field\(s\) \['tree'\]"),
        (("feature_spec", "features"), good["payload"]["feature_spec"]["features"][:-1], "feature spec mismatch"),
    ]


def _edit(good, path, value):
    doc = json.loads(json.dumps(good))
    node, keys = doc, ("payload", *path)
    for k in keys[:-1]:
        node = node[k]
    if value is ...:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return doc


def test_bad_network_fields_are_refused_naming_the_field(ec, good, tmp_path):
    for i, (path, value, message) in enumerate(_cases(good)):
        p = tmp_path / f"m{i}.json"
        p.write_text(_signed(ec, _edit(good, path, value)))
        with pytest.raises(ec.ModelFileError, match=message) as e:
            ec.load_model_file(str(p))
        assert str(p) in str(e.value) and "\n" not in str(e.value), path
        with pytest.raises(ec.ModelFileError, match=message):  # the constructor runs the same checks
            ec.Controller(_edit(good, path, value)["payload"])


def test_a_network_in_a_version_2_file_is_refused(ec, good, tmp_path):
    """Version 2 runtimes know no network: an "mlp" payload needs version 3, which they refuse."""
    p = tmp_path / "v2.json"
    p.write_text(_signed(ec, {**good, "schema_version": 2}))
    with pytest.raises(ec.ModelFileError, match=r"schema_version 2 cannot hold a 'mlp' model \(version 3"):
        ec.load_model_file(str(p))


JSON = st.recursive(st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.sampled_from([0, 1, 8, 16, 200])
                    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=6),
                    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
                    max_leaves=6)


@st.composite
def mutated_networks(draw, good):
    """The model document with one value inside payload.mlp replaced by any JSON, deleted, a
    number nudged, or one character of a base64 string changed (a weight's bits: a file that
    may well load, with other weights)."""
    doc = json.loads(json.dumps(good))
    paths = list(json_paths(doc["payload"]["mlp"], ("mlp",)))
    weights = [p for p in paths if p[-1] == "base64"]  # half the draws change an array's bytes
    path = draw(st.sampled_from(weights) if draw(st.booleans()) else st.sampled_from(paths))
    node = doc["payload"]
    for k in path[:-1]:
        node = node[k]
    key, how = path[-1], draw(st.sampled_from(["replace", "delete", "nudge", "flip", "flip"]))
    old = node[key]
    if how == "flip" and isinstance(old, str) and old:
        i = draw(st.integers(0, len(old) - 1))
        node[key] = old[:i] + draw(st.sampled_from("AZaz09+/" * 3 + "=!")) + old[i + 1:]
    elif how == "nudge" and isinstance(old, int) and not isinstance(old, bool):
        node[key] = old + draw(st.sampled_from([-1, 1, 7]))
    elif how == "delete":
        node.pop(key) if isinstance(node, list) else node.pop(key)
    else:
        node[key] = draw(JSON)
    return doc


def test_fuzzed_networks_load_and_decide_or_raise_model_file_error(ec, good, tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz_mlp")
    outcomes = {"loaded": 0, "refused": 0}
    X, _ = labelled(8, 3)

    @settings(max_examples=150, deadline=None, database=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(doc=mutated_networks(good))
    def check(doc):
        p = d / "m.json"
        p.write_text(_signed(ec, doc))
        try:
            payload = ec.load_model_file(str(p))
        except ec.ModelFileError as e:
            assert str(e).startswith(f"model file {str(p)!r}: payload.mlp") and "\n" not in str(e), str(e)
            outcomes["refused"] += 1
            return
        outcomes["loaded"] += 1
        proba = ec.Controller(payload).proba(X)
        assert proba.shape == (8, 8) and np.all(np.isfinite(proba))
        np.testing.assert_allclose(proba.sum(axis=1), 1.0, atol=1e-9)

    check()
    assert outcomes["refused"] > 30 and outcomes["loaded"] > 10, outcomes


# ---------------------------------------------------------------- where a network package goes


def test_the_jax_loop_leaves_a_network_package_to_the_harness(package, tmp_path):
    """`policy_for` gives a tree package its JAX policy and a network package none (it runs
    through `run_episodes`, with its own runtime)."""
    from cloning.evaluate.cloned import ClonedController
    from cloning.evaluate.episodes_jax import TreePolicy, policy_for

    tree_pkg = export_controller(fit_learner("j48", *labelled(200, 1)), str(tmp_path / "j48"))
    assert ClonedController(package, "mlp").model_kind == "mlp" and policy_for(ClonedController(package, "mlp")) is None
    assert isinstance(policy_for(ClonedController(tree_pkg, "j48")), TreePolicy)
    with pytest.raises(ValueError, match="holds a network .* runs tree packages only"):
        TreePolicy.from_package(package)


def test_a_network_package_has_no_rules_text(good):
    from cloning.app.evaluate_command import package_rules

    assert package_rules(good["payload"]).startswith("a network (16-8 hidden units, the MLP learner)")
