"""What a person watching a run sees: run.log in the run folder (every `[emu]` line with its
UTC time; a second run on the folder appends after a header), progress bars that count
what a stage is made of (demonstration steps, finished episodes), and numbers written
for people (``11/20 (55 %)``, ``goal 2, stuck 1``, ``12,345``, ``3.2 s``)."""

import dataclasses
import datetime
import re

import numpy as np
import pytest
import tqdm

import emu_mjx
from cloning.app import runlog
from cloning.app.pipeline import run_pipeline
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.learn.dataset import read_dataset
from emu_mjx import build_terrain, flat_spec

STAMP = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ) (.*)$")


class _Bars(tqdm.tqdm):
    """tqdm that remembers every bar made, whether it was shown (tqdm's `close` sets
    ``disable``) and, per update, (n, the "goal" postfix)."""

    made: list = []

    def __init__(self, *args, **kwargs):
        self.seen, self.goal, self.shown = [], None, not kwargs.get("disable", False)
        super().__init__(*args, **kwargs)
        _Bars.made.append(self)

    def set_postfix(self, ordered_dict=None, refresh=True, **kwargs):
        self.goal = kwargs.get("goal", self.goal)
        super().set_postfix(ordered_dict, refresh, **kwargs)

    def update(self, n=1):
        out = super().update(n)
        self.seen.append((self.n, self.goal))
        return out


@pytest.fixture
def bars(monkeypatch):
    _Bars.made = []
    monkeypatch.setattr(tqdm, "tqdm", _Bars)
    return _Bars.made


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)


def _logged(text: str) -> list[tuple[datetime.datetime, str]]:
    """run.log's lines as (UTC time, the rest); every line must carry a time."""
    out = []
    for line in text.splitlines():
        m = STAMP.match(line)
        assert m, f"run.log line without a UTC time: {line!r}"
        out.append((datetime.datetime.strptime(m.group(1), "%Y-%m-%dT%H:%M:%SZ").replace(
            tzinfo=datetime.timezone.utc), m.group(2)))
    return out


def test_run_log_holds_every_line_and_a_second_run_appends(tmp_path, capsys, bars, tiny_run_config):
    """A fresh run of the tiny configuration (tests/cloning/app/conftest.py) in its own folder."""
    cfg = tiny_run_config
    n = cfg.eval_episodes
    t0 = _now()
    run_pipeline(cfg, str(tmp_path), progress=True)
    t1 = _now()
    printed = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[emu] ")]
    first = (tmp_path / "run.log").read_text()
    lines = _logged(first)
    assert lines[0][1].startswith("== run: ") and f"train_terrains={cfg.train_terrains}" in lines[0][1] \
        and f"eval_episodes={n}" in lines[0][1]
    assert [text for _, text in lines[1:]] == printed  # every printed line, in order, and nothing else
    assert all(t0 <= t <= t1 for t, _ in lines)
    for stage in ("1/5 ", "2/5 ", "3/5 ", "4/5 ", "5/5 ", "report: "):
        assert any(text.startswith(f"[emu] {stage}") for text in printed), stage
    goal_lines = [text for text in printed if "reached the goal" in text]
    assert len(goal_lines) == 3  # Always Forward, Default MDP, the clone
    assert all(re.search(rf": \d+/{n} \(\d+(\.\d)? %\) reached the goal; [a-z ]+ \d+(, [a-z ]+ \d+)* \(\d+\.\d s( for the 3 controllers together)?\)$", t)
               for t in goal_lines), goal_lines
    assert not [t for t in printed if "{" in t or re.search(r"\d\.\d{3,}", t)]  # no dict reprs, no raw floats
    # the bars: the dataset's over every demonstration step (each is a row), the evaluation's over episodes
    by_name = {b.desc: b for b in bars if b.shown}
    rows = read_dataset(str(tmp_path / "dataset.parquet")).num_rows
    assert by_name["dataset"].total == rows and by_name["dataset"].n == rows
    for name in ("Always Forward", "Default MDP", "Autonomous / Planes and Deviations / Robot Stuck"):
        assert (by_name[name].total, by_name[name].n) == (n, n), name

    run_pipeline(cfg, str(tmp_path), progress=False)
    printed = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[emu] ")]
    text = (tmp_path / "run.log").read_text()
    assert text.startswith(first)
    second = _logged(text[len(first):])
    assert second[0][1].startswith("== run: ") and [t for _, t in second[1:]] == printed
    assert sum(t.count("(finished before)") for _, t in second) == 1 + 3  # the dataset, then every controller


@dataclasses.dataclass(frozen=True)
class _FixedActions:
    """Robot i always takes action actions[i]."""

    actions: tuple
    name: str = "fixed actions"
    needs_frames: bool = False

    def reset(self, batch: int):
        return None

    def act(self, state, obs):
        return np.array(self.actions, np.int32), state


def test_evaluation_bar_counts_episodes_as_they_end(bars):
    """Five robots on flat ground end at different cycles (forward: goal; spins: stuck; a
    forward turn: out of the corridor; backward: the step budget): the bar's total is the
    episodes, it advances when each ends (successes so far as its postfix) and finishes at N."""
    backend = emu_mjx.make_backend("native", [build_terrain(flat_spec(length=3.1))])
    ctrl = _FixedActions((1, 3, 4, 6, 0))  # forward, spin left, spin right, backward, forward left
    r = run_episodes(ctrl, backend, [0] * 5, EpisodeConfig(step_budget=12, stuck_window=3), progress=True)
    assert len(set(r.outcome)) >= 3  # the episodes end in different ways, at different cycles
    (bar,) = [b for b in bars if b.desc == ctrl.name]
    ended = r.outcome != "budget"
    expected = [(int(np.sum(ended & (r.steps <= t))), int(np.sum((r.outcome == "goal") & (r.steps <= t))))
                for t in sorted(set(r.steps[ended].tolist()))]
    if not ended.all():
        expected.append((r.n, r.successes))  # the rest spent the budget
    assert bar.total == r.n and bar.n == r.n
    assert bar.seen == expected

    bars.clear()
    run_episodes(ctrl, backend, [0] * 5, EpisodeConfig(step_budget=1), progress=False)
    assert bars and not any(b.shown for b in bars)


def test_numbers_are_written_for_people():
    assert runlog.rate(11, 20) == "11/20 (55 %)"
    assert runlog.rate(1, 3) == "1/3 (33.3 %)"
    assert runlog.rate(2790, 5000) == "2,790/5,000 (55.8 %)"
    assert runlog.rate(0, 0) == "0/0 (no episodes)"
    assert runlog.outcomes({"goal": 2, "flipped": 0, "stuck": 1, "left_corridor": 3, "budget": 0}) == \
        "goal 2, stuck 1, left corridor 3"
    assert runlog.outcomes({"goal": 0}) == "none"
    assert runlog.count(1234567) == "1,234,567" and runlog.count(np.int64(4014)) == "4,014"
    assert runlog.count(None) == "None"
    assert runlog.seconds(3.21) == "3.2 s" and runlog.seconds(1234.56) == "1,234.6 s"


def test_lines_without_a_run_log_are_only_printed(tmp_path, capsys):
    runlog.log(None, "hello")
    assert capsys.readouterr().out == "[emu] hello\n"
    log = runlog.RunLog(str(tmp_path / "run.log"))
    runlog.log(type("R", (), {"log": log})(), "to the file")
    assert capsys.readouterr().out == "[emu] to the file\n"
    (line,) = _logged((tmp_path / "run.log").read_text())
    assert line[1] == "[emu] to the file"
