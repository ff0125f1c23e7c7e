"""The paper's Fig. 5, re-created: do controllers behave alike in simulation and "reality"?

There is no physical robot here: "reality" is `emu_mjx.reality.RealityProxy`, a perturbed
simulator with hidden parameters, labelled a proxy in every table, figure and file. For
four stepfield sequences (the paper's four terrains), each controller (Always Forward,
Default MDP, optionally a cloned controller package) runs many episodes in the nominal
simulator, fewer in the proxy (the paper: 300 and 10), and many again in the simulator
calibrated by `emu sysid` on the proxy's logs. Per terrain: success rates with 95 % Wilson
intervals, a Fisher test of sim against the proxy, and whether the difference lies inside
both intervals (the issue's agreement criterion), with the chance that a simulator equal to
reality would meet that criterion at those sizes (`perfect_sim_pass_probability`).

The four terrains are chosen as the paper chose them (III): candidates are screened in the
nominal simulator with the representative controller, and "one where the controller usually
succeeded, one where it usually failed and two in between" are kept
(`choose_terrains`, on episodes of their own seed, so the measured rates are a fresh draw).

Also here: the glue of ``emu sysid --logs DIR`` (fit logged actions, write the calibrated
parameters) and ``emu simreal``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os

import numpy as np

from cloning.app.sim_commands import check_count
from cloning.console.commands import DeprecatedAlias
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from cloning.evaluate.stats import fisher_p, wilson_interval
from emu_mjx.files import atomic_target, atomic_write, atomic_write_json

__all__ = ["SimRealConfig", "WORLDS", "agreement_rows", "inside_both_intervals", "perfect_sim_pass_probability",
           "choose_terrains", "simreal_chart", "run_simreal_experiment", "fit_markdown", "add_sysid_arguments",
           "run_sysid", "add_simreal_arguments", "run_simreal"]

WORLDS = ("nominal sim", "reality proxy", "calibrated sim")
SCREEN_SEED = 7  # the screening episodes' seed: apart from the worlds' seeds 0, 1, 2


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
      screen_terrains: candidate sequences screened for the paper's choice of terrains
        (`choose_terrains`; 0: the first `terrains` sequences, no screening).
      screen_episodes: nominal-sim episodes per candidate, by the cloned controller (Default
        MDP without a package).
      screen_targets: the success rates the chosen terrains are nearest to, one terrain
        each (the paper: usually succeeded, two in between, usually failed).
      calibration: a JSON file with a "calibrated_robot" (`emu sysid`'s sysid.json, or an
        earlier simreal.json) fitted to this proxy's logs, used instead of fitting again.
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
    screen_terrains: int = 0
    screen_episodes: int = 20
    screen_targets: tuple[float, ...] = (0.9, 2 / 3, 1 / 3, 0.1)
    calibration: str | None = None

    def __post_init__(self):
        for name, least in (("fit_steps", 1), ("fit_batch", 0), ("lm_steps", 0), ("cem_steps", 1),
                            ("log_actions", 1), ("terrains", 1), ("sim_episodes", 1), ("real_episodes", 1),
                            ("screen_terrains", 0), ("screen_episodes", 1)):
            if int(getattr(self, name)) < least:
                raise ValueError(f"SimRealConfig.{name}: expected >= {least}, got {getattr(self, name)!r}")
        if not self.screen_targets or not all(0.0 <= float(t) <= 1.0 for t in self.screen_targets):
            raise ValueError(f"SimRealConfig.screen_targets: expected success rates in [0, 1], got {self.screen_targets!r}")
        if self.screen_terrains and self.screen_terrains < len(self.screen_targets):
            raise ValueError(f"SimRealConfig.screen_terrains: {self.screen_terrains} candidates cannot give "
                             f"{len(self.screen_targets)} terrains; screen at least that many")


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
            row["fisher_p_vs_proxy"] = fisher_p(k, n, rk, rn)
            row["difference_inside_both_intervals"] = inside_both_intervals(k, n, rk, rn)
            row["perfect_sim_pass_probability"] = perfect_sim_pass_probability(k / max(n, 1), n, rn)
        rows.append(row)
    return rows


def inside_both_intervals(k: int, n: int, rk: int, rn: int) -> bool:
    """The issue's agreement criterion for k of n simulated and rk of rn real successes:
    each success rate lies inside the other's 95 % Wilson interval."""
    return bool(_inside_both(k / max(n, 1), np.array(wilson_interval(k, n)),
                             rk / max(rn, 1), np.array(wilson_interval(rk, rn))))


def _inside_both(p, interval, rp, rinterval):
    """`inside_both_intervals` on arrays that broadcast: rates p, rp and their (..., 2) intervals."""
    return ((rinterval[..., 0] <= p) & (p <= rinterval[..., 1])
            & (interval[..., 0] <= rp) & (rp <= interval[..., 1]))


def perfect_sim_pass_probability(rate: float, n: int, rn: int) -> float:
    """P(`inside_both_intervals`) for n simulated and rn real episodes when simulation and
    reality share the success probability `rate`: what a simulator identical to reality
    would score on the criterion (exact, over both binomial counts)."""
    from scipy.stats import binom

    ks, rks = np.arange(n + 1), np.arange(rn + 1)
    sim = np.array([wilson_interval(k, n) for k in ks])  # (n + 1, 2), each count's interval once
    real = np.array([wilson_interval(r, rn) for r in rks])  # (rn + 1, 2)
    inside = _inside_both((ks / max(n, 1))[:, None], sim[:, None], (rks / max(rn, 1))[None, :], real[None])  # all pairs
    return float(binom.pmf(ks, n, rate) @ inside.astype(float) @ binom.pmf(rks, rn, rate))


def choose_terrains(rates, targets=SimRealConfig.screen_targets) -> list[int]:
    """The paper's choice of Fig. 5's terrains from screened candidates: for each target
    success rate in turn, the unused candidate whose screened rate (`rates`, (C,)) is
    nearest (ties: the lower index). Returns one candidate index per target."""
    rates = np.asarray(rates, float)
    if len(rates) < len(targets):
        raise ValueError(f"rates: {len(rates)} candidates cannot give {len(targets)} terrains")
    chosen: list[int] = []
    for t in targets:
        gap = np.abs(rates - float(t))
        gap[chosen] = np.inf
        chosen.append(int(np.argmin(gap)))
    return chosen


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
        if not os.path.isfile(os.path.join(cfg.package, "emu_controller", "model.json")):
            raise ValueError(f"--package {cfg.package!r}: not an exported controller package (no "
                             "emu_controller/model.json in it; emu export writes one)")
        cloned = ClonedController(cfg.package, f"Cloned ({os.path.basename(os.path.normpath(cfg.package))})")
        cloned.reset(1)  # its code and model file checked now, before the fit (ValueError naming the file)
        out.append(cloned)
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


def _episodes(cfg: SimRealConfig, ctrl, terrains, index, robot, physics, seed: int, scale):
    """`ctrl`'s episodes on terrains[index] (native MuJoCo with `robot`, `physics`; keys and
    sensor noise from `seed`), on the workers of `scale` if given: the same episodes."""
    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.sharded import run_episodes_sharded
    from emu_mjx import make_backend

    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=seed)
    if scale is not None:
        return run_episodes_sharded(ctrl, terrains, ec, scale=scale, terrain_index=index, robot=robot, physics=physics,
                                    sensor_seed=seed)
    sense = make_sensor(terrains, seed=seed) if ctrl.needs_frames else None
    return run_episodes(ctrl, make_backend("native", terrains, robot, physics), index, ec, sense=sense)


def _terrains(cfg: SimRealConfig, controllers, progress: bool, scale):
    """(Fig. 5's terrains, the screening's record or None): the first `cfg.terrains`
    sequences, or with `cfg.screen_terrains` the paper's choice among that many candidates,
    screened in the nominal simulator by the cloned controller (else Default MDP)."""
    from emu_mjx import PhysicsParams, RobotParams, build_terrain, random_sequence_specs

    if not cfg.screen_terrains:
        return [build_terrain(s) for s in random_sequence_specs(cfg.terrains, seed=cfg.terrain_seed)], None
    candidates = [build_terrain(s) for s in random_sequence_specs(cfg.screen_terrains, seed=cfg.terrain_seed)]
    judge = controllers[-1]
    index = np.repeat(np.arange(len(candidates)), cfg.screen_episodes)
    res = _episodes(cfg, judge, candidates, index, RobotParams(), PhysicsParams(), SCREEN_SEED, scale)
    rates = [float(np.mean(res.outcome[index == c] == "goal")) for c in range(len(candidates))]
    chosen = choose_terrains(rates, cfg.screen_targets)
    if progress:
        print(f"[emu simreal] screened {len(candidates)} candidate sequences with {judge.name} "
              f"({cfg.screen_episodes} nominal-sim episodes each); chose candidates {chosen} at rates "
              f"{[round(rates[c], 2) for c in chosen]} for targets {[round(t, 2) for t in cfg.screen_targets]}", flush=True)
    screening = {"controller": judge.name, "episodes": cfg.screen_episodes, "seed": SCREEN_SEED, "rates": rates,
                 "chosen": chosen, "targets": list(cfg.screen_targets),
                 "specs": [candidates[c].spec.to_json() for c in chosen]}
    return [candidates[c] for c in chosen], screening


def _calibration(cfg: SimRealConfig, proxy, out: str, progress: bool):
    """(calibrated RobotParams, fits, the chosen fit's dict, nominal loss or None): fitted
    here (`_fit`) or read from `cfg.calibration`."""
    import json

    from emu_mjx import PhysicsParams, RobotParams

    if cfg.calibration is None:
        calibrated, fits, best, nominal_loss = _fit(cfg, proxy, out, progress)
        return calibrated, [f.to_dict() for f in fits], best.to_dict(), nominal_loss
    try:
        with open(cfg.calibration) as f:
            saved = json.load(f)
    except OSError as e:
        raise ValueError(f"calibration: cannot read {cfg.calibration!r} ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"calibration: {cfg.calibration!r} is not a JSON file ({e})") from None
    if not isinstance(saved, dict) or "calibrated_robot" not in saved:
        raise ValueError(f"calibration: {cfg.calibration!r} has no 'calibrated_robot' (expected emu sysid's "
                         f"sysid.json or a simreal.json)")
    fits = saved.get("fits") or ([saved["fit"]] if "fit" in saved else [])
    best = saved.get("fit") or next((f for f in fits if f.get("method") == saved.get("calibrated_by")), None)
    if progress:
        print(f"[emu simreal] calibrated robot read from {cfg.calibration}", flush=True)
        note = timestep_note(saved, PhysicsParams().timestep)
        if note:
            print(f"[emu simreal] note: {note}", flush=True)
    nominal = RobotParams().to_dict()
    unknown = sorted(set(saved["calibrated_robot"]) - set(nominal))
    if unknown:
        raise ValueError(f"calibration: {cfg.calibration!r} names {unknown}, which are not RobotParams fields")
    robot = RobotParams.from_dict({**nominal, **saved["calibrated_robot"]})  # fields it lacks stay nominal
    return robot, fits, best, saved.get("nominal_loss")


def timestep_note(saved: dict, episode_timestep: float) -> str | None:
    """A warning when a read calibration (sysid.json) was fitted at another time step than
    the episodes run at: its parameters then describe the robot, not this simulator."""
    fitted = (saved.get("physics") or {}).get("timestep")
    if fitted is None or math.isclose(fitted, episode_timestep):
        return None
    return (f"it was fitted with a {fitted} s step and the episodes run at {episode_timestep} s; a calibration "
            f"for this simulator is fitted at its own step (docs/sysid.md)")


def run_simreal_experiment(cfg: SimRealConfig, out: str, progress: bool = True, scale=None) -> dict:
    """Run the experiment into folder `out`: logs, fit, episodes, simreal.json, simreal.md,
    simreal.png; episodes (native) on the workers of `scale` (`search.distributed.Scale`)
    when given, the same episodes as in this process. Returns the summary dict."""
    from emu_mjx import PhysicsParams, RobotParams
    from emu_mjx.reality import hidden_reality

    controllers = _controllers(cfg)  # a bad package is refused before any folder or fit
    proxy = hidden_reality(cfg.proxy_seed)
    if cfg.calibration is None:  # the fit writes its logs in `out`; a calibration file is read first
        os.makedirs(out, exist_ok=True)
    calibrated, fits, best, nominal_loss = _calibration(cfg, proxy, out, progress)
    os.makedirs(out, exist_ok=True)
    terrains, screening = _terrains(cfg, controllers, progress, scale)
    worlds = {WORLDS[0]: (RobotParams(), PhysicsParams(), cfg.sim_episodes),
              WORLDS[1]: (proxy.robot, proxy.physics, cfg.real_episodes),
              WORLDS[2]: (calibrated, PhysicsParams(), cfg.sim_episodes)}
    counts = {}
    for ctrl in controllers:
        for world, (robot, physics, n) in worlds.items():
            k = np.repeat(np.arange(len(terrains)), n)
            res = _episodes(cfg, ctrl, terrains, k, robot, physics, WORLDS.index(world), scale)
            for t in range(len(terrains)):
                counts[(ctrl.name, t, world)] = (int(np.sum(res.outcome[k == t] == "goal")), n)
            if progress:
                print(f"[emu simreal] {ctrl.name} / {world}: {res.successes}/{res.n} "
                      f"({', '.join(str(counts[(ctrl.name, t, world)][0]) for t in range(len(terrains)))} per terrain)",
                      flush=True)
    rows = agreement_rows(counts)
    summary = {"config": dataclasses.asdict(cfg), "proxy_label": proxy.label, "hidden_truth": proxy.to_dict(),
               "calibrated_robot": calibrated.to_dict(), "fit": best, "nominal_loss": nominal_loss,
               "fits": fits, "screening": screening, "rows": rows}
    atomic_write_json(os.path.join(out, "simreal.json"), summary)
    simreal_chart(rows, os.path.join(out, "simreal.png"))
    lines = _markdown(rows, proxy.label, screening) + [""] + fit_markdown(summary)
    atomic_write(os.path.join(out, "simreal.md"), "\n".join(lines) + "\n")
    return summary


def fit_markdown(summary: dict) -> list[str]:
    """The calibration against the proxy's hidden truth: per fitted parameter the truth, the
    nominal value and each fit's estimate with its relative error; then each fit's final
    loss (over every log), logged actions simulated and wall time."""
    from emu_mjx import RobotParams

    truth, nominal = summary["hidden_truth"]["robot"], RobotParams().to_dict()
    fits = summary.get("fits") or ([summary["fit"]] if summary.get("fit") else [])
    if not fits:
        return ["Calibrated sim: " + ", ".join(f"{k} {v:.4g}" for k, v in summary.get("calibrated_robot", {}).items()
                                               if isinstance(v, (int, float)) and v != nominal.get(k))
                + f" (read from {summary.get('config', {}).get('calibration')}; no fit record)."]
    head = "| parameter | hidden truth | nominal | " + " | ".join(f"{f['method']} (error)" for f in fits) + " |"
    lines = [head, "|---|---:|---:|" + "---:|" * len(fits)]
    for j, p in enumerate(fits[0]["params"]):
        cells = [f"{f['theta'][j]:.4g} ({100 * (f['theta'][j] - truth[p]) / truth[p]:+.1f} %)" for f in fits]
        lines.append(f"| {p} | {truth[p]:.4g} | {nominal[p]:.4g} | " + " | ".join(cells) + " |")
    lines += ["", "| fit | final loss (all logs) | logged actions simulated | wall s |", "|---|---:|---:|---:|"]
    if summary.get("fit"):
        nominal_loss = summary.get("nominal_loss")
        lines.insert(0, f"Calibrated sim: {summary['fit']['method']} (the lowest final loss)."
                        + (f" Loss of the nominal model over every log: {nominal_loss:.3f}." if nominal_loss is not None else "")
                        + (f" Read from {summary['config']['calibration']}." if summary.get("config", {}).get("calibration") else "")
                        + "\n")
    lines += [f"| {f['method']} | {f['loss']:.3f} | {f['history'][-1]['rollouts']:,} | {f['history'][-1]['wall_s']:.0f} |"
              for f in fits]
    return lines


def _markdown(rows: list[dict], label: str, screening: dict | None = None) -> list[str]:
    lines = [f"Reality here is a {label}.", ""]
    if screening:
        rates = ", ".join(f"{100 * screening['rates'][c]:.0f} %" for c in screening["chosen"])
        lines += [f"Terrains chosen as the paper chose them: {len(screening['rates'])} candidate sequences screened "
                  f"with {screening['controller']} in the nominal sim ({screening['episodes']} episodes each, seed "
                  f"{screening['seed']}, not the episodes below); kept candidates {screening['chosen']} (screened "
                  f"rates {rates}) for the "
                  f"target rates {', '.join(f'{100 * t:.0f} %' for t in screening['targets'])}.", ""]
    lines += ["| controller | terrain | world | success | 95 % Wilson | Fisher p vs proxy | inside both intervals | "
              "a perfect sim passes |", "|---|---:|---|---:|---|---:|---|---:|"]
    for r in rows:
        p = f"{r['fisher_p_vs_proxy']:.3f}" if "fisher_p_vs_proxy" in r else ""
        inside = {True: "yes", False: "NO"}.get(r.get("difference_inside_both_intervals"), "")
        chance = f"{100 * r['perfect_sim_pass_probability']:.0f} %" if "perfect_sim_pass_probability" in r else ""
        lines.append(f"| {r['controller']} | {r['terrain'] + 1} | {r['world']} | {r['successes']}/{r['n']} "
                     f"({100 * r['rate']:.0f} %) | {100 * r['wilson'][0]:.0f}-{100 * r['wilson'][1]:.0f} % | {p} | "
                     f"{inside} | {chance} |")
    for world in (WORLDS[0], WORLDS[2]):
        cells = [r for r in rows if r["world"] == world and "difference_inside_both_intervals" in r]
        if cells:
            hits = sum(r["difference_inside_both_intervals"] for r in cells)
            everywhere = float(np.prod([r["perfect_sim_pass_probability"] for r in cells]))
            lines += ["", f"{world}: inside both intervals in {hits} of {len(cells)} cells; a simulator identical to "
                          f"reality, at these rates and episode counts, would be inside in all {len(cells)} with "
                          f"probability {100 * everywhere:.2g} % (in {sum(r['perfect_sim_pass_probability'] for r in cells):.1f} "
                          f"cells on average)."]
    return lines


def add_sysid_arguments(p: argparse.ArgumentParser) -> None:
    """`emu sysid` flags (building them imports no simulator: `emu -h` stays light)."""
    p.add_argument("--logs", required=True, metavar="DIR", help="folder of robot logs (*.parquet; *.csv + terrains.json)")
    p.add_argument("--params", default="friction,motor_torque,chassis_mass,wheel_radius",
                   help="comma list of RobotParams fields to fit (emu_mjx.sysid.PARAMETERS; docs/sysid.md)")
    p.add_argument("--fit-steps", type=int, default=40, help="Adam steps of the fit")
    p.add_argument("--steps", dest="fit_steps", type=int, action=DeprecatedAlias, new="--fit-steps")  # the old spelling
    p.add_argument("--learning-rate", type=float, default=0.15, help="Adam step size in the bounded transform's space")
    p.add_argument("--fit-batch", type=int, default=0, help="logged actions per Adam step (0: all)")
    p.add_argument("--batch", dest="fit_batch", type=int, action=DeprecatedAlias, new="--fit-batch")  # the old spelling
    p.add_argument("--lm-steps", type=int, default=8,
                   help="also fit by Levenberg-Marquardt with this many iterations (0: not)")
    p.add_argument("--cem", action="store_true", help="also fit by the cross-entropy method, for comparison")
    p.add_argument("--cem-steps", type=int, default=None, help="CEM iterations with --cem (default: --fit-steps)")
    p.add_argument("--tangent-clip", type=float, default=3.0,
                   help="Adam's and LM's cap on each logged action's tangent, times the median over the logs "
                        "(0: none, the exact gradient; docs/sysid.md)")
    p.add_argument("--timestep", default="0.01",
                   help="time step (s) of the fitted simulator, or 'auto': the coarsest of 0.01, 0.005, 0.0025 "
                        "after which halving lowers the loss at the nominal model by less than 1 %% (docs/sysid.md)")
    p.add_argument("--iterations", type=int, default=0,
                   help="its solver iterations (0: 4 at 0.01 s, scaled with 1 / time step)")
    p.add_argument("--tolerance", type=float, default=0.05,
                   help="a parameter direction counts as identified when the fits agree along it within this "
                        "(fraction; needs two or more fits)")
    p.add_argument("--out", default="out/sysid", metavar="DIR", help="output folder (sysid.json)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run_sysid(args: argparse.Namespace) -> int:
    """Fit the chosen parameters to the logs; write the calibrated RobotParams."""
    from emu_mjx import PhysicsParams, RobotParams
    from emu_mjx.robot_logs import read_log_dir
    from emu_mjx.sysid import (
        DifferentiableRollout,
        SysidConfig,
        calibrated_robot,
        choose_timestep,
        fit_and_compare,
        fits_spread,
        fitted_physics,
        identifiability,
        timestep_study,
    )

    check_count(args.fit_steps, "--fit-steps")  # before any fit runs or any log is read, naming the flag
    check_count(args.fit_batch, "--fit-batch", 0)
    cem_steps = args.fit_steps if args.cem_steps is None else args.cem_steps
    check_count(cem_steps, "--cem-steps")
    if not (math.isfinite(args.learning_rate) and args.learning_rate > 0):
        raise ValueError(f"--learning-rate: expected a finite number > 0, got {args.learning_rate}")
    if args.lm_steps < 0:
        raise ValueError(f"--lm-steps: expected >= 0 iterations, got {args.lm_steps}")
    if not 0 < args.tolerance < 1:
        raise ValueError(f"--tolerance: expected a fraction in (0, 1), got {args.tolerance}")
    if not (math.isfinite(args.tangent_clip) and args.tangent_clip >= 0):
        raise ValueError(f"--tangent-clip: expected a finite number >= 0 (0: no cap), got {args.tangent_clip}")
    timestep = _timestep_flag(args.timestep)
    if args.iterations < 0:
        raise ValueError(f"--iterations: expected >= 0, got {args.iterations}")
    cfg = SysidConfig(params=tuple(p for p in args.params.split(",") if p), steps=args.fit_steps,
                      learning_rate=args.learning_rate, batch=args.fit_batch, tangent_clip=args.tangent_clip)
    log = read_log_dir(args.logs)
    print(f"[emu sysid] {len(log)} logged actions from {log.source}")
    study, ro = [], None
    if timestep == "auto":
        study, rollouts = timestep_study(log, RobotParams(), PhysicsParams(), cfg, AUTO_TIMESTEPS, iterations=args.iterations)
        timestep = choose_timestep(study)
        ro = rollouts[[r["timestep"] for r in study].index(timestep)]  # its compiled programs serve the fit
        print("[emu sysid] loss at the nominal model per time step: " + ", ".join(
            f"{r['timestep']} s {r['loss_nominal']:.3f}" for r in study) + f"; fitting at {timestep} s")
    if ro is None:
        ro = DifferentiableRollout(log.terrains, RobotParams(), fitted_physics(timestep, args.iterations), cfg)
    physics = ro.physics
    print(f"[emu sysid] fitted simulator: time step {physics.timestep} s, {physics.iterations} solver iterations")
    fits, best = fit_and_compare(ro, log, args.lm_steps, cem_steps if args.cem else 0, progress=not args.no_progress)
    ident = identifiability(ro, log, best.theta)
    if len(fits) > 1:
        for d, spread in zip(ident["directions"], fits_spread(ident, [f.theta for f in fits])):
            d.update(fits_spread=spread, identified=bool(spread <= args.tolerance))
    result = {"logs": os.path.abspath(args.logs), "source": log.source, "n_actions": len(log),
              "physics": physics.to_dict(), "timestep_study": study, "fits": [f.to_dict() for f in fits],
              "calibrated_by": best.method, "tangent_clip": cfg.tangent_clip,
              "identifiability": ident, "tolerance": args.tolerance,
              "calibrated_robot": calibrated_robot(RobotParams(), cfg.params, best.theta).to_dict()}
    for f in fits:
        vals = ", ".join(f"{p} {v:.4g}" for p, v in zip(cfg.params, f.theta))
        print(f"[emu sysid] {f.method}: {vals}; loss {f.loss:.3f}; {f.history[-1]['rollouts']} rollouts, "
              f"{f.history[-1]['wall_s']:.1f} s")
    for line in identifiability_lines(ident, args.tolerance):
        print("[emu sysid] " + line)
    path = atomic_write_json(os.path.join(args.out, "sysid.json"), result)
    print(f"[emu sysid] wrote {path}")
    return 0


AUTO_TIMESTEPS = (0.01, 0.005, 0.0025)  # s: `emu sysid --timestep auto` tries these, coarsest first


def _timestep_flag(text: str):
    """--timestep: 'auto' or a step > 0 s."""
    if str(text).strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"--timestep: expected a time step > 0 s or 'auto', got {text!r}")
    return value


def identifiability_lines(ident: dict, tolerance: float) -> list[str]:
    """What the logs pin: per parameter its Fisher error; per direction (weakest first) its
    combination, Fisher error and, with two or more fits, how far apart they ended on it."""
    lines = ["relative standard error (Fisher, from the noise): " + ", ".join(
        f"{p} {100 * s:.2f} %" for p, s in zip(ident["params"], ident["relative_se"]))]
    for d in ident["directions"]:
        tail = ""
        if "fits_spread" in d:
            verdict = "identified" if d["identified"] else f"NOT identified (fits more than {100 * tolerance:g} % apart)"
            tail = f"; the fits {100 * d['fits_spread']:.1f} % apart: {verdict}"
        lines.append(f"  {d['name']}: Fisher {100 * d['se']:.2f} %{tail}")
    return lines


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
    p.add_argument("--screen-terrains", type=int, default=d.screen_terrains,
                   help="choose the four terrains as the paper did, from this many candidate sequences screened in "
                        "the nominal sim (0: the first four)")
    p.add_argument("--screen-episodes", type=int, default=d.screen_episodes,
                   help="nominal-sim episodes per screened candidate")
    p.add_argument("--calibration", default=None, metavar="FILE",
                   help="use this fit of the proxy's logs (emu sysid's sysid.json, or a simreal.json) instead of fitting")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run the episodes on this many local worker processes; the same episodes (default: this process)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run_simreal(args: argparse.Namespace) -> int:
    cfg = SimRealConfig(sim_episodes=args.sim_episodes, real_episodes=args.real_episodes,
                        log_actions=args.log_actions, fit_steps=args.fit_steps, fit_batch=args.fit_batch,
                        lm_steps=args.lm_steps, cem=args.cem, cem_steps=args.cem_steps, package=args.package,
                        screen_terrains=args.screen_terrains, screen_episodes=args.screen_episodes,
                        calibration=args.calibration)
    scale = None
    if args.workers is not None:
        from search.distributed import Scale

        scale = Scale(workers=args.workers)
    run_simreal_experiment(cfg, args.out, progress=not args.no_progress, scale=scale)
    print(f"[emu simreal] wrote {os.path.join(args.out, 'simreal.md')} and simreal.png")
    return 0
