"""Shared fixtures. MJX compiles take 10-40 s on a 2-core CPU, so backends are
module- or session-scoped and reused; JAX's persistent compilation cache is on."""

import os

import pytest


def pytest_configure(config):
    import jax

    cache = os.environ.get("EMU_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture(scope="session")
def parity_terrains():
    """Flat ground and a random Irregular sequence (one block grid shape, 11 x 53)."""
    from emu_mjx import build_terrain, flat_spec, sequence_spec

    return [build_terrain(flat_spec()), build_terrain(sequence_spec(seed=3))]


# The files whose tests take longest on the 2-core CI (single-process seconds with a cold
# JAX cache, 2026-12-25), heaviest first. `pytest_collection_modifyitems` runs them first,
# so that pytest-xdist's file-by-file scheduling (`--dist loadfile`) spreads them over the
# workers at the start instead of leaving one worker a long file at the end. Order only:
# every test still runs, and a file missing here just keeps its place after these.
SLOWEST_FILES = (
    "tests/emu_mjx/test_sysid.py",  # 312 s
    "tests/cloning/evaluate/test_episodes_jax.py",  # 213 s
    "tests/emu_mjx/test_fine_terrain.py",  # 183 s
    "tests/cloning/evaluate/test_stuck_rule.py",  # 157 s
    "tests/search/test_distributed.py",  # 129 s
    "tests/search/test_labels.py",  # 126 s
    "tests/cloning/learn/test_dataset.py",  # 115 s
    "tests/emu_mjx/test_parity.py",  # 112 s
    "tests/emu_mjx/test_mjx_collision.py",  # 94 s
    "tests/notebooks/test_notebooks.py",  # 77 s
    "tests/cloning/app/test_dagger.py",  # 77 s
    "tests/cloning/evaluate/test_map_astar_mjx.py",  # 66 s
)


def pytest_collection_modifyitems(session, config, items):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    missing = [f for f in SLOWEST_FILES if not os.path.isfile(os.path.join(root, f))]
    if missing:
        raise pytest.UsageError(f"tests/conftest.py SLOWEST_FILES names files that do not exist: {missing}")
    rank = {os.path.join(root, f): i for i, f in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(str(item.path), len(SLOWEST_FILES)))  # stable: a file's own order kept
