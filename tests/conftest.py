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
