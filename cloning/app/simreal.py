"""The paper's Fig. 5, re-created: do controllers behave alike in simulation and "reality"?

There is no physical robot here: "reality" is `emu_mjx.reality.RealityProxy`, a perturbed
simulator with hidden parameters, labelled a proxy in every table, figure and file. For
four stepfield sequences (the paper's four terrains), each controller (Always Forward,
Default MDP, optionally a cloned controller package) runs many episodes in the nominal
simulator, fewer in the proxy (the paper: 300 and 10), and many again in the simulator
calibrated by `emu sysid` on the proxy's logs. Per terrain: success rates with 95 % Wilson
intervals, a Fisher test of sim against the proxy, and whether the difference lies inside
both intervals (the issue's agreement criterion).

Also here: the glue of ``emu sysid --logs DIR`` (fit logged actions, write the calibrated
parameters) and ``emu simreal``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import numpy as np

from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.evaluate.stats import fisher_p, wilson_interval
from emu_mjx.files import atomic_target, atomic_write, atomic_write_json

__all__ = ["SimRealConfig", "WORLDS", "agreement_rows", "simreal_chart", "run_simreal_experiment",
           "fit_markdown", "add_sysid_arguments", "run_sysid", "add_simreal_arguments", "run_simreal"]

WORLDS = ("nominal sim", "reality proxy", "calibrated sim")


@dataclasses.dataclass(frozen=True)
class SimRealConfig:
    """Settings of the Fig. 5 experiment.

    Attributes:
      terrains, terrain_seed: how many stepfield sequences and their seed (held-out family).
      sim_episodes, real_episodes: episodes per controller and terrain in each simulator /
        in the proxy.
      log_actions, log_seed: logged actions of the proxy for the fit, on other terrains.
      proxy_seed: draw of the proxy's hidden parameters.
      params, fit_steps, fit_batch: what `emu sysid` fits, Adam steps, logged actions per
        step (0: all).
      lm_steps: also fit the same logs by Levenberg-Marquardt (`fit_levenberg_marquardt`,
        this many iterations; 0: not).
      cem: also fit the same logs by the cross-entropy method (`fit_cem`, `cem_steps`
        iterations) for the comparison with the gradient; the calibration is the fit with
        the lowest loss over every log.
      package: an exported controller package to add as the cloned controller (or None).
      step_budget: control cycles per episode.
    """

    terrains: int = 4
    terrain_seed: int = 5005
    sim_episodes: int = 100
    real_episodes: int = 30
    log_actions: int = 200
    log_seed: int = 11
    proxy_seed: int = 0
    params: tuple[str, ...] = ("friction", "motor_torque", "chassis_mass", "wheel_radius")
    fit_steps: int = 40
    fit_batch: int = 0
    lm_steps: int = 8
    cem: bool = False
    cem_steps: int = 10
    package: str | None = None
    step_budget: int = 60

    def __post_init__(self):
        for name, least in (("fit_steps", 1), ("fit_batch", 0), ("lm_steps", 0), ("cem_steps", 1),
                            ("log_actions", 1)):
            if int(getattr(self, name)) < least:
                raise ValueError(f"SimRealConfig.{name}: expected >= {least}, got {getattr(self, name)!r}")


def agreement_rows(counts: dict) -> list[dict]:
    """Rows per (controller, terrain, world) from counts {(controller, terrain, world): (k, n)}:
    rate, Wilson interval, and for the simulators: Fisher p against the proxy and whether
    the difference of the rates is inside both intervals."""
    rows = []
    for (ctrl, terrain, world), (k, n) in sorted(counts.items(), key=lambda kv: (kv[0][0], kv[0][1],
                                                                                  WORLDS.index(kv[0][2]))):
        lo, hi = wilson_interval(k, n)
        row = {"controller": ctrl, "terrain": terrain, "world": world, "successes": k, "n": n,
               "rate": k / max(n, 1), "wilson": [lo, hi]}
        real = counts.get((ctrl, terrain, WORLDS[1]))
        if world != WORLDS[1] and real is not None:
            rk, rn = real
            rlo, rhi = wilson_interval(rk, rn)
            row["fisher_p_vs_proxy"] = fisher_p(k, n, rk, rn)
            # each rate inside the other's interval
            row["difference_inside_both_intervals"] = bool(rlo <= k / max(n, 1) <= rhi and lo <= rk / max(rn, 1) <= hi)
        rows.append(row)
    return rows


def simreal_chart(rows: list[dict], path: str) -> str:
    """Fig. 5-like PNG: per controller a panel, per terrain three bars (nominal sim, the
    reality proxy, calibrated sim) with 95 % Wilson error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ctrls = sorted({r["controller"] for r in rows})
    terrains = sorted({r["terrain"] for r in rows})
    fig, axes = plt.subplots(1, len(ctrls), figsize=(4.2 * len(ctrls), 3.8), squeeze=False, sharey=True)
    colours = {"nominal sim": "#95a5a6", "reality proxy": "#c0392b", "calibrated sim": "#2e86c1"}
    for ax, ctrl in zip(axes[0], ctrls):
        for j, world in enumerate(WORLDS):
            sel = {r["terrain"]: r for r in rows if r["controller"] == ctrl and r["world"] == world}
            x = np.arange(len(terrains)) + (j - 1) * 0.27
            rate = np.array([100 * sel[t]["rate"] if t in sel else np.nan for t in terrains])
            lo = np.array([100 * sel[t]["wilson"][0] if t in sel else np.nan for t in terrains])
            hi = np.array([100 * sel[t]["wilson"][1] if t in sel else np.nan for t in terrains])
            n = next((sel[t]["n"] for t in terrains if t in sel), 0)
            ax.bar(x, rate, 0.27, yerr=[rate - lo, hi - rate], capsize=3, color=colours[world],
                   edgecolor="black", linewidth=0.5, label=f"{world} (n={n})")
        ax.set_xticks(np.arange(len(terrains)), [f"terrain {t + 1}" for t in terrains], fontsize=8)
        ax.set_title(ctrl, fontsize=9)
        ax.set_ylim(0, 105)
    axes[0][0].set_ylabel("success rate (%), 95 % Wilson")
    axes[0][-1].legend(fontsize=7, loc="upper right")
    fig.suptitle("Sim vs 'reality' (a PROXY: perturbed simulator, not a real robot)", fontsize=10)
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def _controllers(cfg: SimRealConfig):
    from cloning.evaluate.cloned import ClonedController
    from cloning.evaluate.controllers import AlwaysForward
    from search.default_mdp import DefaultMDP

    out = [AlwaysForward(), DefaultMDP()]
    if cfg.package:
        out.append(ClonedController(cfg.package, f"Cloned ({os.path.basename(os.path.normpath(cfg.package))})"))
    return out


def _fit(cfg: SimRealConfig, proxy, out: str, progress: bool):
    from emu_mjx import RobotParams, random_sequence_specs
    from emu_mjx.reality import drive_logs
    from emu_mjx.robot_logs import write_log
    from emu_mjx.scene import PhysicsParams
    from emu_mjx.sysid import DifferentiableRollout, SysidConfig, calibrated_robot, fit_and_compare, log_batch

    log = drive_logs(proxy, random_sequence_specs(8, seed=cfg.log_seed), cfg.log_actions, seed=cfg.log_seed)
    write_log(os.path.join(out, "logs", "proxy_log.parquet"), log)
    ro = DifferentiableRollout(log.terrains, RobotParams(), PhysicsParams(), SysidConfig(params=cfg.params,
                                                                                          steps=cfg.fit_steps,
                                                                                          batch=cfg.fit_batch))
    if progress:
        print(f"[emu simreal] fitting {', '.join(cfg.params)} to {len(log)} logged proxy actions (MJX)", flush=True)
    fits, best = fit_and_compare(ro, log, cfg.lm_steps, cfg.cem_steps if cfg.cem else 0, progress)
    for fit in fits:
        if progress:
            print(f"[emu simreal] {fit.method}: {dict(zip(cfg.params, np.round(fit.theta, 4)))} loss {fit.loss:.3f}, "
                  f"{fit.history[-1]['rollouts']} rollouts, {fit.history[-1]['wall_s']:.0f} s", flush=True)
    nominal_loss = float(np.asarray(ro.population_loss(ro.nominal[None], log_batch(log, ro.robot, ro.physics)))[0])
    if progress and len(fits) > 1:
        print(f"[emu simreal] calibrating with {best.method} (the lowest loss over every log)", flush=True)
    return calibrated_robot(RobotParams(), cfg.params, best.theta), fits, best, nominal_loss


def run_simreal_experiment(cfg: SimRealConfig, out: str, progress: bool = True) -> dict:
    """Run the experiment into folder `out`: logs, fit, episodes, simreal.json, simreal.md,
    simreal.png. Returns the summary dict."""
    from cloning.evaluate.cloned import make_sensor
    from emu_mjx import RobotParams, build_terrain, random_sequence_specs
    from emu_mjx.reality import hidden_reality
    from emu_mjx.sim_native import NativeBackend

    os.makedirs(out, exist_ok=True)
    proxy = hidden_reality(cfg.proxy_seed)
    calibrated, fits, best, nominal_loss = _fit(cfg, proxy, out, progress)
    terrains = [build_terrain(s) for s in random_sequence_specs(cfg.terrains, seed=cfg.terrain_seed)]
    worlds = {WORLDS[0]: (NativeBackend(terrains, RobotParams()), cfg.sim_episodes),
              WORLDS[1]: (proxy.backend(terrains), cfg.real_episodes),
              WORLDS[2]: (NativeBackend(terrains, calibrated), cfg.sim_episodes)}
    counts = {}
    for ctrl in _controllers(cfg):
        for world, (be, n) in worlds.items():
            k = np.repeat(np.arange(len(terrains)), n)
            sense = make_sensor(terrains, cell=0.01, seed=WORLDS.index(world)) if ctrl.needs_frames else None
            res = run_episodes(ctrl, be, k, EpisodeConfig(step_budget=cfg.step_budget, seed=WORLDS.index(world)),
                               sense=sense)
            for t in range(len(terrains)):
                counts[(ctrl.name, t, world)] = (int(np.sum(res.outcome[k == t] == "goal")), n)
            if progress:
                print(f"[emu simreal] {ctrl.name} / {world}: {res.successes}/{res.n}", flush=True)
    rows = agreement_rows(counts)
    summary = {"config": dataclasses.asdict(cfg), "proxy_label": proxy.label, "hidden_truth": proxy.to_dict(),
               "calibrated_robot": calibrated.to_dict(), "fit": best.to_dict(), "nominal_loss": nominal_loss,
               "fits": [f.to_dict() for f in fits], "rows": rows}
    atomic_write_json(os.path.join(out, "simreal.json"), summary)
    simreal_chart(rows, os.path.join(out, "simreal.png"))
    lines = _markdown(rows, proxy.label) + [""] + fit_markdown(summary)
    atomic_write(os.path.join(out, "simreal.md"), "\n".join(lines) + "\n")
    return summary


def fit_markdown(summary: dict) -> list[str]:
    """The calibration against the proxy's hidden truth: per fitted parameter the truth, the
    nominal value and each fit's estimate with its relative error; then each fit's final
    loss (over every log), logged actions simulated and wall time."""
    from emu_mjx import RobotParams

    truth, nominal = summary["hidden_truth"]["robot"], RobotParams().to_dict()
    fits = summary.get("fits") or [summary["fit"]]
    head = "| parameter | hidden truth | nominal | " + " | ".join(f"{f['method']} (error)" for f in fits) + " |"
    lines = [head, "|---|---:|---:|" + "---:|" * len(fits)]
    for j, p in enumerate(fits[0]["params"]):
        cells = [f"{f['theta'][j]:.4g} ({100 * (f['theta'][j] - truth[p]) / truth[p]:+.1f} %)" for f in fits]
        lines.append(f"| {p} | {truth[p]:.4g} | {nominal[p]:.4g} | " + " | ".join(cells) + " |")
    lines += ["", "| fit | final loss (all logs) | logged actions simulated | wall s |", "|---|---:|---:|---:|"]
    if "fit" in summary:
        lines.insert(0, f"Calibrated sim: {summary['fit']['method']} (the lowest final loss). Loss of the nominal "
                        f"model over every log: {summary.get('nominal_loss', float('nan')):.3f}.\n")
    lines += [f"| {f['method']} | {f['loss']:.3f} | {f['history'][-1]['rollouts']:,} | {f['history'][-1]['wall_s']:.0f} |"
              for f in fits]
    return lines


def _markdown(rows: list[dict], label: str) -> list[str]:
    lines = [f"Reality here is a {label}.", "",
             "| controller | terrain | world | success | 95 % Wilson | Fisher p vs proxy | inside both intervals |",
             "|---|---:|---|---:|---|---:|---|"]
    for r in rows:
        p = f"{r['fisher_p_vs_proxy']:.3f}" if "fisher_p_vs_proxy" in r else ""
        inside = {True: "yes", False: "NO"}.get(r.get("difference_inside_both_intervals"), "")
        lines.append(f"| {r['controller']} | {r['terrain'] + 1} | {r['world']} | {r['successes']}/{r['n']} "
                     f"({100 * r['rate']:.0f} %) | {100 * r['wilson'][0]:.0f}-{100 * r['wilson'][1]:.0f} % | {p} | {inside} |")
    return lines


def add_sysid_arguments(p: argparse.ArgumentParser) -> None:
    """`emu sysid` flags (building them imports no simulator: `emu -h` stays light)."""
    p.add_argument("--logs", required=True, metavar="DIR", help="folder of robot logs (*.parquet; *.csv + terrains.json)")
    p.add_argument("--params", default="friction,motor_torque,chassis_mass,wheel_radius",
                   help="comma list of RobotParams fields to fit (emu_mjx.sysid.PARAMETERS; docs/sysid.md)")
    p.add_argument("--steps", type=int, default=40, help="Adam steps (or CEM iterations with --cem)")
    p.add_argument("--learning-rate", type=float, default=0.15, help="Adam step size in the bounded transform's space")
    p.add_argument("--batch", type=int, default=0, help="logged actions per step (0: all)")
    p.add_argument("--lm-steps", type=int, default=8,
                   help="also fit by Levenberg-Marquardt with this many iterations (0: not)")
    p.add_argument("--cem", action="store_true", help="also fit by the cross-entropy method, for comparison")
    p.add_argument("--out", default="out/sysid", metavar="DIR", help="output folder (sysid.json)")


def run_sysid(args: argparse.Namespace) -> int:
    """Fit the chosen parameters to the logs; write the calibrated RobotParams."""
    from emu_mjx import PhysicsParams, RobotParams
    from emu_mjx.robot_logs import read_log_dir
    from emu_mjx.sysid import (
        DifferentiableRollout,
        SysidConfig,
        calibrated_robot,
        fit_and_compare,
        identifiability,
    )

    if args.lm_steps < 0:  # before any fit runs, naming the flag
        raise ValueError(f"--lm-steps: expected >= 0 iterations, got {args.lm_steps}")
    log = read_log_dir(args.logs)
    cfg = SysidConfig(params=tuple(p for p in args.params.split(",") if p), steps=args.steps,
                      learning_rate=args.learning_rate, batch=args.batch)
    print(f"[emu sysid] {len(log)} logged actions from {log.source}")
    ro = DifferentiableRollout(log.terrains, RobotParams(), PhysicsParams(), cfg)
    fits, best = fit_and_compare(ro, log, args.lm_steps, args.steps if args.cem else 0, progress=True)
    result = {"logs": os.path.abspath(args.logs), "source": log.source, "n_actions": len(log),
              "fits": [f.to_dict() for f in fits], "calibrated_by": best.method,
              "identifiability": identifiability(ro, log, best.theta),
              "calibrated_robot": calibrated_robot(RobotParams(), cfg.params, best.theta).to_dict()}
    for f in fits:
        vals = ", ".join(f"{p} {v:.4g}" for p, v in zip(cfg.params, f.theta))
        print(f"[emu sysid] {f.method}: {vals}; loss {f.loss:.3f}; {f.history[-1]['rollouts']} rollouts, "
              f"{f.history[-1]['wall_s']:.1f} s")
    se = result["identifiability"]["relative_se"]
    print("[emu sysid] relative standard error (Fisher): " + ", ".join(f"{p} {100 * s:.1f} %" for p, s in zip(cfg.params, se)))
    path = atomic_write_json(os.path.join(args.out, "sysid.json"), result)
    print(f"[emu sysid] wrote {path}")
    return 0


def add_simreal_arguments(p: argparse.ArgumentParser) -> None:
    """`emu simreal` flags (defaults: `SimRealConfig`)."""
    d = SimRealConfig()
    p.add_argument("--out", default="out/simreal", metavar="DIR", help="output folder")
    p.add_argument("--sim-episodes", type=int, default=d.sim_episodes, help="episodes per controller, terrain and simulator")
    p.add_argument("--real-episodes", type=int, default=d.real_episodes, help="episodes per controller and terrain in the proxy")
    p.add_argument("--log-actions", type=int, default=d.log_actions, help="logged proxy actions for the fit")
    p.add_argument("--fit-steps", type=int, default=d.fit_steps, help="Adam steps of the fit")
    p.add_argument("--fit-batch", type=int, default=d.fit_batch, help="logged actions per Adam step (0: all)")
    p.add_argument("--lm-steps", type=int, default=d.lm_steps,
                   help="also fit by Levenberg-Marquardt with this many iterations (0: not)")
    p.add_argument("--cem", action="store_true", help="also fit by the cross-entropy method, for comparison")
    p.add_argument("--cem-steps", type=int, default=d.cem_steps, help="CEM iterations with --cem")
    p.add_argument("--package", default=None, metavar="DIR", help="an exported controller package (the cloned controller)")


def run_simreal(args: argparse.Namespace) -> int:
    cfg = SimRealConfig(sim_episodes=args.sim_episodes, real_episodes=args.real_episodes,
                        log_actions=args.log_actions, fit_steps=args.fit_steps, fit_batch=args.fit_batch,
                        lm_steps=args.lm_steps, cem=args.cem, cem_steps=args.cem_steps, package=args.package)
    run_simreal_experiment(cfg, args.out)
    print(f"[emu simreal] wrote {os.path.join(args.out, 'simreal.md')} and simreal.png")
    return 0
