"""The report's numbers and markdown: per-controller success rates with 95 % Wilson
intervals and failure counts, two-sided Fisher exact tests against each baseline, the
answer to the paper's question, the Robot Stuck rule's pairs, DAgger iterations and the
learning curve, and `summary_markdown`, the text of the report's summary.md.

Every function here is pure: rows are lists of dicts of plain numbers and strings (the
fields each docstring names), so the same results give byte-identical tables.
`cloning.evaluate.report.write_report` ties them to the charts and the recordings.
"""

from __future__ import annotations

import re
from typing import Mapping, Sequence

import numpy as np

from cloning.core import features as F
from cloning.core.stuck import StuckParams
from cloning.evaluate.harness import FAILURES, SUCCESS, EpisodeOutcome, EpisodeResults
from cloning.evaluate.stats import compare_success, fisher_p, wilson_interval
from emu_mjx.sensors import wrap_angle

__all__ = [
    "BASELINES",
    "RULE_ON",
    "RULE_OFF",
    "slug",
    "summary_rows",
    "significance",
    "answer_lines",
    "rule_changes",
    "stuck_rule_rows",
    "stuck_rule_markdown",
    "summary_markdown",
    "dagger_rows",
    "dagger_markdown",
    "selection_curves",
    "learning_curve_rows",
    "several_sizes",
    "learning_curve_markdown",
    "packages_markdown",
]

# Baseline controllers (paper Section III), in the order the chart shows them; the
# oracle is ours (an upper bound, see search/oracle.py).
BASELINES = ("Always Forward", "Default MDP", "Human Expert", "A* Oracle")
_E = EpisodeOutcome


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
                     curve_rows: Sequence[dict] = (), recordings: Sequence[str] = (),
                     packages: Sequence[dict] = ()) -> str:
    """The report's markdown text from `summary_rows`, `significance`, `stuck_rule_rows`,
    `dagger_rows`, `learning_curve_rows`, the lines of `recordings_markdown` and the
    package rows of `packages_markdown`."""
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
    out += packages_markdown(packages)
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


def packages_markdown(rows: Sequence[dict], where: str = "models/") -> list[str]:
    """The report's package listing: one row per package folder (`cloning.deploy.describe_package`
    rows plus ``controller``, what it is, and ``wheel``, its wheel's path relative to the
    models folder), and which folders share one wheel (the same model file)."""
    if not rows:
        return []
    out = ["", "## Controller packages", "",
           f"Every folder under `{where}`: an installable numpy-only package (its README says what it reads and "
           "returns; `emu_controller/MODEL.md` is its model card). Folders of the same model file share one wheel.",
           "", "| folder | what it is | extractor | learner | Robot Stuck | examples | model sha256 | wheel |",
           "|---|---|---|---|---|---:|---|---|"]
    for r in rows:
        rule = f"on, pf {r['pf']:g}" if r["stuck"] else "off"
        wheel = f"`{r['wheel']}`" + (f" (shared with `{r['shared_with']}`)" if r.get("shared_with") else "")
        ex = "-" if r.get("examples") is None else str(r["examples"])
        out.append(f"| `{r['folder']}` | {r['controller']} | {r['extractor']} | {r['learner']} | {rule} | {ex} | "
                   f"`{r['model_sha256'][:12]}` | {wheel} |")
    return out
