"""A run's log: the ``[emu]`` lines of `emu pipeline` / `emu dagger`, printed and appended to
``out_dir/run.log`` with a UTC timestamp each, and the numbers in them written for people.

`RunLog` is one run's log (it holds only the file's path; nothing process-wide, no
`logging` configuration). `log(run, msg)` writes through the run's `RunLog` when it has
one (`cloning.app.run.Run.log`) and only prints otherwise. A new run on the same folder appends
to the same file after a header line (`RunLog.header`).

The formatters: `rate` (``11/20 (55 %)``), `outcomes` (``goal 2, stuck 1, left corridor 3``,
non-zero only), `seconds` (one decimal) and `count` (thousands separators).
"""

from __future__ import annotations

import dataclasses
import datetime
import numbers
import os

__all__ = ["RunLog", "count", "log", "outcomes", "rate", "seconds"]


def _utc_now() -> str:
    """The current UTC time, ISO 8601 to the second: ``2025-01-31T12:00:00Z``."""
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclasses.dataclass(frozen=True)
class RunLog:
    """The log of one run: ``[emu]`` lines printed and appended to `path` (``<UTC time> [emu] ...``).

    Each line is one ``write`` on a file opened for appending, so a killed run leaves
    whole lines and a run started again on the same folder appends after them."""

    path: str

    def _append(self, line: str) -> None:
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(f"{_utc_now()} {line}\n")

    def header(self, text: str) -> None:
        """Start a run in the file (not printed): ``<UTC time> == <text>``."""
        self._append(f"== {text}")

    def __call__(self, msg: str) -> None:
        """Print ``[emu] msg`` and append it to the file."""
        line = f"[emu] {msg}"
        print(line, flush=True)
        self._append(line)


def log(run, msg: str) -> None:
    """``[emu] msg`` through `run`'s `RunLog` (its ``log`` attribute), or only printed
    when `run` is None or has none."""
    write = getattr(run, "log", None)
    if write is None:
        print(f"[emu] {msg}", flush=True)
    else:
        write(msg)


def count(x) -> str:
    """An integer with thousands separators (``12,345``); anything else as `str` (None stays "None")."""
    return f"{x:,}" if isinstance(x, numbers.Integral) and not isinstance(x, bool) else str(x)


def rate(successes: int, n: int) -> str:
    """A success rate as ``11/20 (55 %)`` (percent to one decimal, trailing zero dropped:
    ``1/3 (33.3 %)``); ``0/0 (no episodes)`` for none."""
    if not n:
        return f"{count(successes)}/0 (no episodes)"
    pct = f"{100.0 * successes / n:.1f}".removesuffix(".0")
    return f"{count(successes)}/{count(n)} ({pct} %)"


def outcomes(counts: dict) -> str:
    """Outcome counts as ``goal 2, stuck 1, left corridor 3``: the non-zero ones in the
    dict's order, underscores as spaces; ``none`` when all are zero."""
    parts = [f"{str(k).replace('_', ' ')} {count(int(v))}" for k, v in counts.items() if v]
    return ", ".join(parts) or "none"


def seconds(s: float) -> str:
    """A duration in seconds to one decimal: ``3.2 s``, ``1,234.5 s``."""
    return f"{s:,.1f} s"
