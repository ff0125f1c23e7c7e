"""System identification through MJX: gradient steps/s and rollouts/s of the differentiable
rollout against the forward-only rollout of the same batch; optionally a whole fit.

Speed (always): B logged actions from the reality proxy (emu_mjx.reality) on random
stepfield sequences; per batch size, the forward-only loss (MJX), the loss with its
gradient over P parameters (forward-mode JVPs under jax.grad, emu_mjx.sysid) and, with
--backend native, MuJoCo C rollouts of the same actions (no gradient) for comparison.

Fit (--fit-logs N): N proxy logs, fitted from the nominal model by optax Adam, by
Levenberg-Marquardt (forward-mode Jacobian) and by the cross-entropy method (--fits); errors of every fitted parameter against the proxy's hidden truth,
rollouts, wall time, and the Fisher standard errors (identifiability).

    python benchmarks/sysid.py --batch 8,32                   # CPU
    python benchmarks/sysid.py --batch 256,2048 --fit-logs 200 # one GPU

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
from _device import cpu_name, gpu_name  # noqa: E402


def _logs(n: int, seed: int, params, terrains: str, unmodelled: bool, mid_interval: float | None = None):
    from emu_mjx import flat_spec, random_sequence_specs
    from emu_mjx.reality import drive_logs, hidden_reality

    specs = [flat_spec()] * 8 if terrains == "flat" else list(random_sequence_specs(8, seed=777))
    proxy = hidden_reality(seed, perturb=params, unmodelled=unmodelled)
    return proxy, drive_logs(proxy, specs, n, seed=seed, mid_interval=mid_interval)


def _time(fn, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def speed_rows(batches, params, repeats: int, backend: str, terrains: str) -> list[dict]:
    import jax

    from emu_mjx import RobotParams
    from emu_mjx.scene import PhysicsParams
    from emu_mjx.sysid import DifferentiableRollout, SysidConfig, clipped_value_and_grad, log_batch, population_size

    rows = []
    device = gpu_name() or cpu_name()
    for B in batches:
        proxy, log = _logs(B, 0, params, terrains, False)
        cfg = SysidConfig(params=tuple(params))
        ro = DifferentiableRollout(log.terrains, RobotParams(), PhysicsParams(), cfg)
        batch = log_batch(log, ro.robot, ro.physics)
        theta = ro.nominal
        population = np.repeat(theta[None], population_size(1), 0)  # the smallest compiled population
        fwd = lambda: jax.block_until_ready(ro.population_loss(population, batch))  # noqa: E731
        grad = lambda: jax.block_until_ready(ro.value_and_grad(theta, batch))  # noqa: E731
        capped = lambda: clipped_value_and_grad(ro, theta, batch)  # noqa: E731  (Adam's default: the tangent cap)
        for name, fn, n in ((f"mjx forward loss (a population of {len(population)})", fwd, len(population) * B),
                            (f"mjx loss + gradient ({len(params)} params)", grad, B),
                            (f"mjx loss + capped gradient ({len(params)} params)", capped, B)):
            first, t = _time(fn, repeats)
            rows.append({"what": name, "device": device, "batch": B, "first_call_s": round(first, 2),
                         "seconds": round(t, 4), "rollouts_per_s": round(n / t, 1),
                         "gradient_steps_per_s": round(1 / t, 2) if "gradient" in name else None})
            print(rows[-1], flush=True)
        if backend == "native":
            from emu_mjx.sim import RestState
            from emu_mjx.sim_native import NativeBackend
            from emu_mjx.terrain import build_terrain

            be = NativeBackend([build_terrain(s) for s in log.terrains])
            qpos = np.zeros((B, 11))
            qpos[:, :7] = np.asarray(batch.qpos0[:, :7])
            keys = np.zeros((B, 2), np.uint32)
            run = lambda: be.run_actions(log.terrain_id, RestState(qpos, np.zeros((B, 10))), log.action, keys)  # noqa: E731
            first, t = _time(run, repeats)
            rows.append({"what": "native forward rollouts", "device": cpu_name(), "batch": B,
                         "first_call_s": round(first, 2), "seconds": round(t, 4), "rollouts_per_s": round(B / t, 1),
                         "gradient_steps_per_s": None})
            print(rows[-1], flush=True)
    return rows


def fit_rows(n_logs: int, params, steps: int, cem_steps: int, terrains: str, unmodelled: bool, seed: int,
             fit_batch: int = 0, lm_steps: int = 8, fits=("gradient", "lm", "cem"), fit_physics=None,
             learning_rate: float = 0.15, mid_interval: float | None = None, tangent_clip: float = 3.0) -> dict:
    from emu_mjx import RobotParams
    from emu_mjx.scene import PhysicsParams
    from emu_mjx.sysid import (
        DifferentiableRollout,
        SysidConfig,
        fit_cem,
        fit_gradient,
        fit_levenberg_marquardt,
        identifiability,
    )

    proxy, log = _logs(n_logs, seed, params, terrains, unmodelled, mid_interval)
    truth = np.array([getattr(proxy.robot, p) for p in params])
    cfg = SysidConfig(params=tuple(params), steps=steps, batch=fit_batch, learning_rate=learning_rate,
                      tangent_clip=tangent_clip)
    physics = fit_physics or PhysicsParams()
    ro = DifferentiableRollout(log.terrains, RobotParams(), physics, cfg)
    out = {"logs": n_logs, "fit_batch": fit_batch, "terrains": terrains, "unmodelled": unmodelled, "params": list(params),
           "truth": truth.tolist(), "nominal": ro.nominal.tolist(), "seed": seed, "learning_rate": learning_rate,
           "mid_interval_s": log.extra.get("mid_interval_s"), "tangent_clip": tangent_clip,
           "fit_physics": physics.to_dict(), "proxy_physics": proxy.physics.to_dict()}
    for key, fit in (("gradient", lambda: fit_gradient(ro, log, progress=True)),
                     ("lm", lambda: fit_levenberg_marquardt(ro.with_config(dataclasses.replace(cfg, steps=lm_steps)), log,
                                                            progress=True)),
                     ("cem", lambda: fit_cem(ro.with_config(dataclasses.replace(cfg, steps=cem_steps)), log, progress=True))):
        if key not in fits:
            continue
        r = fit()
        out[key] = {"theta": r.theta.tolist(), "loss": r.loss, "rel_error": (np.abs(r.theta - truth) / truth).tolist(),
                    "rollouts": r.history[-1]["rollouts"], "wall_s": r.history[-1]["wall_s"],
                    "curve": [(h["rollouts"], h["loss"]) for h in r.history]}
        print(key, out[key]["theta"], out[key]["rel_error"], out[key]["loss"], flush=True)
    out["truth_loss"] = float(np.asarray(ro.population_loss(truth[None], _full(ro, log)))[0])
    out["identifiability_at_truth"] = identifiability(ro, log, truth)
    _direction_errors(out, truth)
    for key in ("gradient", "lm"):
        if key in out and "cem" in out:
            reach = [r for r, loss in out[key]["curve"] if loss <= out["cem"]["loss"]]
            out[f"{key}_rollouts_to_cem_final_loss"] = reach[0] if reach else None
    return out


def timestep_rows(n_logs: int, params, terrains: str, unmodelled: bool, seed: int, timesteps) -> list[dict]:
    """`emu_mjx.sysid.timestep_study` over the proxy's logs: the loss at the nominal
    parameters (what a user can compute) and at the hidden truth, per time step."""
    from emu_mjx import RobotParams
    from emu_mjx.scene import PhysicsParams
    from emu_mjx.sysid import SysidConfig, timestep_study

    proxy, log = _logs(n_logs, seed, params, terrains, unmodelled)
    truth = np.array([getattr(proxy.robot, p) for p in params])
    rows, _ = timestep_study(log, RobotParams(), PhysicsParams(), SysidConfig(params=tuple(params)), timesteps, truth)
    for r in rows:
        r["loss_truth"] = r.pop("loss_theta")
        print(r, flush=True)
    return rows


def _direction_errors(out: dict, truth) -> None:
    """Each fit's error along every Fisher direction at the truth (direction . log(fit / truth),
    about a relative error), and how far apart the fits ended on each (`fits_spread`)."""
    from emu_mjx.sysid import fits_spread

    ident = out["identifiability_at_truth"]
    V = np.array([d["direction"] for d in ident["directions"]])
    keys = [k for k in ("gradient", "lm", "cem") if k in out]
    for k in keys:
        out[k]["direction_error"] = (V @ np.log(np.asarray(out[k]["theta"]) / truth)).tolist()
    if len(keys) > 1:
        out["fits_spread"] = fits_spread(ident, [out[k]["theta"] for k in keys])


def _fitted(timestep, iterations):
    from emu_mjx.scene import PhysicsParams
    from emu_mjx.sysid import fitted_physics

    return fitted_physics(PhysicsParams().timestep if timestep is None else timestep, iterations or 0)


def _full(ro, log):
    from emu_mjx.sysid import log_batch

    return log_batch(log, ro.robot, ro.physics)


def _print_fit(fit: dict, params) -> None:
    """The fit's tables: each optimiser's parameter errors, and each Fisher direction's error."""
    keys = [k for k in ("gradient", "lm", "cem") if k in fit]
    print()
    print("| optimiser | " + " | ".join(f"{p} error" for p in params) + " | final loss | rollouts | wall s |")
    print("|---|" + "---:|" * (len(params) + 3))
    for k in keys:
        f = fit[k]
        print(f"| {k} | " + " | ".join(f"{100 * e:.1f} %" for e in f["rel_error"])
              + f" | {f['loss']:.3f} | {f['rollouts']} | {f['wall_s']:.1f} |")
    ident = fit["identifiability_at_truth"]
    print()
    print("| direction (weakest first) | Fisher SE at the truth | fits apart | "
          + " | ".join(f"{k} error" for k in keys) + " |")
    print("|---|---:|---:|" + "---:|" * len(keys))
    for i, d in enumerate(ident["directions"]):
        apart = f"{100 * fit['fits_spread'][i]:.1f} %" if "fits_spread" in fit else ""
        print(f"| {d['name']} | {100 * d['se']:.2f} % | {apart} | "
              + " | ".join(f"{100 * fit[k]['direction_error'][i]:+.1f} %" for k in keys) + " |")
    fp, pp = fit["fit_physics"], fit["proxy_physics"]
    print(f"fitted simulator {fp['timestep']} s / {fp['iterations']} iterations, proxy {pp['timestep']} s / "
          f"{pp['iterations']} iterations, loss at the truth {fit['truth_loss']:.3f}, intermediate poses every "
          f"{fit['mid_interval_s'] or 'none'} s")
    print("Fisher relative SE at the truth: " + ", ".join(
        f"{p} {100 * s:.2f} %" for p, s in zip(params, ident["relative_se"])))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=("mjx", "native"), default="mjx",
                    help="native: also time MuJoCo C rollouts of the same batch (forward only)")
    ap.add_argument("--batch", default="8,32", help="comma list of batch sizes (logged actions per call)")
    ap.add_argument("--params", default="friction,motor_torque,chassis_mass,wheel_radius")
    ap.add_argument("--terrains", choices=("flat", "stepfields"), default="stepfields")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fit-logs", type=int, default=0, help="also fit this many proxy logs (0: no fit)")
    ap.add_argument("--fit-steps", type=int, default=40)
    ap.add_argument("--fit-batch", type=int, default=0, help="logged actions per Adam step (0: all)")
    ap.add_argument("--cem-steps", type=int, default=20)
    ap.add_argument("--lm-steps", type=int, default=8, help="Levenberg-Marquardt iterations")
    ap.add_argument("--fits", default="gradient,lm,cem", help="comma list of the fits to run (gradient = optax Adam)")
    ap.add_argument("--unmodelled", action="store_true", help="the proxy also has a finer time step and solver")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fit-timestep", type=float, default=None,
                    help="time step (s) of the fitted simulator (default: the nominal PhysicsParams)")
    ap.add_argument("--fit-iterations", type=int, default=None,
                    help="solver iterations of the fitted simulator (line search: 1.5x, at least 6)")
    ap.add_argument("--learning-rate", type=float, default=0.15, help="Adam's step size in z")
    ap.add_argument("--mid-interval", type=float, default=None, metavar="S",
                    help="the proxy also logs x, y and yaw every S seconds of each action (default: end poses only)")
    ap.add_argument("--tangent-clip", type=float, default=3.0,
                    help="cap on each logged action's tangent in Adam and LM, times the median (0: none)")
    ap.add_argument("--timestep-study", default="",
                    help="comma list of time steps (s): the loss over --fit-logs logs at the nominal and true "
                         "parameters for each (choosing the fitted simulator's step)")
    args = ap.parse_args(argv)
    try:  # bad flags: one line naming the flag
        study_steps = [float(t) for t in args.timestep_study.split(",") if t]
        _fitted(args.fit_timestep, args.fit_iterations)
    except ValueError as e:
        ap.error(f"--timestep-study / --fit-timestep / --fit-iterations: {e}")
    try:
        from emu_mjx.reality import hidden_reality, mid_record_steps

        mid_record_steps(args.mid_interval, hidden_reality(args.seed, unmodelled=args.unmodelled).physics)
    except ValueError as e:
        ap.error(f"--mid-interval: {e}")
    if not args.tangent_clip >= 0:
        ap.error(f"--tangent-clip: expected >= 0 (0: no cap), got {args.tangent_clip}")
    if any(b >= a for a, b in zip(study_steps, study_steps[1:])):
        ap.error(f"--timestep-study: expected time steps from coarsest to finest, got {args.timestep_study}")
    params = [p for p in args.params.split(",") if p]
    rows = speed_rows([int(b) for b in args.batch.split(",") if b], params, args.repeats, args.backend, args.terrains)
    fit = fit_rows(args.fit_logs, params, args.fit_steps, args.cem_steps, args.terrains, args.unmodelled,
                   args.seed, args.fit_batch, args.lm_steps, args.fits.split(","),
                   _fitted(args.fit_timestep, args.fit_iterations), args.learning_rate,
                   args.mid_interval, args.tangent_clip) if args.fit_logs and args.fits else None
    study = timestep_rows(args.fit_logs, params, args.terrains, args.unmodelled, args.seed, study_steps) if study_steps else []
    print()
    print("| what | device | batch | first call s (compile) | s per call | rollouts/s | gradient steps/s |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        g = "" if r["gradient_steps_per_s"] is None else f"{r['gradient_steps_per_s']:.2f}"
        print(f"| {r['what']} | {r['device']} | {r['batch']} | {r['first_call_s']} | {r['seconds']} | "
              f"{r['rollouts_per_s']:,.1f} | {g} |")
    if fit:
        _print_fit(fit, params)
    if study:
        print()
        print("| fitted simulator's time step s | solver iterations | loss at the nominal model | loss at the truth |")
        print("|---:|---:|---:|---:|")
        for r in study:
            print(f"| {r['timestep']} | {r['iterations']} | {r['loss_nominal']:.3f} | {r['loss_truth']:.3f} |")
    print("JSON " + json.dumps({"benchmark": "sysid", "rows": rows, "fit": fit, "timestep_study": study}))


if __name__ == "__main__":
    main()
