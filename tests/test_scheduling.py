"""`emu test`'s scheduling of the suite over pytest-xdist workers (tests/xdist_groups.py): whole
files per worker, and the files of a `SHARED_SESSION_GROUPS` group in one worker together."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from xdist_groups import SHARED_SESSION_GROUPS, schedule_scope, session_group

ROOT = Path(__file__).resolve().parents[1]


def test_every_grouped_file_exists_and_is_in_one_group():
    files = [f for group in SHARED_SESSION_GROUPS.values() for f in group]
    assert len(files) == len(set(files)), files
    assert [f for f in files if not (ROOT / f).is_file()] == []
    assert session_group("tests/cloning/evaluate/test_harness.py") == "jax_loop"
    assert session_group("tests/emu_mjx/test_files.py") is None


def test_a_grouped_test_is_its_groups_unit_and_every_other_test_its_files():
    assert schedule_scope("a/test_x.py::test_1@jax_loop") == "@jax_loop"
    assert schedule_scope("c/test_z.py::T::test_3[p]@jax_loop") == "@jax_loop"
    assert schedule_scope("b/test_y.py::test_2[p@q]") == "b/test_y.py"  # an @ of its own
    assert schedule_scope("d/test_w.py::T::test_4") == "d/test_w.py"


def test_two_workers_run_a_groups_files_in_one_process():
    """A real `--dist loadgroup` run (the flags `emu test` passes) of quick tests of two
    "jax_loop" files and two ungrouped files: the grouped ones share a worker."""
    pytest.importorskip("xdist")
    grouped = ["tests/cloning/evaluate/test_harness.py::test_wilson_interval_known_values",
               "tests/search/test_labels.py::test_label_keys_depend_on_terrain_and_cycle_only"]
    other = ["tests/emu_mjx/test_files.py", "tests/test_scheduling.py::test_every_grouped_file_exists_and_is_in_one_group"]
    r = subprocess.run([sys.executable, "-m", "pytest", "-n", "2", "--dist", "loadgroup", "-v", "-p", "no:cacheprovider",
                        *grouped, *other], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    worker = {m[2]: m[1] for m in re.finditer(r"\[(gw\d)\] \[\s*\d+%\] PASSED (\S+)", r.stdout)}
    assert len(worker) >= 4 and set(grouped) <= set(worker), r.stdout[-3000:]
    assert worker[grouped[0]] == worker[grouped[1]], worker
    files = {w for t, w in worker.items() if t.startswith(other[0])}  # plain loadgroup: one unit a test
    assert len([t for t in worker if t.startswith(other[0])]) >= 3 and len(files) == 1, worker
