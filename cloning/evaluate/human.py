"""The Human Expert baseline: recorded evaluation runs of the console as `EpisodeResults`.

The paper's human expert drove 70 evaluation runs (over two weeks, to avoid fatigue)
against 500 simulated runs per controller (Section III). Here the expert's runs are the
console's ``--evaluation`` traces (`docs/console.md`): one Parquet file per finished run
in ``<out>/evaluation/``, one episode, instructor ``"human"``, ``stats.mode ==
"evaluation"``. `load_human_results` turns a folder of them into an `EpisodeResults`, so
they sit in the same tables, intervals and significance tests as the simulated ones.

Outcome of a run, from its status (success = ``solved``, as the console docs say):

=======================  ================
status                   outcome
=======================  ================
solved                   goal
failed:flipped           flipped
failed:left_corridor     left_corridor
failed:stuck             stuck (declared by the person, or reversing further needed)
failed:steps             budget
=======================  ================

If ``step_budget`` is given, a solved run that needed more actions than the simulated
controllers' budget counts as ``budget``, so every controller plays by one rule.
Unfinished runs (``incomplete``, or ``stats.complete`` false) are skipped and counted,
as are runs not recorded in evaluation mode (unless ``require_evaluation_mode=False``).
The harness's automatic no-progress rule does not apply to humans: the person declares
the robot stuck, as in the paper.
"""

from __future__ import annotations

import dataclasses
import glob
import os

import numpy as np

from cloning.evaluate.harness import SUCCESS, EpisodeOutcome, EpisodeResults

__all__ = ["HUMAN_NAME", "STATUS_OUTCOMES", "HumanRuns", "status_outcome", "load_human_results"]

HUMAN_NAME = "Human Expert"
STATUS_OUTCOMES = {
    "solved": SUCCESS,
    "failed:flipped": EpisodeOutcome.FLIPPED.label,
    "failed:left_corridor": EpisodeOutcome.LEFT_CORRIDOR.label,
    "failed:stuck": EpisodeOutcome.STUCK.label,
    "failed:steps": EpisodeOutcome.BUDGET.label,
}


@dataclasses.dataclass(frozen=True)
class HumanRuns:
    """Loaded human evaluation runs.

    Attributes:
      results: `EpisodeResults` (controller ``"Human Expert"``), one row per used run.
      files: (N,) source file of each row.
      terrain_ids: (N,) int terrain number of each run; seeds: (N,) console seed.
      terrain_specs: (N,) TerrainSpec JSON of each run (for `check_disjoint`).
      skipped: list of (file, reason) for runs that were not used.
    """

    results: EpisodeResults
    files: tuple
    terrain_ids: np.ndarray
    seeds: np.ndarray
    terrain_specs: tuple
    skipped: tuple

    def specs(self):
        """The runs' `emu_mjx.terrain.TerrainSpec`s (for `cloning.evaluate.harness.check_disjoint`)."""
        from emu_mjx import TerrainSpec

        return [TerrainSpec.from_json(s) for s in self.terrain_specs]


def status_outcome(status: str, steps: int, step_budget: int | None = None) -> str:
    """Outcome string ("goal" or one of FAILURES) of a finished run's status; ValueError otherwise."""
    if status not in STATUS_OUTCOMES:
        raise ValueError(f"status: expected one of {sorted(STATUS_OUTCOMES)}, got {status!r}")
    out = STATUS_OUTCOMES[status]
    if out == SUCCESS and step_budget is not None and steps > step_budget:
        return EpisodeOutcome.BUDGET.label
    return out


def _folder(path: str) -> str:
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise ValueError(f"human runs: {path!r} is not a folder (expected the console's <out>/evaluation/)")
    sub = os.path.join(path, "evaluation")
    if not glob.glob(os.path.join(path, "*.parquet")) and os.path.isdir(sub):
        return sub
    return path


def load_human_results(folder, *, step_budget: int | None = None, require_evaluation_mode: bool = True,
                       name: str = HUMAN_NAME) -> HumanRuns:
    """Read every ``*.parquet`` trace in ``folder`` (or ``folder/evaluation``) as the Human Expert.

    Args:
      folder: the console's evaluation folder, or its ``--out`` folder.
      step_budget: control cycles the simulated controllers get; a solved human run
        longer than this counts as "budget" (None: no limit).
      require_evaluation_mode: skip runs whose stats.mode is not "evaluation".
      name: controller name of the results.
    Returns `HumanRuns` (rows sorted by file name). Raises ValueError when no usable run
    is found, naming the folder and the skipped files' reasons.
    """
    from search.traces import read_traces, table_to_episodes

    d = _folder(folder)
    files = sorted(glob.glob(os.path.join(d, "*.parquet")))
    rows, skipped = [], []
    for f in files:
        try:
            eps = table_to_episodes(read_traces(f))
        except ValueError as e:
            skipped.append((f, f"unreadable trace: {e}"))
            continue
        for e in eps:
            st = e.stats or {}
            if e.instructor != "human":
                skipped.append((f, f"instructor {e.instructor!r}, not 'human'"))
            elif require_evaluation_mode and st.get("mode") != "evaluation":
                skipped.append((f, f"mode {st.get('mode')!r}, not 'evaluation'"))
            elif e.status == "incomplete" or st.get("complete") is False:
                skipped.append((f, "unfinished run"))
            elif e.status not in STATUS_OUTCOMES:
                skipped.append((f, f"unknown status {e.status!r}"))
            else:
                rows.append((f, e))
    if not rows:
        why = "; ".join(f"{os.path.basename(f)}: {r}" for f, r in skipped[:5]) or "no *.parquet files"
        raise ValueError(f"human runs: no finished human evaluation run in {d!r} ({why})")
    T = max(e.steps for _, e in rows)
    N = len(rows)
    poses = np.full((N, T + 1, 3), np.nan)
    actions = np.full((N, T), -1, np.int32)
    outcome, steps = [], np.zeros(N, np.int32)
    for n, (_, e) in enumerate(rows):
        S = e.steps
        if S:
            poses[n, :S] = e.pose
            poses[n, S] = e.next_pose[-1]
            actions[n, :S] = e.action
        elif "end_pose" in (e.stats or {}):
            poses[n, 0] = e.stats["end_pose"]
        steps[n] = S
        outcome.append(status_outcome(e.status, S, step_budget))
    res = EpisodeResults(name, np.array(outcome, dtype=str), steps, poses, actions)
    return HumanRuns(res, tuple(f for f, _ in rows), np.array([e.terrain_id for _, e in rows], np.int64),
                     np.array([e.seed for _, e in rows], np.int64), tuple(e.terrain_spec for _, e in rows),
                     tuple(skipped))
