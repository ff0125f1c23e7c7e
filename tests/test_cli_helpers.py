"""`run_cli` (tests/cli_helpers.py), the `emu` command in the test process: it reports what
a real process would show (exit status, both streams at the file-descriptor level, warnings,
a traceback) and fails on what only an in-process run could hide (state left changed). Each
check is shown to fire on a planted fault: a command (`emu actions`'s runner, replaced) that
crashes, writes, warns or changes process-wide state."""

import logging
import os
import sys
import warnings

import pytest
from cli_helpers import run_cli

import cloning.app.cli as cli


def _plant(monkeypatch, run):
    """`emu actions` runs ``run(args)`` instead (the tree is built at each `main` call)."""
    monkeypatch.setattr(cli, "run_actions", run)


def test_status_and_both_streams_as_a_process_has_them(monkeypatch, tmp_path):
    def run(args):
        print("python out")
        os.write(1, b"c out\n")  # a C library's write to file descriptor 1
        print("python err", file=sys.stderr)
        os.write(2, b"c err\n")
        warnings.warn("shown on stderr, as in a fresh process", UserWarning)
        return 3

    _plant(monkeypatch, run)
    r = run_cli(["actions"], cwd=tmp_path)
    assert r.code == 3 and r.out.splitlines() == ["python out", "c out"]
    assert r.err_lines[:2] == ["python err", "c err"] and "UserWarning: shown on stderr" in r.err
    usage = run_cli(["actions", "--runs", "x"])  # argparse's SystemExit(2): the one-line error
    assert usage.code == 2 and usage.err_lines == [
        "emu actions: error: argument --runs: invalid int value: 'x' (see emu actions -h)"]
    assert run_cli(["--version"]).code == 0 and run_cli(["--version"]).out.startswith("emu ")


def test_a_traceback_fails_the_test(monkeypatch):
    _plant(monkeypatch, lambda args: 1 / 0)  # the real command: a traceback, exit status 1
    with pytest.raises(AssertionError, match=r"(?s)a traceback, not a one-line error.*ZeroDivisionError"):
        run_cli(["actions"])

    def printed(args):  # caught, but printed as a real process would show it
        print("Traceback (most recent call last):\n  ...", file=sys.stderr)
        return 2

    _plant(monkeypatch, printed)
    with pytest.raises(AssertionError, match="printed a traceback"):
        run_cli(["actions"])


def test_state_left_changed_fails_the_test_and_is_put_back(monkeypatch, tmp_path):
    import jax

    cwd, env, handlers = os.getcwd(), dict(os.environ), list(logging.getLogger().handlers)
    x64 = jax.config.values["jax_enable_x64"]

    def leaky(args):
        os.environ["EMU_PLANTED"] = "1"
        os.chdir(tmp_path)
        logging.getLogger().addHandler(logging.StreamHandler())  # bound to the captured stderr
        jax.config.update("jax_enable_x64", not x64)
        return 0

    _plant(monkeypatch, leaky)
    with pytest.raises(AssertionError, match="left process-wide state changed") as e:
        run_cli(["actions"])
    for what in ("cwd", "os.environ", "logging", "jax.config"):
        assert what in str(e.value), what
    assert (os.getcwd(), dict(os.environ), logging.getLogger().handlers) == (cwd, env, handlers)
    assert jax.config.values["jax_enable_x64"] == x64
