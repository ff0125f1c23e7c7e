"""The `emu` command run in the test process: `run_cli(argv)` calls `cloning.app.cli.main`, the
function the `emu` console script and `python -m cloning.app.cli` call (argument parsing,
the one-line error path, exit status 2), without a fresh interpreter re-importing JAX and
MuJoCo (1-3 s of CPU a run on the 2-core CI).

What only a real process shows (the launchers, `sys.exit` of main's status, output of C
libraries at exit) is tested by a few subprocess tests (tests/cloning/app/test_cli.py:
`test_module_entry_points`, `test_console_script_is_installed`, `test_the_launcher_...`,
`test_emu_test_runs_the_suite_with_pytest_flags`, `test_config_reads_back_what_a_run_wrote`).

    from cli_helpers import run_cli           # tests/ is on sys.path (tests/conftest.py's folder)
    r = run_cli(["drive", "--terrains", "-1"], cwd=tmp_path)
    assert r.code == 2 and len(r.err_lines) == 1 and "--terrains" in r.err_lines[0]
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import sys
import tempfile
import threading
import traceback
import warnings

__all__ = ["CliResult", "run_cli"]

TRACEBACK = "Traceback (most recent call last)"


@dataclasses.dataclass(frozen=True)
class CliResult:
    """One `emu` run: its exit status (what the process would exit with), and all it wrote
    to stdout and stderr (Python's streams and file descriptors 1 and 2 alike)."""

    code: int
    out: str
    err: str

    @property
    def err_lines(self) -> list[str]:
        """stderr's non-empty lines (a refusal is exactly one)."""
        return [line for line in self.err.splitlines() if line.strip()]


def _state() -> dict:
    """What an in-process run must leave as it found it: the process-wide settings a
    command could change for the tests after it."""
    import jax

    loggers = {"": logging.getLogger()} | {n: lg for n, lg in logging.Logger.manager.loggerDict.items()
                                           if isinstance(lg, logging.Logger)}
    state = {"cwd": os.getcwd(), "os.environ": dict(os.environ), "sys.path": list(sys.path),
             "sys.argv": list(sys.argv), "jax.config": dict(jax.config.values),
             "logging": {n: (lg.level, tuple(lg.handlers), lg.propagate, lg.disabled) for n, lg in loggers.items()},
             "logging.disable": logging.root.manager.disable,
             "signals": {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM)},
             "threads": {t for t in threading.enumerate() if not t.daemon}}
    if "tqdm" in sys.modules:  # an unclosed bar keeps writing (and holds the captured stream)
        state["open tqdm bars"] = len(sys.modules["tqdm"].tqdm._instances)
    return state


def _leaks(before: dict, after: dict) -> list[str]:
    """The settings that differ; loggers first made during the run (a lazy import) count only
    where they got a handler that writes (one made now would write to the captured streams)."""
    leaks = []
    for key in before.keys() | after.keys():
        a, b = before.get(key), after.get(key)
        if key == "logging":  # a library's own logger, made on its import with a NullHandler: its own business
            b = {n: v for n, v in b.items()
                 if n in a or any(not isinstance(h, logging.NullHandler) for h in v[1])}
        if key == "threads":  # a real process waits for these before it exits
            for t in b - a:
                t.join(timeout=60)
            b, a = {t for t in b - a if t.is_alive()}, set()
        if a != b:
            if isinstance(a, dict) and isinstance(b, dict):
                diff = {k: (a.get(k), b.get(k)) for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
                leaks.append(f"{key}: {diff}")
            else:
                leaks.append(f"{key}: {a!r} -> {b!r}")
    return leaks


@contextlib.contextmanager
def _captured():
    """stdout and stderr into two temporary files while inside: file descriptors 1 and 2
    (C libraries) and `sys.stdout` / `sys.stderr` (Python), as a process's pipes would
    take them; yields a function that returns (out, err) once the block is left."""
    files = [tempfile.TemporaryFile(), tempfile.TemporaryFile()]
    saved_fds, saved_streams = [os.dup(1), os.dup(2)], (sys.stdout, sys.stderr)
    streams = [open(os.dup(f.fileno()), "w", encoding="utf-8", errors="backslashreplace", buffering=1)
               for f in files]
    texts = []
    try:
        for s in saved_streams:
            s.flush()
        os.dup2(files[0].fileno(), 1)
        os.dup2(files[1].fileno(), 2)
        sys.stdout, sys.stderr = streams
        yield lambda: tuple(texts)
    finally:
        for s in streams:
            s.flush()
        sys.stdout, sys.stderr = saved_streams
        for fd, saved in zip((1, 2), saved_fds):
            os.dup2(saved, fd)
            os.close(saved)
        for s, f in zip(streams, files):
            s.close()
            f.seek(0)
            texts.append(f.read().decode("utf-8", "backslashreplace"))
            f.close()


# Python's own warning filters (docs.python.org/3/library/warnings.html, "Default Warning
# Filter"): what a fresh `emu` process starts with, in place of pytest's
DEFAULT_FILTERS = (("default", DeprecationWarning, "__main__"), ("ignore", DeprecationWarning, None),
                   ("ignore", PendingDeprecationWarning, None), ("ignore", ImportWarning, None),
                   ("ignore", ResourceWarning, None))


def _python_warnings() -> None:
    """Inside `warnings.catch_warnings`: warnings shown on stderr under Python's default
    filters, as in a fresh process (pytest would record them out of sight instead)."""
    warnings.resetwarnings()
    for action, category, module in reversed(DEFAULT_FILTERS):
        warnings.filterwarnings(action, category=category, module=module or "")

    def show(message, category, filename, lineno, file=None, line=None):
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))

    warnings.showwarning = show


def _exit_status(e: SystemExit) -> int:
    """The status a process ends with on ``raise SystemExit(code)`` (None: 0; a message: 1,
    printed to stderr)."""
    if e.code is None:
        return 0
    if isinstance(e.code, int):
        return e.code
    print(e.code, file=sys.stderr)
    return 1


def run_cli(argv: list[str], cwd: str | os.PathLike | None = None) -> CliResult:
    """Run ``emu ARGV...`` in this process through `cloning.app.cli.main`, in folder ``cwd``
    (default: the current one). Fails the test (AssertionError) where the real command
    would print a traceback (an exception out of main, or "Traceback" in its output), and
    where the run left process-wide state changed (the working folder, os.environ, sys.path,
    jax.config, logging handlers, signal handlers, an open progress bar, a live thread);
    either way the process is left as it was found (what can be put back, is)."""
    from cloning.app.cli import main

    argv = [os.fspath(a) for a in argv]
    before = _state()
    crash, start = None, before["cwd"]
    with warnings.catch_warnings(), _captured() as texts:  # a run's warning filters stay inside the run
        _python_warnings()
        try:
            if cwd is not None:
                os.chdir(cwd)
            start = os.getcwd()
            code = main(argv)
            code = 0 if code is None else int(code)
        except SystemExit as e:  # argparse: -h, --version, a usage error
            code = _exit_status(e)
        except Exception:  # the real command would print this and exit 1
            crash = traceback.format_exc()
            code = 1
        finally:
            left = os.getcwd()
            os.chdir(before["cwd"])
    out, err = texts()
    after = _state()
    leaks = _leaks(before, after) + ([f"cwd: {start!r} -> {left!r}"] if left != start else [])
    _restore(before, after)
    shown = f"emu {' '.join(argv)}"
    if crash is not None:
        raise AssertionError(f"{shown}: a traceback, not a one-line error:\n{crash}\nstderr:\n{err}")
    if TRACEBACK in out or TRACEBACK in err:
        raise AssertionError(f"{shown}: printed a traceback (exit status {code}):\nstdout:\n{out}\nstderr:\n{err}")
    if leaks:
        raise AssertionError(f"{shown}: left process-wide state changed (put back now): " + "; ".join(leaks))
    return CliResult(code, out, err)


def _restore(before: dict, after: dict) -> None:
    """Put back what `_leaks` can find changed (threads and progress bars cannot be: they fail the test)."""
    import jax

    if after["os.environ"] != before["os.environ"]:
        os.environ.clear()
        os.environ.update(before["os.environ"])
    sys.path[:], sys.argv[:] = before["sys.path"], before["sys.argv"]
    for name, value in before["jax.config"].items():
        if jax.config.values.get(name) != value:
            jax.config.update(name, value)
    for name in after["logging"].keys() - before["logging"].keys():  # made during the run: writers go
        lg = logging.getLogger(name)
        lg.handlers[:] = [h for h in lg.handlers if isinstance(h, logging.NullHandler)]
    for name, (level, handlers, propagate, disabled) in before["logging"].items():
        lg = logging.getLogger(name or None)
        lg.setLevel(level)
        lg.handlers[:] = handlers
        lg.propagate, lg.disabled = propagate, disabled
    logging.disable(before["logging.disable"])
    for s, handler in before["signals"].items():
        if signal.getsignal(s) is not handler and handler is not None:
            signal.signal(s, handler)
