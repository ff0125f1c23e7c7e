"""How `emu test` spreads the suite over its pytest-xdist workers (a pytest plugin, registered
by tests/conftest.py): ``--dist loadgroup`` scheduled as whole files per worker (as
``--dist loadfile``: a file's module-scoped fixtures are built once), except that the files of
one `SHARED_SESSION_GROUPS` group go to one worker together, so that the session-scoped
fixtures they share are built once too."""

import pytest

# Files whose tests share a session-scoped part that is costly to build in a second worker
# process: under `emu test` (pytest-xdist, `--dist loadgroup`) each group runs in one worker,
# and every other file is its own unit (as `--dist loadfile`). "jax_loop": `loop_backend`'s
# MJX backend and `loop_compiled`'s rollout and episode programs (12-16 s of CPU a worker).
SHARED_SESSION_GROUPS = {
    "jax_loop": ("tests/cloning/evaluate/test_episodes_jax.py", "tests/cloning/evaluate/test_harness.py",
                 "tests/cloning/evaluate/test_stuck_rule.py", "tests/search/test_labels.py"),
}


def session_group(path: str) -> str | None:
    """The `SHARED_SESSION_GROUPS` name of a test file (path relative to the repository), or None."""
    return next((g for g, files in SHARED_SESSION_GROUPS.items() if path in files), None)


def pytest_collection_modifyitems(config, items):
    root = config.rootpath
    for item in items:
        group = session_group(item.path.relative_to(root).as_posix()) if item.path.is_relative_to(root) else None
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """Under ``--dist loadgroup``: whole files per worker, as ``loadfile``, except that the
    files of one `SHARED_SESSION_GROUPS` group go to one worker together."""
    if config.getvalue("dist") != "loadgroup":
        return None
    from xdist.scheduler import LoadGroupScheduling

    class FileOrGroupScheduling(LoadGroupScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return schedule_scope(nodeid)

    return FileOrGroupScheduling(config, log)


def schedule_scope(nodeid: str) -> str:
    """The work unit of a test under `pytest_xdist_make_scheduler`: ``"@<group>"`` for a
    nodeid xdist suffixed with the name of a `SHARED_SESSION_GROUPS` group, else the test's
    file (an ``@`` of a test's own parameters is not a group's)."""
    base, _, group = nodeid.rpartition("@")
    if base and group in SHARED_SESSION_GROUPS:
        return "@" + group
    return nodeid.split("::", 1)[0]

