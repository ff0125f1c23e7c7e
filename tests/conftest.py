"""Shared fixtures. MJX compiles take 10-40 s on a 2-core CPU, so backends are
module- or session-scoped and reused; JAX's persistent compilation cache is on."""

import os

import pytest

pytest_plugins = ["ray_cluster", "xdist_groups"]  # tests/ray_cluster.py: the fixture `ray_cluster`;
# tests/xdist_groups.py: how `emu test` spreads the files over its pytest-xdist workers


# Python's cyclic garbage collector at its default thresholds (700, 10, 10) ran 2,371 times
# over one sysid program's trace and compile, 4.2 s of its 68 s of CPU; at these, 13 times
# and 0.65 s, with the same peak memory (1.8 GB; docs/decisions.md, issue 37).
GC_THRESHOLDS = (100_000, 20, 10)
# XLA's CPU compiles with its classic fusion emitters, not the MLIR ones of XLA's default:
# the JAX loop's Always Forward program 37 -> 21 s of CPU, sysid's jax.grad program 68 -> 43 s,
# the same runs (docs/decisions.md, issue 37). Set before any backend starts, and inherited by
# the CLI subprocesses, Ray workers and notebook kernels; the library itself sets no XLA flag.
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def pytest_configure(config):
    import gc

    import jax

    gc.set_threshold(*GC_THRESHOLDS)
    flags = os.environ.get("XLA_FLAGS", "")
    if TEST_XLA_FLAGS.split("=")[0] not in flags:  # a flag the caller set wins
        os.environ["XLA_FLAGS"] = f"{flags} {TEST_XLA_FLAGS}".strip()

    cache = os.environ.get("EMU_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    if os.environ.get("EMU_TEST_CHILD_CACHE", "1") == "1":
        # CLI subprocesses, Ray workers and notebook kernels read JAX's settings from the
        # environment: the same programs compiled there are then compiled once per suite.
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(cache))
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")


@pytest.fixture(scope="session")
def parity_terrains():
    """Flat ground and a random Irregular sequence (one block grid shape, 11 x 53)."""
    from emu_mjx import build_terrain, flat_spec, sequence_spec

    return [build_terrain(flat_spec()), build_terrain(sequence_spec(seed=3))]


@pytest.fixture(scope="session")
def loop_terrains():
    """The JAX episode loop's terrains (tests/cloning/evaluate): flat ground (2 m) and a
    15 cm step across the corridor 0.3 m into an 11 x 11 block grid, where Always Forward
    pushes until the harness declares it stuck (so the Robot Stuck rule has time to act)."""
    import numpy as np

    from emu_mjx import TerrainSpec, build_terrain, flat_spec

    step = np.zeros((11, 11))
    step[:, 3:] = 0.15
    return [build_terrain(flat_spec(length=2.0, flat_before=0.4, flat_after=0.6)),
            build_terrain(TerrainSpec(kind="grid", heights=tuple(map(tuple, step)), block_width=0.1,
                                      flat_before=0.4, flat_after=0.6))]


@pytest.fixture(scope="session")
def loop_backend(loop_terrains):
    """One MJX backend on `loop_terrains` for the session: the JAX loop tests of several files
    (test_episodes_jax, test_stuck_rule) then share its compiled programs, and their episode
    programs (same terrains, same `EpisodeConfig`) are one compile, cached on disk too."""
    from emu_mjx import make_backend

    return make_backend("mjx", loop_terrains)


@pytest.fixture(scope="session")
def loop_compiled(loop_backend):
    """A `CompiledEpisodes` of `loop_backend` for the tests that do not count compilations:
    each episode program is traced once per session (a fresh one re-traces and reads the disk cache)."""
    from cloning.evaluate.episodes_jax import CompiledEpisodes

    return CompiledEpisodes(loop_backend)


@pytest.fixture(scope="session")
def forward_leaf():
    """J48 (Laplace leaves, as the pipeline exports) on 60 "forward" demonstrations of 100
    random features: one pure leaf, P(forward) = 61/68, the rest 1/68 each. The Robot Stuck
    tests drive it into a step (test_stuck_rule: native; test_episodes_jax: the JAX loop)."""
    import numpy as np

    from cloning.learn.learners import fit_learner

    X = np.random.default_rng(0).normal(size=(60, 100)).astype(np.float32)
    return fit_learner("j48", X, np.full(60, 1), laplace=True)
