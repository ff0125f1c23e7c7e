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
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import warnings
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from cloning.core import features as F
from cloning.core import world_model as W
from cloning.core.stuck import StuckParams
from cloning.evaluate.harness import FAILURES, SUCCESS, EpisodeConfig, EpisodeOutcome, EpisodeResults
from cloning.evaluate.stats import compare_success, fisher_p, wilson_interval
from cloning.evaluate.views import drive_blueprint, log_features, log_robot, log_sensors, terrain_boxes, yaw_matrix
from emu_mjx.files import atomic_target, atomic_write
from emu_mjx.sensors import wrap_angle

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

# Baseline controllers (paper Section III), in the order the chart shows them; the
# oracle is ours (an upper bound, see search/oracle.py).
BASELINES = ("Always Forward", "Default MDP", "Human Expert", "A* Oracle")
_E = EpisodeOutcome
FAILURE_LABELS = {_E.FLIPPED.label: "flipped", _E.STUCK.label: "stuck", _E.LEFT_CORRIDOR.label: "left corridor",
                  _E.BUDGET.label: "step budget"}
_COLOURS = {SUCCESS: "#4c9a2a", _E.FLIPPED.label: "#c0392b", _E.STUCK.label: "#e67e22",
            _E.LEFT_CORRIDOR.label: "#8e44ad", _E.BUDGET.label: "#7f8c8d"}


# --------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------


def _write_text(path: str, text: str) -> str:
    return atomic_write(path, text)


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


def _dumps(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=True, default=_json_default, allow_nan=False) + "\n"


def slug(name: str) -> str:
    """File-name form of a controller name ("Default MDP" -> "default_mdp")."""
    s = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")
    return s or "controller"


# --------------------------------------------------------------------------------------
# Numbers
# --------------------------------------------------------------------------------------


def _order(results: Mapping[str, EpisodeResults], baselines: Sequence[str] | None) -> tuple[list, list]:
    """(baseline names, learned names) present in results: baselines in BASELINES order
    (or the given order), learned controllers in the dict's order."""
    if baselines is None:
        base = [b for b in BASELINES if b in results]
    else:
        missing = [b for b in baselines if b not in results]
        if missing:
            raise ValueError(f"baselines: {missing} not among the results' controllers {list(results)}")
        base = list(baselines)
    return base, [n for n in results if n not in base]


def _check_results(results: Mapping[str, EpisodeResults]) -> None:
    if not results:
        raise ValueError("results: expected at least one controller's EpisodeResults, got none")
    for name, r in results.items():
        if not isinstance(r, EpisodeResults):
            raise ValueError(f"results[{name!r}]: expected EpisodeResults, got {type(r).__name__}")
        bad = set(np.asarray(r.outcome).tolist()) - {SUCCESS, *FAILURES}
        if bad:
            raise ValueError(f"results[{name!r}].outcome: unknown outcomes {sorted(bad)}")


def summary_rows(results: Mapping[str, EpisodeResults], baselines: Sequence[str] | None = None) -> list[dict]:
    """One dict per controller (baselines first): name, group ("baseline"/"learned"), n,
    successes, rate, ci_low, ci_high (95 % Wilson), a count per outcome, and
    mean_steps_success (control cycles of the successful episodes; None if none)."""
    _check_results(results)
    base, learned = _order(results, baselines)
    rows = []
    for name in base + learned:
        r = results[name]
        lo, hi = wilson_interval(r.successes, r.n)
        ok = np.asarray(r.outcome) == SUCCESS
        rows.append({"name": name, "group": "baseline" if name in base else "learned", "n": r.n,
                     "successes": r.successes, "rate": r.successes / r.n if r.n else 0.0,
                     "ci_low": lo, "ci_high": hi, **r.breakdown(),
                     "mean_steps_success": float(np.mean(np.asarray(r.steps)[ok])) if ok.any() else None})
    return rows


def significance(results: Mapping[str, EpisodeResults], baselines: Sequence[str] | None = None) -> list[dict]:
    """Two-sided Fisher exact tests of every controller against every baseline (not itself):
    dicts a, b (the baseline), rate_a, rate_b, p_value."""
    _check_results(results)
    base, learned = _order(results, baselines)
    return [compare_success(results[a], results[b]) for a in base + learned for b in base if a != b]


# --------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def answer_lines(rows: list[dict], tests: list[dict], alpha: float = 0.05) -> list[str]:
    """The paper's question, answered from `summary_rows` and `significance`: does the best
    learned controller beat each baseline (two-sided Fisher p < alpha), and how far is it
    from the instructor (the A* oracle)? [] without a learned controller or a baseline."""
    learned = [r for r in rows if r["group"] == "learned"]
    base = [r for r in rows if r["group"] == "baseline"]
    if not learned or not base:
        return []
    cell = {(t["a"], t["b"]): t for t in tests}
    best = max(learned, key=lambda r: (r["rate"], r["n"]))
    lines = [f"Best learned controller: **{best['name']}**, {best['successes']}/{best['n']} "
             f"({_pct(best['rate'])}). Against each baseline (two-sided Fisher exact test, alpha = {alpha}):", ""]
    for b in base:
        t = cell.get((best["name"], b["name"]))
        if t is None:
            continue
        diff = 100 * (best["rate"] - b["rate"])
        if t["p_value"] < alpha:
            verdict = "beats it" if diff > 0 else "is beaten by it"
        else:
            verdict = "cannot be told apart from it at this size"
        wins = sum(1 for r in learned if (t2 := cell.get((r["name"], b["name"]))) is not None
                   and t2["p_value"] < alpha and t2["rate_a"] > t2["rate_b"])
        p = _p(t["p_value"])
        lines.append(f"- vs {b['name']} ({b['successes']}/{b['n']}, {_pct(b['rate'])}): {diff:+.1f} points, "
                     f"p {p if p.startswith('<') else '= ' + p}: {verdict}. "
                     f"Learned controllers that beat it: {wins} of {len(learned)}.")
    if not any(b["name"] == "A* Oracle" for b in base):
        lines += ["", "How close to the instructor: not measured (no A* oracle episodes in this run)."]
    elif any(b["name"] == "A* Oracle" and b["n"] != best["n"] for b in base):
        lines += ["", "The A* oracle ran fewer episodes (the first terrains of the same held-out set), so "
                  "its comparison rests on its own, smaller sample."]
    return lines


RULE_ON, RULE_OFF = " / Robot Stuck", " / no Robot Stuck"


def rule_changes(r: EpisodeResults, radius: float = StuckParams().radius,
                 heading_tol_deg: float = StuckParams().heading_tol_deg) -> tuple[int, int, int] | None:
    """(decisions, decisions where the Robot Stuck rule changed the action, of those the ones
    after which the robot moved: at least ``radius`` m or ``heading_tol_deg`` deg, the
    rule's own test of "another position"). None without `EpisodeResults.plain_actions`."""
    if r.plain_actions is None:
        return None
    taken = (r.actions >= 0) & (r.plain_actions >= 0)
    changed = taken & (r.actions != r.plain_actions)
    d = r.poses[:, 1:] - r.poses[:, :-1]
    turned = np.abs(wrap_angle(d[..., 2]))
    moved = (np.hypot(d[..., 0], d[..., 1]) >= radius) | (turned >= np.radians(heading_tol_deg))
    return int(taken.sum()), int(changed.sum()), int((changed & moved).sum())


def stuck_rule_rows(results: Mapping[str, EpisodeResults], radius: float = StuckParams().radius,
                    heading_tol_deg: float = StuckParams().heading_tol_deg) -> list[dict]:
    """The paper's comparison of each cloned tree with and without its Robot Stuck rule
    (controllers named "<tree> / no Robot Stuck" and "<tree> / Robot Stuck", or just
    "<tree>" for a controller that ships with the rule, as the DAgger iterations do):
    success and stuck episodes of both with two-sided Fisher tests, and how often the rule
    changed the action (`rule_changes`; ``radius`` m and ``heading_tol_deg`` as the rule's
    StuckParams)."""
    rows = []
    for name, off in results.items():
        tree = name[: -len(RULE_OFF)] if name.endswith(RULE_OFF) else None
        on = None if tree is None else results.get(tree + RULE_ON, results.get(tree))
        if on is None:
            continue
        k_on, k_off = int(np.sum(on.outcome == _E.STUCK.label)), int(np.sum(off.outcome == _E.STUCK.label))
        changes = rule_changes(on, radius, heading_tol_deg)
        rows.append({"tree": tree, "n_with": on.n, "n_without": off.n,
                     "success_with": on.successes, "success_without": off.successes,
                     "p_success": fisher_p(on.successes, on.n, off.successes, off.n),
                     "stuck_with": k_on, "stuck_without": k_off, "p_stuck": fisher_p(k_on, on.n, k_off, off.n),
                     "decisions": None if changes is None else changes[0],
                     "changed": None if changes is None else changes[1],
                     "changed_and_moved": None if changes is None else changes[2]})
    return rows


def stuck_rule_markdown(rows: list[dict]) -> list[str]:
    """The report's section on the Robot Stuck rule from `stuck_rule_rows` ([] without pairs)."""
    if not rows:
        return []
    out = ["", "## The Robot Stuck rule", "",
           "Each cloned tree with its Robot Stuck rule and without it, on the same terrains (two-sided "
           "Fisher exact tests). *Changed*: decisions where the rule took another action than the tree's "
           "most likely one; *moved*: of those, the ones after which the robot left its position (the "
           "rule's radius or heading tolerance).", "",
           "| tree | success with / without | p | stuck with / without | p | changed (of decisions) | moved |",
           "|---|---|---:|---|---:|---|---:|"]
    for r in rows:
        ch = "-" if r["changed"] is None else f"{r['changed']} (of {r['decisions']})"
        mv = "-" if r["changed_and_moved"] is None else str(r["changed_and_moved"])
        out.append(f"| {r['tree']} | {r['success_with']}/{r['n_with']} / {r['success_without']}/{r['n_without']} | "
                   f"{_p(r['p_success'])} | {r['stuck_with']} / {r['stuck_without']} | {_p(r['p_stuck'])} | "
                   f"{ch} | {mv} |")
    return out


def summary_markdown(rows: list[dict], tests: list[dict], *, rules: Mapping[str, str] | None = None,
                     files: Sequence[str] = (), title: str = "Evaluation report", note: str = "",
                     stuck_rows: Sequence[dict] = (), dagger_rows: Sequence[dict] = (),
                     curve_rows: Sequence[dict] = (), recordings: Sequence[str] = ()) -> str:
    """The report's markdown text from `summary_rows`, `significance`, `stuck_rule_rows`,
    `dagger_rows`, `learning_curve_rows` and the lines of `recordings_markdown`."""
    out = [f"# {title}", ""]
    if note:
        out += [note, ""]
    out += ["## Success rate (95 % Wilson interval) and failures", "",
            "| controller | group | n | successes | success rate | 95 % interval | flipped | stuck | "
            "left corridor | step budget | mean steps (successes) |",
            "|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        ms = "-" if r["mean_steps_success"] is None else f"{r['mean_steps_success']:.1f}"
        out.append(f"| {r['name']} | {r['group']} | {r['n']} | {r['successes']} | {_pct(r['rate'])} | "
                   f"{_pct(r['ci_low'])} - {_pct(r['ci_high'])} | {r['flipped']} | {r['stuck']} | "
                   f"{r['left_corridor']} | {r['budget']} | {ms} |")
    base = [r["name"] for r in rows if r["group"] == "baseline"]
    if base and len(rows) > 1:
        out += ["", "## Significance against each baseline", "",
                "Two-sided Fisher exact test of equal success rates; each cell: p-value, and whether "
                "the row's rate is higher (+) or lower (-) than the column's. Not corrected for "
                "multiple comparisons.", "",
                "| controller | " + " | ".join(f"vs {b}" for b in base) + " |",
                "|---|" + "---|" * len(base)]
        cell = {(t["a"], t["b"]): t for t in tests}
        for r in rows:
            cs = []
            for b in base:
                t = cell.get((r["name"], b))
                if t is None:
                    cs.append("-")
                else:
                    sign = "+" if t["rate_a"] > t["rate_b"] else ("-" if t["rate_a"] < t["rate_b"] else "=")
                    cs.append(f"{_p(t['p_value'])} ({sign})")
            out.append(f"| {r['name']} | " + " | ".join(cs) + " |")
    answer = answer_lines(rows, tests)
    if answer:
        out += ["", "## Does the cloned controller beat the baselines?", ""] + answer
    out += stuck_rule_markdown(list(stuck_rows))
    out += dagger_markdown(dagger_rows)
    out += learning_curve_markdown(curve_rows)
    out += ["", "## Figures", "", "![success rate](success_rate.png)", "", "![failures](failures.png)"]
    out += list(recordings)
    if rules:
        out += ["", "## Learned rules"]
        for name, text in rules.items():
            lines = text.rstrip("\n").splitlines()
            shown = lines[:60]
            out += ["", f"### {name}", "", f"Full text: `rules/{slug(name)}.txt` ({len(lines)} lines).", "", "```"]
            out += shown + (["..."] if len(lines) > len(shown) else []) + ["```"]
    if files:
        out += ["", "## Files", ""] + [f"- `{f}`" for f in files]
    return "\n".join(out) + "\n"


def dagger_rows(results: Mapping[str, EpisodeResults], curves: Mapping[str, Sequence[dict]]) -> list[dict]:
    """One dict per (tree, DAgger iteration): tree, iteration, controller, examples,
    leaves, the label counts (labels_states, labels_labelled, labels_budget,
    labels_exhausted), selection_rate, shipped, and the held-out n, successes, rate,
    ci_low, ci_high (95 % Wilson) and a count per episode outcome.

    curves: tree label -> entries {"iteration", "controller" (its name in `results`),
    "examples", "leaves", "labels_states", "labels_labelled", "labels_budget",
    "labels_exhausted", "selection_rate", "shipped"} (label counts None for iteration 0;
    prefixed because "budget" is also an episode outcome, the step budget)."""
    rows = []
    for tree, curve in curves.items():
        for c in curve:
            r = results.get(c["controller"])
            if r is None:
                raise ValueError(f"dagger: no results for {c['controller']!r}")
            lo, hi = wilson_interval(r.successes, r.n)
            rows.append({"tree": tree, **c, "n": r.n, "successes": r.successes, "rate": r.successes / max(r.n, 1),
                         "ci_low": lo, "ci_high": hi, **r.breakdown()})
    return rows


def dagger_markdown(rows: Sequence[dict]) -> list[str]:
    """The report's DAgger section: success and failures per iteration, tree sizes, labels."""
    if not rows:
        return []
    out = ["", "## DAgger iterations", "",
           "Iteration 0 is the plain clone. Each later iteration adds the instructor's labels of the states "
           "the previous controller visited on fresh training-family terrains; the iteration to ship is "
           "chosen on the selection terrains (the held-out ones never choose). States without a label: the "
           "instructor's search found no path within its budget. \"More data alone\": the plain clone retrained "
           "with as many more instructor demonstrations as DAgger added examples.", "",
           "| tree | iteration | examples | leaves | states visited | labelled | no path (budget / exhausted) | "
           "selection success | held-out success | 95 % interval | flipped | stuck | left corridor | step budget |",
           "|---|---:|---:|---:|---:|---:|---|---:|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        lab = "-" if r.get("labels_states") is None else f"{r['labels_states']}"
        ok = "-" if r.get("labels_labelled") is None else f"{r['labels_labelled']}"
        nop = "-" if r.get("labels_budget") is None else f"{r['labels_budget']} / {r['labels_exhausted']}"
        sel = "-" if r.get("selection_rate") is None else _pct(r["selection_rate"])
        mark = " (shipped)" if r.get("shipped") else ""
        it = "more data alone" if r["iteration"] is None else r["iteration"]
        out.append(f"| {r['tree']} | {it}{mark} | {r['examples']} | {r['leaves']} | {lab} | {ok} | {nop} | "
                   f"{sel} | {r['successes']}/{r['n']} ({_pct(r['rate'])}) | {_pct(r['ci_low'])} - "
                   f"{_pct(r['ci_high'])} | {r['flipped']} | {r['stuck']} | {r['left_corridor']} | {r['budget']} |")
    return out + ["", "![DAgger success by iteration](dagger.png)"]


def dagger_chart(rows: Sequence[dict], path: str, baselines: Mapping[str, tuple[float, int]] | None = None) -> str:
    """Held-out success rate (%) by DAgger iteration, one line per tree, 95 % Wilson
    bars; `baselines` (name -> (rate, episodes)) as horizontal lines, their n in the legend."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k, tree in enumerate(dict.fromkeys(r["tree"] for r in rows)):
        for r in (r for r in rows if r["tree"] == tree and r["iteration"] is None):
            ax.axhline(100 * r["rate"], color=f"C{k}", ls=":", lw=1, label=f"{tree}: more data alone")
        rs = [r for r in rows if r["tree"] == tree and r["iteration"] is not None]
        it = np.array([r["iteration"] for r in rs])
        rate = np.array([100 * r["rate"] for r in rs])
        err = _yerr(rs)
        ax.errorbar(it, rate, yerr=err, marker="o", capsize=4, label=tree)
        for r in rs:
            if r.get("shipped"):
                ax.plot([r["iteration"]], [100 * r["rate"]], marker="*", ms=14, color="black", ls="none")
    styles = [("#7f8c8d", "--"), ("#8e44ad", "-."), ("#c0392b", (0, (5, 2, 1, 2))), ("#16a085", (0, (1, 1)))]
    for k, (name, (rate, n)) in enumerate((baselines or {}).items()):
        colour, ls = styles[k % len(styles)]
        ax.axhline(100 * rate, color=colour, ls=ls, lw=1.2, label=f"{name} (n={n})")
    ax.set_xlabel("DAgger iteration (0 = plain clone; star = shipped, chosen on selection terrains)", fontsize=9)
    ax.set_ylabel("held-out success rate (%), 95 % Wilson")
    ax.set_ylim(0, 105)
    ax.set_xticks(sorted({r["iteration"] for r in rows if r["iteration"] is not None}))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> str:
    plt = _plt()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png", metadata={"Software": None})
    plt.close(fig)
    return path


def success_chart(rows: list[dict], path: str, title: str = "Success rate, Irregular stepfields") -> str:
    """Fig. 4-like PNG: success rate (%) per controller with 95 % Wilson error bars, n
    under each name; baselines left, learned controllers right, a line between."""
    plt = _plt()
    n = len(rows)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * n + 2.0), 4.6))
    x = np.arange(n)
    rate = np.array([100 * r["rate"] for r in rows])
    err = _yerr(rows)
    colours = ["#95a5a6" if r["group"] == "baseline" else "#2e86c1" for r in rows]
    n_ref = _usual_n(rows)
    other = [r["n"] != n_ref for r in rows]
    bars = ax.bar(x, rate, color=colours, edgecolor="black", linewidth=0.6, yerr=err, capsize=4,
                  error_kw={"elinewidth": 1.0})
    for bar, o in zip(bars, other):
        if o:
            bar.set_hatch("//")
    for i, r in enumerate(rows):
        ax.text(i + 0.05, rate[i] + 1, f"{rate[i]:.0f}%", ha="left", va="bottom", fontsize=8)
    ax.set_xticks(x, [f"{r['name']}\n(n={r['n']}{' *' if o else ''})" for r, o in zip(rows, other)],
                  rotation=30 if n > 4 else 0, ha="right" if n > 4 else "center", fontsize=8)
    if any(other):
        fig.text(0.01, 0.01, f"* hatched: evaluated on another number of episodes than the others (n = {n_ref})",
                 fontsize=7, ha="left", va="bottom")
    ax.set_ylim(0, 105)
    ax.set_xlim(-0.6, n - 0.4)
    ax.set_ylabel("success rate (%), 95 % Wilson interval")
    ax.set_title(title, pad=22)
    nb = sum(r["group"] == "baseline" for r in rows)
    if 0 < nb < n:
        ax.axvline(nb - 0.5, color="black", lw=0.8, ls="--")
    trans = ax.get_xaxis_transform()  # x in data, y in axes fraction
    for lo, hi, label in ((0, nb, "Baseline controllers"), (nb, n, "Learned controllers")):
        if hi > lo:
            ax.text((lo + hi - 1) / 2, 1.015, label, transform=trans, ha="center", va="bottom", fontsize=9,
                    weight="bold")
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    fig.tight_layout(rect=(0, 0.03 if any(other) else 0, 1, 1))
    return _save(fig, path)


def _yerr(rows: Sequence[dict]) -> np.ndarray:
    """(2, n) error bars (percentage points) below and above each row's rate to its 95 %
    Wilson bounds; never negative (at 0 % or 100 % a bound may round past the rate)."""
    return np.maximum(np.array([[100 * (r["rate"] - r["ci_low"]) for r in rows],
                                [100 * (r["ci_high"] - r["rate"]) for r in rows]]).reshape(2, -1), 0.0)


def _usual_n(rows: Sequence[dict]) -> int:
    """The number of episodes most controllers were evaluated on (the largest of ties)."""
    ns = [r["n"] for r in rows]
    return max(set(ns), key=lambda k: (ns.count(k), k)) if ns else 0


def failure_chart(rows: list[dict], path: str) -> str:
    """Stacked-bar PNG: share (%) of each outcome (goal, flipped, stuck, left corridor,
    budget) per controller, its number of episodes n under its name."""
    plt = _plt()
    n = len(rows)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * n + 2.5), 4.2))
    x = np.arange(n)
    bottom = np.zeros(n)
    for k in (SUCCESS, *FAILURES):
        share = np.array([100 * r[k] / r["n"] if r["n"] else 0.0 for r in rows])
        ax.bar(x, share, bottom=bottom, color=_COLOURS[k], edgecolor="black", linewidth=0.4,
               label="goal" if k == SUCCESS else FAILURE_LABELS[k])
        bottom += share
    ax.set_xticks(x, [f"{r['name']}\n(n={r['n']})" for r in rows], rotation=30 if n > 4 else 0,
                  ha="right" if n > 4 else "center", fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("episodes (%)")
    ax.set_title("Outcome of the episodes")
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def selection_curves(selection: Mapping[str, Sequence[dict]], episodes: int) -> dict[str, list[dict]]:
    """The size-selection stage's curves (selection.json: extractor -> [{"fraction",
    "examples", "success_rate", ...}], each candidate run on ``episodes`` selection
    terrains) as learning curves: tree label -> [{"examples", "fraction", "successes",
    "n"}], the evaluated candidates only."""
    out = {}
    for ex, curve in selection.items():
        label = F.EXTRACTORS[ex].label if ex in F.EXTRACTORS else ex
        out[label] = [{"examples": int(c["examples"]), "fraction": c.get("fraction"),
                       "successes": int(round(c["success_rate"] * episodes)), "n": int(episodes)}
                      for c in curve if c.get("success_rate") is not None and episodes > 0]
    return out


def learning_curve_rows(curves: Mapping[str, Sequence[dict]]) -> list[dict]:
    """One dict per (tree, training size): tree, examples, successes, n, rate, ci_low,
    ci_high (95 % Wilson), plus the curve entry's other keys. curves: tree label ->
    [{"examples", "successes", "n", ...}] (e.g. `selection_curves`)."""
    rows = []
    for tree, curve in curves.items():
        for c in sorted(curve, key=lambda c: c["examples"]):
            lo, hi = wilson_interval(int(c["successes"]), int(c["n"]))
            rows.append({**c, "tree": tree, "rate": c["successes"] / max(c["n"], 1), "ci_low": lo, "ci_high": hi})
    return rows


def several_sizes(rows: Sequence[dict]) -> bool:
    """Whether some tree of `learning_curve_rows` was evaluated at two or more training sizes."""
    sizes: dict = {}
    for r in rows:
        sizes.setdefault(r["tree"], set()).add(r["examples"])
    return any(len(v) > 1 for v in sizes.values())


def learning_curve_chart(rows: Sequence[dict], path: str, where: str = "selection terrains",
                         baselines: Mapping[str, tuple[float, int]] | None = None) -> str:
    """PNG: success rate (%) against training examples (log axis when they span more than
    a factor of 10), one line per tree, 95 % Wilson bars, n in the legend; `baselines`
    (name -> (rate, episodes)) as horizontal lines. `where`: the terrains, for the y label."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    trees = list(dict.fromkeys(r["tree"] for r in rows))
    for k, tree in enumerate(trees):
        rs = [r for r in rows if r["tree"] == tree]
        ns = sorted({r["n"] for r in rs})
        err = _yerr(rs)
        ax.errorbar([r["examples"] * (1 + 0.015 * (k - (len(trees) - 1) / 2)) for r in rs],
                    [100 * r["rate"] for r in rs], yerr=err, marker="o", capsize=4,
                    label=f"{tree} (n={', '.join(map(str, ns))} per point)")
    for k, (name, (rate, n)) in enumerate((baselines or {}).items()):
        ax.axhline(100 * rate, color=("#7f8c8d", "#8e44ad", "#c0392b", "#16a085")[k % 4], ls="--", lw=1.1,
                   label=f"{name} (n={n})")
    ex = [r["examples"] for r in rows]
    if ex and max(ex) > 10 * max(min(ex), 1):
        ax.set_xscale("log")
    ax.set_xlabel("training examples (after the sensing-footprint filter)")
    ax.set_ylabel(f"success rate (%) on {where}, 95 % Wilson", fontsize=9)
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Learning curve")
    fig.tight_layout()
    return _save(fig, path)


def learning_curve_markdown(rows: Sequence[dict], where: str = "the selection terrains") -> list[str]:
    """The report's learning-curve section from `learning_curve_rows` ([] unless
    `several_sizes`)."""
    if not several_sizes(rows):
        return []
    out = ["", "## Learning curve", "",
           f"Success of each tree trained on a part of the examples, on {where} (the size-selection stage; "
           "95 % Wilson intervals).", "",
           "| tree | training examples | success | 95 % interval |", "|---|---:|---:|---|"]
    for r in rows:
        out.append(f"| {r['tree']} | {r['examples']} | {r['successes']}/{r['n']} ({_pct(r['rate'])}) | "
                   f"{_pct(r['ci_low'])} - {_pct(r['ci_high'])} |")
    return out + ["", "![learning curve](learning_curve.png)"]


# --------------------------------------------------------------------------------------
# Recordings
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Replay:
    """How a recorded episode is simulated again for its recording: the evaluation's
    episode index (its physics and sensor-noise keys), settings and, for a cloned
    controller, its package (whose world model and features are logged).

    Attributes:
      episode: the episode's index in its evaluation batch (`run_episodes` draws episode
        i's keys from i).
      config: the evaluation's `EpisodeConfig` (its seed makes the keys).
      sensor_cell: height-grid cell the range imager casts against (m), as evaluated.
      sensor_seed: seed of the sensor noise (`cloning.evaluate.cloned.make_sensor`).
      package_dir: the exported package of a cloned controller, or None (a controller
        that sees no frames: attitude only).
    """

    episode: int
    config: EpisodeConfig
    sensor_cell: float
    sensor_seed: int
    package_dir: str | None = None


@dataclasses.dataclass(frozen=True)
class Recording:
    """One episode to record.

    Attributes:
      name: file stem and title ("Default MDP, terrain 3").
      terrain: an `emu_mjx.terrain.Terrain` (or any object with blocks (ny, nx) m,
        block_width m, origin (x, y) m).
      poses: (T + 1, 3) x, y (m), yaw (rad) per control cycle (NaN rows after the end).
      actions: (T,) int atomic actions (-1 after the end), or None.
      outcome: the episode's outcome string.
      replay: how to simulate the episode again (`resimulate`) for the robot's full
        attitude and the controller's sensor views, or None (the tracked x, y, yaw only).
    """

    name: str
    terrain: object
    poses: np.ndarray
    actions: np.ndarray | None = None
    outcome: str = ""
    replay: Replay | None = None


def pick_recordings(results: Mapping[str, EpisodeResults], terrains: Sequence,
                    terrain_index: Sequence[int] | Mapping[str, Sequence[int]], per_controller: int = 2, *,
                    episodes: EpisodeConfig | None = None, sensor_cell: float = 0.01, sensor_seed: int | None = None,
                    packages: Mapping[str, str] | None = None) -> list[Recording]:
    """A few episodes per controller: its first success, then its first failure of each
    kind, up to ``per_controller`` (with 2: one success and one failure where both exist).

    terrains[terrain_index[i]] is episode i's terrain; terrain_index may be one sequence
    for every controller or a mapping controller name -> its sequence (e.g. the A* oracle
    on the first terrains only). A controller whose number of episodes differs from its
    terrain_index (e.g. the Human Expert, on terrains of its own) is skipped.
    With ``episodes`` (the evaluation's `EpisodeConfig`) each recording carries a `Replay`
    (sensor noise seed ``sensor_seed``, default the episodes' seed; cell ``sensor_cell``
    m; ``packages``: controller name -> its exported package, for the sensor views)."""
    out = []
    for name, r in results.items():
        k = np.asarray(terrain_index.get(name, ()) if isinstance(terrain_index, Mapping) else terrain_index, np.int64)
        if r.n != len(k) or r.n == 0:
            continue
        oc = np.asarray(r.outcome)
        chosen = []
        for kind in (SUCCESS, *FAILURES):
            hit = np.flatnonzero(oc == kind)
            if len(hit) and len(chosen) < per_controller:
                chosen.append(int(hit[0]))
        for i in chosen:
            replay = None if episodes is None else Replay(
                i, episodes, sensor_cell, episodes.seed if sensor_seed is None else sensor_seed,
                (packages or {}).get(name))
            out.append(Recording(f"{name}, episode {i} (terrain {int(k[i])}, {oc[i]})", terrains[int(k[i])],
                                 np.asarray(r.poses[i]), np.asarray(r.actions[i]), str(oc[i]), replay))
    return out


class Resimulated(NamedTuple):
    """A recorded episode simulated again (`resimulate`).

    qpos: (S + 1, 11) the rest state before each cycle and after the last (free joint:
      position m, quaternion w, x, y, z; then the wheels). frames: S sensor frames, or
      None without a package. grids: S `RobotGrid`s of the package's world model, or None.
      features: S (d,) feature vectors of the package's extractor, or None. extractor:
      its name, or None. feature_params: the package's `FeatureParams`, or None.
      decisions: (S,) the package's actions on those frames (-1 without a package).
      deviation: the largest distance (m) of the simulated track from the recorded one.
    """

    qpos: np.ndarray
    frames: list | None
    grids: list | None
    features: list | None
    extractor: str | None
    feature_params: object
    decisions: np.ndarray
    deviation: float


def resimulate(rec: Recording) -> Resimulated:
    """Simulate `rec` again on the native backend: its recorded actions from its start,
    with the physics keys of the evaluation (`Replay.episode` and the episodes' seed, as
    `run_episodes` draws them) and, for a cloned controller, the sensor frames
    (`make_sensor`, same noise) fed to a fresh runtime of its package, which decides on
    each (its decisions are compared with the recorded actions, not used). On the native
    backend the track is the recorded one; an MJX evaluation's differs (another physics
    and sensor noise), by `Resimulated.deviation`."""
    from cloning.evaluate.cloned import ClonedController, make_sensor
    from cloning.evaluate.harness import _keys
    from emu_mjx import make_backend
    from emu_mjx.sim import RestState, poses_from_qpos

    rp = rec.replay
    if rp is None or rec.actions is None:
        raise ValueError(f"Recording {rec.name!r}: resimulate needs its replay settings and actions")
    i, seed = int(rp.episode), int(rp.config.seed)
    actions = np.asarray(rec.actions)
    steps = int(np.argmax(actions < 0)) if (actions < 0).any() else len(actions)
    backend = make_backend("native", [rec.terrain])
    one = np.zeros(1, np.int64)
    state = backend.teleport(one, backend.terrains.starts[:1], _keys(seed, 10**6, [i])).state
    qpos = [np.asarray(state.qpos[0])]
    runtime = ClonedController(rp.package_dir, rec.name).reset(1).controllers[0] if rp.package_dir else None
    sense = make_sensor([rec.terrain], cell=rp.sensor_cell, seed=rp.sensor_seed) if runtime else None
    frames, grids, feats, decisions = [], [], [], np.full(steps, -1, np.int32)
    for t in range(steps):
        if runtime is not None:
            # the harness's sensing function, asked for episode i's frame (its noise is keyed by i)
            fr = sense(np.zeros(i + 1, np.int64), np.tile(qpos[-1], (i + 1, 1)), t, [i])[i]
            d = runtime.act(fr, explain=False)
            frames.append(fr)
            grids.append(W.robot_grid(runtime.world, runtime.feature_params.world, np))
            feats.append(np.asarray(d.features))
            decisions[t] = d.action
        res = backend.run_actions(one, RestState(state.qpos, state.qvel), actions[t:t + 1], _keys(seed, t, [i]),
                                  goal_x=backend.terrains.x_end[:1])
        state = res.state
        qpos.append(np.asarray(state.qpos[0]))
    qpos = np.stack(qpos)
    recorded = np.asarray(rec.poses, np.float64)[: steps + 1, :2]
    dev = float(np.nanmax(np.hypot(*(poses_from_qpos(qpos)[0][:, :2] - recorded).T))) if steps else 0.0
    return Resimulated(qpos, frames if runtime else None, grids if runtime else None, feats if runtime else None,
                       runtime.extractor if runtime else None, runtime.feature_params if runtime else None,
                       decisions, dev)


def _replay_note(rec: Recording, sim: Resimulated | None) -> str:
    """The recording's text on where its attitude and sensor views come from."""
    if sim is None:
        return ("attitude: not recorded (the robot is drawn at its tracked x, y, yaw on the block under its "
                "centre; no roll, no pitch)")
    note = (f"attitude: the episode simulated again from its recorded actions on the native backend with the "
            f"evaluation's keys; its track is within {100 * sim.deviation:.1f} cm of the recorded one")
    if sim.frames is not None:
        taken = np.asarray(rec.actions)[: len(sim.decisions)]
        agree = int(np.sum(sim.decisions == taken))
        note += (f".\nsensor views: the frames of that simulation, fused by the exported package's own runtime "
                 f"({sim.extractor}); its decisions on them agree with the recorded actions in {agree} of "
                 f"{len(taken)} cycles")
    return note + "."


def record_episode(path: str, rec: Recording, base_height: float = 0.10) -> str:
    """Write one episode as a rerun recording (.rrd) with its blueprint
    (`views.drive_blueprint`): the terrain as boxes, the floor and corridor, and per
    control cycle (timeline ``step``) the robot's chassis, its track so far, roll and
    pitch, the action taken and the outcome at the end. With `Recording.replay` the
    episode is simulated again (`resimulate`): the chassis has its full attitude (the
    simulator's rest state), and a cloned controller's range and reflectance images, world
    model height map and features are logged; the recorded track is drawn beside. Without,
    the chassis stands at its tracked pose (x, y, yaw; z = the block top under its centre
    + base_height m, no roll or pitch)."""
    import rerun as rr

    from emu_mjx.robot import ACTION_NAMES
    from emu_mjx.scene import quat_to_matrix

    poses = np.asarray(rec.poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"Recording.poses: expected shape (T + 1, 3), got {poses.shape}")
    valid = np.all(np.isfinite(poses), axis=1)
    poses = poses[: int(np.flatnonzero(valid)[-1]) + 1] if valid.any() else poses[:0]
    sim = resimulate(rec) if rec.replay is not None and rec.actions is not None else None
    views = sim is not None and sim.frames is not None

    def write(tmp):
        stream = rr.RecordingStream("emu_episode")
        stream.save(tmp, default_blueprint=drive_blueprint(sensors=views, plots=("attitude", "plots")
                                                           + (("features",) if views else ())))
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        _log_terrain(stream, rec.terrain)
        stream.log("episode", rr.TextDocument(f"{rec.name}\noutcome: {rec.outcome}\n{_replay_note(rec, sim)}"),
                   static=True)
        track, recorded = [], []
        for t, p in enumerate(poses):
            stream.set_time("step", sequence=t)
            ground = float(np.asarray(rec.terrain.height_at(p[0], p[1]))) if hasattr(rec.terrain, "height_at") else 0.0
            if sim is not None and t < len(sim.qpos):
                xyz, R = sim.qpos[t, :3], quat_to_matrix(sim.qpos[t, 3:7], np)
                recorded.append([p[0], p[1], ground + base_height])
                stream.log("world/recorded_track", rr.LineStrips3D([np.asarray(recorded)], colors=[[120, 200, 255]]))
            else:
                xyz, R = np.array([p[0], p[1], ground + base_height]), yaw_matrix(p[2])
            track.append(xyz)
            log_robot(stream, xyz, R, track)
            stream.log("plots/x", rr.Scalars(float(p[0])))
            if views and t < len(sim.frames):
                log_sensors(stream, sim.frames[t])
                f = sim.features[t]
                log_features(stream, sim.grids[t], f if sim.extractor == "block_patterns" else None,
                              f if sim.extractor == "planes_deviations" else None, sim.feature_params)
            if rec.actions is not None and t < len(rec.actions) and rec.actions[t] >= 0:
                stream.log("log", rr.TextLog(f"step {t}: {ACTION_NAMES[int(rec.actions[t])]}"))
        if len(poses):
            stream.log("log", rr.TextLog(f"end: {rec.outcome}"))
        stream.flush()
        stream.disconnect()

    with atomic_target(path) as tmp:
        write(tmp)
    return path


def _log_terrain(stream, terrain) -> None:
    """The terrain's raised blocks as boxes (coloured by height) and the corridor's edges."""
    import rerun as rr

    centres, half, hts = terrain_boxes(terrain.blocks, terrain.block_width, terrain.origin)
    if len(hts):
        cm = _plt().get_cmap("viridis")
        col = (np.asarray(cm(np.clip(hts / 0.2, 0, 1)))[:, :3] * 255).astype(np.uint8)
        stream.log("world/terrain", rr.Boxes3D(centers=centres, half_sizes=half, colors=col), static=True)
    corr = getattr(terrain, "corridor", None)
    if corr is not None:
        x0, x1 = 0.0, float(np.asarray(terrain.blocks).shape[1] * terrain.block_width)
        lines = [[[x0, corr.y_min, 0.0], [x1, corr.y_min, 0.0]], [[x0, corr.y_max, 0.0], [x1, corr.y_max, 0.0]],
                 [[corr.x_end, corr.y_min, 0.0], [corr.x_end, corr.y_max, 0.0]]]
        stream.log("world/corridor", rr.LineStrips3D(lines, colors=[[240, 240, 240]]), static=True)


# --------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------


def _rerun_version() -> str | None:
    """The installed rerun-sdk's version, or None when it is absent."""
    try:
        import rerun
    except ImportError:
        return None
    return str(rerun.__version__)


def recordings_markdown(paths: Sequence[str], out_dir: str, version: str | None, wanted: int) -> list[str]:
    """The report's section on its rerun recordings: how to open them, what they hold;
    or, without rerun-sdk (``version`` None), that ``wanted`` recordings were skipped."""
    if not wanted:
        return []
    if version is None:
        return ["", "## Recordings", "", f"None written: rerun-sdk is not installed ({wanted} episodes chosen). "
                "Install it (`pip install -c constraints.txt rerun-sdk`) and run the same `emu pipeline` command "
                "again: its finished stages are reused and the report is written with them."]
    out = ["", "## Recordings", "",
           f"Rerun recordings (rerun-sdk {version}), one success and one failure per controller where both "
           "exist. Open one with the viewer of the same version: `rerun recordings/<file>.rrd` (the `rerun` "
           "command comes with `pip install rerun-sdk`). Each has its layout: the 3-D terrain, corridor and "
           "robot, its track, roll and pitch; for a cloned controller also the range and reflectance images, "
           "the fused height map and its features, simulated again from the recorded actions with the "
           "evaluation's keys (the episode's text says how closely the track and the decisions agree).", ""]
    return out + [f"- `rerun {os.path.relpath(p, out_dir)}`" for p in paths]


def write_report(results: Mapping[str, EpisodeResults], out_dir: str, config: dict,
                 rules_text: Mapping[str, str] | None = None, recordings: Sequence[Recording] | None = None, *,
                 baselines: Sequence[str] | None = None, title: str = "Evaluation report", note: str = "",
                 dagger: Mapping[str, Sequence[dict]] | None = None,
                 learning_curve: Mapping[str, Sequence[dict]] | None = None) -> dict:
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
    paths["config"] = _write_text(os.path.join(out_dir, "config.json"), config_text)
    paths["results"] = _write_text(os.path.join(out_dir, "results.json"),
                                   _dumps({"controllers": rows, "significance": tests, "robot_stuck": stuck_rows,
                                           "dagger": drows, "learning_curve": crows}))
    paths["success_chart"] = success_chart(rows, os.path.join(out_dir, "success_rate.png"))
    paths["failure_chart"] = failure_chart(rows, os.path.join(out_dir, "failures.png"))
    if drows:
        base = {r["name"]: (r["rate"], r["n"]) for r in rows if r["group"] == "baseline" and r["name"] in BASELINES}
        paths["dagger_chart"] = dagger_chart(drows, os.path.join(out_dir, "dagger.png"), base)
    if several_sizes(crows):
        paths["learning_curve"] = learning_curve_chart(crows, os.path.join(out_dir, "learning_curve.png"))
    for name, text in (rules_text or {}).items():
        paths["rules"].append(_write_text(os.path.join(out_dir, "rules", f"{slug(name)}.txt"), text))
    version = _rerun_version() if recordings else None
    wanted = len(recordings or ())
    if recordings and version is None:
        warnings.warn("report: rerun-sdk is not installed, so no .rrd recordings are written "
                      "(pip install 'rerun-sdk>=0.23', or the project's [vis] extra)", stacklevel=2)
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
                          recordings=recordings_markdown(paths["recordings"], out_dir, version, wanted))
    paths["summary"] = _write_text(os.path.join(out_dir, "summary.md"), md)
    return paths
