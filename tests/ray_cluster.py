"""The local Ray cluster of the tests that need one (a pytest plugin, registered by
tests/conftest.py): the fixture ``ray_cluster`` starts it (2 CPUs, no dashboard) if this
process has none, and it is shut down after the last of a run of consecutive tests that
use it. Its start costs ~6 s of CPU (~9 s wall on the loaded 2-core CI); an idle cluster
costs ~5 % of a core, so it is kept only while the next test needs it too, not to the end
of the session (under ``pytest-xdist --dist loadfile`` a worker's next file rarely does)."""

import sys
import warnings

import pytest


@pytest.fixture
def ray_cluster():
    """The `ray` module, initialised on a local cluster of 2 CPUs."""
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        with warnings.catch_warnings():  # Ray's fork+exec of its own processes, after JAX started threads
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    return ray


@pytest.hookimpl(trylast=True)  # after the test's own fixtures are torn down
def pytest_runtest_teardown(item, nextitem):
    """Shut the cluster down once the next test (None: the session's end) does not use it."""
    ray = sys.modules.get("ray")
    if ray is not None and "ray_cluster" in getattr(item, "fixturenames", ()) and \
            "ray_cluster" not in getattr(nextitem, "fixturenames", ()) and ray.is_initialized():
        ray.shutdown()
