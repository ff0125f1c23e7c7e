"""Every script in benchmarks/ keeps working (issue 36: benchmarks that cannot rot).

Two checks. In the default suite, every name a script imports from this project (at the
top or inside a function) exists: the way a moved function broke benchmarks/rollouts.py
unnoticed. With ``-m benchmarks`` (``./emu test -m benchmarks``: 15-25 min on a 2-core
CPU, too long for the default suite), every script also runs at tiny sizes on the CPU,
its MJX paths included, and prints its JSON line.

Each case runs one script as a subprocess from the repository root with JAX on the CPU and
the JAX compilation cache the other tests use. Scripts that need a pipeline run folder or an
exported package get them from one tiny DAgger run made once per session (`tiny_run`). The
cases run in the order below so that scripts with the same MJX programs (random sequences,
one terrain, batches padded to 8) compile them once, through that cache. The sizes are the
smallest the flags allow; figures from them mean nothing.

A new script in benchmarks/ without a case fails `test_every_benchmark_script_has_a_case`.
"""

import ast
import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"
RUN, PACKAGE = "{run}", "{run}/models/planes_deviations-stuck"
NO_WEKA = shutil.which("java") is None or shutil.which("mvn") is None


def case(script, *args, bare=False, expect=(), marks=(), id=None):
    """One run of benchmarks/<script>.py: its arguments ("{run}" is `tiny_run`), whether it
    prints a bare JSON object instead of a "JSON " line, and strings that JSON must hold."""
    return pytest.param(script, list(args), bare, expect, marks=marks, id=id or script)


MJX = ("--mjx-cpu",)
CASES = [
    # MJX on blocks, one random sequence, 8 runs a call: the first compiles, the next reuse
    case("rollouts", "--native-batches", "1", "--native-threads", "1", "--mjx-batches", "1", "--terrains", "1",
         "--repeats", "1", "--mjx-variants", "default,generic-16", expect=('"mjx"', '"mjx (generic-16)"')),
    case("search", "--terrains", "1", "--pool", "1", "--batch-nodes", "1", "--max-expansions", "4", *MJX,
         "--mjx-terrains", "1", "--mjx-pool", "1", "--mjx-batch-nodes", "1", expect=('"backend": "mjx"',)),
    case("evaluation", "--native-episodes", "1", "--episodes", "1", "--step-budget", "2", "--model", PACKAGE, *MJX,
         expect=('"mjx"', '"Cloned (JAX loop)"')),
    case("dagger", "--package", PACKAGE, "--backend", "mjx", "--terrains", "1", "--train-terrains", "2",
         "--step-budget", "2", "--max-expansions", "4", "--batch-nodes", "1", "--pool", "1",
         expect=('"backend": "mjx"',), id="dagger-mjx"),
    case("dagger", "--package", PACKAGE, "--terrains", "1", "--train-terrains", "2", "--step-budget", "2",
         "--max-expansions", "8", "--batch-nodes", "1", "--pool", "1", expect=('"backend": "native"',)),
    case("controllers", "--run", RUN, "--map-astar-backend", "mjx", "--map-astar-decisions", "1",
         "--map-astar-ladder", "0.4:6", "--map-astar-batch-nodes", "1", expect=('"map_astar_mjx"',),
         id="controllers-mjx"),
    case("controllers", "--run", RUN, "--cycles", "2", "--learners", "cart", "--no-planners",
         expect=('"CART / Planes and Deviations / Robot Stuck"',)),
    # native and numpy only
    case("arff_reader", "--values", "50", "--repeats", "1", expect=('"3 attributes: refused"',)),
    case("cloning", "--frames", "10", "--repeats", "1", "--train", "100", bare=True),
    case("cloning", "--learner", "mlp", "--hidden", "8", "--epochs", "1", "--frames", "10", "--repeats", "1",
         "--train", "100", bare=True, expect=('"model_kind": "mlp"', '"net_weights"'), id="cloning-mlp"),
    case("dagger_limits", RUN, "--iterations", "1", "--folds", "2", "--relabel", "2", expect=('"agreement"',)),
    case("dagger_rule_off", "--run", RUN, "--iterations", "1", expect=('"DAgger 1"',)),
    case("dagger_map_labels", "--instructor", RUN, "--extractors", "planes_deviations",
         expect=('"instructor_states"', '"agreement"')),
    case("denoised_labels", RUN, "--iterations", "1", "--searches", "2", "--folds", "2", "--repeats", "1",
         expect=('"agreement"', '"repeat0_same"')),
    case("drops", "--drops", "2", "--fields", "1"),
    case("feature_accuracy", RUN, "--folds", "2", "--repeats", "1", expect=('"height_patch"', '"paper_both"')),
    case("feature_accuracy", RUN, "--dataset", "--extractors", "block_patterns", "--learners", "mlp", "--folds", "2",
         "--repeats", "1", expect=('"learner": "mlp"', '"block_patterns"'), id="feature_accuracy-dataset"),
    case("viper_distill", RUN, "--iterations", "1", "--terrains", "1", "--folds", "2", "--epochs", "5",
         "--max-leaves", "3", expect=('"labeller": "policy"', '"agreement"', '"kept"')),
    case("features", "--max-batch", "1", "--numpy-steps", "5", "--repeats", "1", bare=True, expect=('"jax_runs"',)),
    case("fine_terrain", "--batch", "1", "--repeats", "1", expect=('"hfield"', '"boxes"')),
    case("fine_terrain", "--backend", "mjx", "--batch", "1", "--repeats", "1", "--cases", "3",
         expect=('"backend": "mjx"', '"hfield"'), id="fine_terrain-mjx"),
    case("fine_terrain_levers", "parity", "belly-field pairs off", "--seeds", "1", "--runs", "2", expect=('"parity"',),
         id="fine_terrain_levers-parity"),
    case("fine_terrain_levers", "rate", "multiccd off", "--rounds", "1", "--batch", "2", expect=('"rate"',),
         id="fine_terrain_levers-rate"),
    case("fine_terrain_levers", "cpu", "solver iterations=3", "--rounds", "1", "--batch", "2", expect=('"cpu"',),
         id="fine_terrain_levers-cpu"),
    case("instruct_tail", "--terrains", "1", "--pool", "1", "--batch-nodes", "1"),
    case("j48_laplace_leaves", f"{RUN}/dataset.parquet", bare=True, expect=('"trees"',)),
    case("j48_vs_weka", "--repeats", "1", "--datasets", "iris", bare=True, expect=('"iris"',),
         marks=pytest.mark.skipif(NO_WEKA, reason="java and mvn are needed to fetch and run Weka 3.8.7")),
    case("tree_bounds", "--repeats", "2", expect=('"largest: MAX_NODES x MAX_DEPTH"',)),
    case("replay", "--traces", f"{RUN}/instruct", "--shards", "1", "--workers", "1"),
    # MJX in local worker processes hangs on a 2-core CPU with jaxlib 0.10 (docs/sysid.md, "A CPU hang"): native
    case("scale", "--workers", "1", "--terrains", "1", "--terrain-kind", "small", "--max-expansions", "50"),
    case("scale_eval", "--workers", "1", "--episodes", "1", "--label-states", "1", "--step-budget", "3",
         "--max-expansions", "50"),
    case("stuck_escapes", "--run", RUN, "--episodes", "2", "--step-budget", "12", expect=('"stuck"',)),
    # MJX on rubble: the programs of tests/emu_mjx/test_fine_terrain.py's rubble_runs (default physics, B = 16)
    case("rubble_parity", "--iterations", "4", "--fields", "1", expect=('"actions"',)),
    # the differentiable rollout: sysid_schedules reuses sysid's programs (one log, four parameters)
    case("sysid", "--batch", "1", "--repeats", "1", expect=('"mjx loss + capped gradient (4 params)"',)),
    case("sysid_schedules", "--logs", "1", "--steps", "1", "--cem-steps", "1", expect=('"CEM, 1 iterations',)),
]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A finished pipeline run with one DAgger iteration (config.json, dataset.parquet,
    instruct/, models/<tree>-stuck and dagger-<tree>-1, dagger/): the tiny DAgger pipeline
    of tests/cloning/app/test_dagger.py, one extractor, no selection terrains or recordings."""
    from cloning.app.config import PipelineConfig
    from cloning.app.dagger import DaggerConfig
    from cloning.app.pipeline import run_pipeline
    from search import SearchConfig

    out = tmp_path_factory.mktemp("tiny_run")
    cfg = PipelineConfig(train_terrains=2, eval_episodes=2, select_episodes=0, step_budget=5,
                         search=SearchConfig(max_expansions=300, heuristic_weight=2.0, batch_nodes=4),
                         extractors=("planes_deviations",), stuck_variants=(True,), recordings=0,
                         dagger=DaggerConfig(iterations=1, terrains=1), dagger_more_data=False)
    run_pipeline(cfg, str(out), progress=False)
    return str(out)


def _env() -> dict:
    """This environment with JAX on the CPU and the tests' persistent compilation cache (tests/conftest.py)."""
    import jax

    env = dict(os.environ)
    env.update(JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(jax.config.jax_compilation_cache_dir),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=str(jax.config.jax_persistent_cache_min_compile_time_secs))
    return env


def _json_line(stdout: str, bare: bool) -> dict:
    """The last line the script printed as its JSON: "JSON {...}", or a bare object with ``bare``."""
    prefix = "{" if bare else "JSON {"
    lines = [ln for ln in stdout.splitlines() if ln.startswith(prefix)]
    assert lines, f"no line starting with {prefix!r} in the output:\n{stdout[-3000:]}"
    return json.loads(lines[-1][len(prefix) - 1:])


@pytest.mark.benchmarks
@pytest.mark.parametrize("script, args, bare, expect", CASES)
def test_benchmark_runs_tiny_on_the_cpu(script, args, bare, expect, request):
    if any(RUN in a for a in args):
        args = [a.replace(RUN, request.getfixturevalue("tiny_run")) for a in args]
    r = subprocess.run([sys.executable, str(BENCHMARKS / f"{script}.py"), *args], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    out = _json_line(r.stdout, bare)
    text = json.dumps(out)
    assert isinstance(out, dict) and out
    for s in expect:
        assert s in text, f"{s!r} not in the JSON line: {text[:2000]}"


def test_every_benchmark_script_has_a_case():
    scripts = {p.stem for p in BENCHMARKS.glob("*.py") if not p.name.startswith("_")}
    covered = {c.values[0] for c in CASES}
    assert scripts - covered == set(), "benchmark scripts without a case in tests/test_benchmarks.py CASES"
    assert covered - scripts == set(), "cases of scripts that are gone"


PROJECT = ("emu_mjx", "search", "cloning", "benchmarks")


def project_imports(path: Path) -> list[tuple[int, str, str]]:
    """(line, module, name) of every ``from <project module> import name`` in ``path``,
    inside functions too; ``name`` is "" for a plain ``import module``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] in PROJECT:
            found += [(node.lineno, node.module, a.name) for a in node.names]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name, "") for a in node.names if a.name.split(".")[0] in PROJECT]
    return found


def unresolved(imports) -> list[str]:
    """The imports of `project_imports` that fail: a missing module, or a name that is
    neither an attribute nor a submodule of its module."""
    bad = []
    for line, module, name in imports:
        try:
            mod = importlib.import_module(module)
            if name and name != "*" and not hasattr(mod, name):
                importlib.import_module(f"{module}.{name}")
        except ImportError as e:
            bad.append(f"line {line}: from {module} import {name or '(module)'}: {e}")
    return bad


@pytest.mark.parametrize("script", sorted(p.stem for p in BENCHMARKS.glob("*.py")))
def test_every_project_name_a_benchmark_imports_exists(script, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))
    bad = unresolved(project_imports(BENCHMARKS / f"{script}.py"))
    assert not bad, f"benchmarks/{script}.py imports names that do not exist:\n" + "\n".join(bad)


def test_the_import_check_finds_a_moved_name(tmp_path):
    script = tmp_path / "moved.py"
    script.write_text("from emu_mjx import build_terrain\n\n\ndef main():\n"
                      "    from emu_mjx.sim_mjx import restore_mjx_sphere_box\n    import search.nowhere\n")
    bad = unresolved(project_imports(script))
    assert len(bad) == 2 and "restore_mjx_sphere_box" in bad[0] and "search.nowhere" in bad[1]
