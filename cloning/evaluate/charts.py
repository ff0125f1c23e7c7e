"""The report's figures (matplotlib, Agg backend, imported inside the functions): the
Fig. 4-like success chart, the outcome shares, DAgger success by iteration and the
learning curve, each drawn from the rows of `cloning.evaluate.tables` and written as a
PNG without a timestamp (`save_png`), so the same rows give the same bytes.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from cloning.evaluate.harness import FAILURES, SUCCESS, EpisodeOutcome
from emu_mjx.files import atomic_target

__all__ = [
    "FAILURE_LABELS",
    "pyplot",
    "save_png",
    "success_chart",
    "failure_chart",
    "dagger_chart",
    "learning_curve_chart",
]

_E = EpisodeOutcome
# outcome label -> its name in the figures' legends (the failures only)
FAILURE_LABELS = {_E.FLIPPED.label: "flipped", _E.STUCK.label: "stuck", _E.LEFT_CORRIDOR.label: "left corridor",
                  _E.BUDGET.label: "step budget"}
_COLOURS = {SUCCESS: "#4c9a2a", _E.FLIPPED.label: "#c0392b", _E.STUCK.label: "#e67e22",
            _E.LEFT_CORRIDOR.label: "#8e44ad", _E.BUDGET.label: "#7f8c8d"}


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (unless a backend was chosen
    before), imported on first use so that the report's tables need no matplotlib."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: str) -> str:
    """Write `fig` to ``path`` as a PNG at 100 dpi without the Software metadata (the same
    figure gives the same bytes), through a temporary name then a rename
    (`emu_mjx.files.atomic_target`); closes the figure. Returns ``path``."""
    plt = pyplot()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png", metadata={"Software": None})
    plt.close(fig)
    return path


def success_chart(rows: list[dict], path: str, title: str = "Success rate, Irregular stepfields") -> str:
    """Fig. 4-like PNG: success rate (%) per controller with 95 % Wilson error bars, n
    under each name; baselines left, learned controllers right, a line between."""
    plt = pyplot()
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
    return save_png(fig, path)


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
    plt = pyplot()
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
    return save_png(fig, path)


def dagger_chart(rows: Sequence[dict], path: str, baselines: Mapping[str, tuple[float, int]] | None = None) -> str:
    """Held-out success rate (%) by DAgger iteration, one line per tree, 95 % Wilson
    bars; `baselines` (name -> (rate, episodes)) as horizontal lines, their n in the legend."""
    plt = pyplot()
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
    return save_png(fig, path)


def learning_curve_chart(rows: Sequence[dict], path: str, where: str = "selection terrains",
                         baselines: Mapping[str, tuple[float, int]] | None = None) -> str:
    """PNG: success rate (%) against training examples (log axis when they span more than
    a factor of 10), one line per tree, 95 % Wilson bars, n in the legend; `baselines`
    (name -> (rate, episodes)) as horizontal lines. `where`: the terrains, for the y label."""
    plt = pyplot()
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
    return save_png(fig, path)
