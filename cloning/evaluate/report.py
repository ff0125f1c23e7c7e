"""The evaluation report: tables, a Fig. 4-like chart, failures, rules, config, recordings.

`write_report(results, out_dir, config, rules_text, recordings)` writes into ``out_dir``:

=====================  ===============================================================
file                   content
=====================  ===============================================================
summary.md             per controller: n, successes, success rate with its 95 % Wilson
                       interval, failures (flipped / stuck / left corridor / budget);
                       two-sided Fisher exact p-values of every controller against
                       each baseline; the figures; the rules; the files' list
results.json           the same numbers, machine-readable
success_rate.png       bar chart like the paper's Fig. 4: success rate with interval
                       error bars, baselines grouped left, learned controllers right;
                       bars of another number of episodes than most hatched
failures.png           stacked bars: the share of each outcome per controller, with n
learning_curve.png     success against training examples with intervals, when a tree
                       was evaluated at several sizes (the size-selection stage)
dagger.png             success by DAgger iteration (with DAgger curves)
rules/<name>.txt       the learned trees' rules (text given by the caller)
config.json            the exact configuration and seeds (given by the caller)
recordings/<name>.rrd  rerun recordings of a few episodes (`pick_recordings`: a success
                       and a failure per controller) with their viewer layout: terrain,
                       the robot's full attitude and track on one timeline ``step``, the
                       action and outcome, a cloned controller's sensor views and
                       features (`resimulate`); older .rrd files in recordings/ are
                       removed; skipped with one warning without rerun-sdk
=====================  ===============================================================

Every file is written to a temporary name in its folder, then renamed (`emu_mjx.files`),
so a reader never sees a half-written file. The report holds no wall-clock time or
host name: the same results and configuration give byte-identical tables and JSON.
Matplotlib (Agg) and rerun-sdk are imported inside the functions that use them.

The parts live in their own modules: the numbers and markdown in `cloning.evaluate.tables`,
the figures in `cloning.evaluate.charts`, the recordings in `cloning.evaluate.recordings`;
this module writes the folder (`write_report`) and re-exports their names it always had.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from typing import Mapping, Sequence

import numpy as np

from cloning.evaluate.charts import dagger_chart, failure_chart, learning_curve_chart, success_chart
from cloning.evaluate.harness import EpisodeResults
from cloning.evaluate.recordings import (
    Recording,
    Replay,
    Resimulated,
    pick_recordings,
    record_episode,
    recordings_markdown,
    rerun_version,
    resimulate,
)
from cloning.evaluate.tables import (
    BASELINES,
    answer_lines,
    dagger_rows,
    learning_curve_rows,
    selection_curves,
    several_sizes,
    significance,
    slug,
    stuck_rule_rows,
    summary_markdown,
    summary_rows,
)
from emu_mjx.files import atomic_write

# The report's surface: `write_report`, and the names of `tables`, `charts` and
# `recordings` that callers have always imported from here.
__all__ = [
    "BASELINES",
    "Recording",
    "summary_rows",
    "significance",
    "summary_markdown",
    "answer_lines",
    "success_chart",
    "failure_chart",
    "learning_curve_chart",
    "selection_curves",
    "Replay",
    "Resimulated",
    "resimulate",
    "record_episode",
    "pick_recordings",
    "write_report",
]


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"config: value of type {type(o).__name__} is not JSON-serialisable")


def _package_rows(rows: Sequence[dict]) -> list[dict]:
    """The package rows as results.json lists them (no provenance: it is in each package)."""
    return [{k: v for k, v in r.items() if k != "provenance"} for r in rows]


def _dumps(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=True, default=_json_default, allow_nan=False) + "\n"


def write_report(results: Mapping[str, EpisodeResults], out_dir: str, config: dict,
                 rules_text: Mapping[str, str] | None = None, recordings: Sequence[Recording] | None = None, *,
                 baselines: Sequence[str] | None = None, title: str = "Evaluation report", note: str = "",
                 dagger: Mapping[str, Sequence[dict]] | None = None,
                 learning_curve: Mapping[str, Sequence[dict]] | None = None,
                 packages: Sequence[dict] | None = None) -> dict:
    """Write the report folder (see the module docstring).

    Args:
      results: controller name -> `EpisodeResults`, in the order learned controllers
        should appear (baselines are put first, see `BASELINES`).
      out_dir: the report folder (created).
      config: the exact configuration and seeds (JSON-able: numbers, strings, lists,
        dicts, numpy scalars/arrays, dataclasses).
      rules_text: controller name -> its rules as text (e.g. the J48 tree), or None.
      recordings: episodes to record as .rrd, or None.
      baselines: names to group as baselines (default: those of `BASELINES` present).
      title, note: the markdown's title and an optional paragraph under it.
      dagger: DAgger curves (see `dagger_rows`), or None.
      learning_curve: tree label -> [{"examples", "successes", "n"}] on the selection
        terrains (`selection_curves`), or None; with several sizes of one tree the report
        has a learning-curve section and figure (learning_curve.png).
      packages: rows of the package folders (`tables.packages_markdown`), or None.
    Returns {"summary", "results", "config", "success_chart", "failure_chart",
    ["learning_curve", "dagger_chart",] "rules": [...], "recordings": [...]}: the written paths.
    """
    rows = summary_rows(results, baselines)
    tests = significance(results, baselines)
    stuck_rows = stuck_rule_rows(results)
    drows = dagger_rows(results, dagger or {})
    crows = learning_curve_rows(learning_curve or {})
    try:
        config_text = _dumps(config)
    except (TypeError, ValueError) as e:
        raise ValueError(f"config: expected JSON-able values: {e}") from e
    os.makedirs(out_dir, exist_ok=True)
    paths: dict = {"rules": [], "recordings": []}
    paths["config"] = atomic_write(os.path.join(out_dir, "config.json"), config_text)
    numbers = {"controllers": rows, "significance": tests, "robot_stuck": stuck_rows, "dagger": drows,
               "learning_curve": crows, **({"packages": _package_rows(packages)} if packages else {})}
    paths["results"] = atomic_write(os.path.join(out_dir, "results.json"), _dumps(numbers))
    paths["success_chart"] = success_chart(rows, os.path.join(out_dir, "success_rate.png"))
    paths["failure_chart"] = failure_chart(rows, os.path.join(out_dir, "failures.png"))
    if drows:
        base = {r["name"]: (r["rate"], r["n"]) for r in rows if r["group"] == "baseline" and r["name"] in BASELINES}
        paths["dagger_chart"] = dagger_chart(drows, os.path.join(out_dir, "dagger.png"), base)
    if several_sizes(crows):
        paths["learning_curve"] = learning_curve_chart(crows, os.path.join(out_dir, "learning_curve.png"))
    for name, text in (rules_text or {}).items():
        paths["rules"].append(atomic_write(os.path.join(out_dir, "rules", f"{slug(name)}.txt"), text))
    version = rerun_version() if recordings else None
    wanted = len(recordings or ())
    if recordings and version is None:
        warnings.warn("report: rerun-sdk is not installed, so no .rrd recordings are written "
                      "(pip install 'emu-stepfield[vis]')", stacklevel=2)
        recordings = ()
    seen: dict = {}
    for rec in recordings or ():
        stem = slug(rec.name)
        seen[stem] = seen.get(stem, 0) + 1
        if seen[stem] > 1:
            stem = f"{stem}_{seen[stem]}"
        paths["recordings"].append(record_episode(os.path.join(out_dir, "recordings", f"{stem}.rrd"), rec))
    rec_dir = os.path.join(out_dir, "recordings")
    if os.path.isdir(rec_dir):  # recordings of an earlier report in this folder are stale
        keep = {os.path.abspath(p) for p in paths["recordings"]}
        for f in os.listdir(rec_dir):
            if f.endswith(".rrd") and os.path.abspath(os.path.join(rec_dir, f)) not in keep:
                os.remove(os.path.join(rec_dir, f))
    files = sorted(os.path.relpath(p, out_dir) for p in
                   [paths["config"], paths["results"], paths["success_chart"], paths["failure_chart"],
                    *([paths["dagger_chart"]] if drows else []),
                    *([paths["learning_curve"]] if "learning_curve" in paths else []),
                    *paths["rules"], *paths["recordings"]])
    md = summary_markdown(rows, tests, rules=rules_text, files=["summary.md", *files], title=title, note=note,
                          stuck_rows=stuck_rows, dagger_rows=drows, curve_rows=crows,
                          recordings=recordings_markdown(paths["recordings"], out_dir, version, wanted),
                          packages=packages or ())
    paths["summary"] = atomic_write(os.path.join(out_dir, "summary.md"), md)
    return paths
