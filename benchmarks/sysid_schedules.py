"""Adam's step schedule against CEM on the same proxy logs (issue 16): does a schedule bring
the gradient fit to the derivative-free one's error?

N proxy logs on random stepfield sequences (`benchmarks/sysid.py`'s, four hidden
parameters and the unmodelled time step), fitted from the nominal model in one process:
optax Adam with the default cosine decay from 0.15 (`emu_mjx.sysid.fit_gradient`), with a
cosine from 0.05, Adam 0.15 followed by optax's ``reduce_on_plateau`` (factor 0.5,
patience 1, on the loss over all logs), and CEM (`fit_cem`). Each row: the best loss over
all logs, the logged actions simulated to reach it (1 + P per log per Adam step, 1 per CEM
draw) and the parameter errors against the hidden truth.

    python benchmarks/sysid_schedules.py [--logs 48] [--steps 16] [--cem-steps 8]

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
from _device import cpu_name, gpu_name
from sysid import _logs

PARAMS = ("friction", "motor_torque", "chassis_mass", "wheel_radius")


def _plateau_fit(ro, full, steps: int, lr: float) -> list[dict]:
    """Adam ``lr`` then reduce_on_plateau on z from the nominal model: per step loss and theta."""
    import jax
    import jax.numpy as jnp
    import optax

    from emu_mjx.sysid import step_value_and_grad

    z = jnp.asarray(ro.to_z(ro.nominal), full.end.dtype)
    opt = optax.chain(optax.adam(lr), optax.contrib.reduce_on_plateau(factor=0.5, patience=1))
    state, path = opt.init(z), []
    for _ in range(steps):
        theta, pullback = jax.vjp(ro.to_theta, z)
        loss, g_theta = step_value_and_grad(ro, theta, full)  # as fit_gradient steps (the tangent cap)
        path.append({"loss": float(loss), "theta": np.asarray(theta)})
        updates, state = opt.update(pullback(jnp.asarray(g_theta, z.dtype))[0], state, value=loss)
        z = optax.apply_updates(z, updates)
    return path


def _row(name: str, path: list[dict], per_step: int, truth) -> dict:
    i = int(np.argmin([h["loss"] for h in path]))
    theta = np.asarray(path[i]["theta"], np.float64)
    return {"fit": name, "best_loss": path[i]["loss"], "actions_to_best": (i + 1) * per_step,
            "rel_error": (np.abs(theta - truth) / truth).tolist()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=48)
    ap.add_argument("--steps", type=int, default=16, help="Adam steps per schedule")
    ap.add_argument("--cem-steps", type=int, default=8)
    args = ap.parse_args(argv)
    if min(args.logs, args.steps, args.cem_steps) < 1:
        ap.error("--logs, --steps, --cem-steps: expected integers >= 1")
    from emu_mjx import RobotParams
    from emu_mjx.scene import PhysicsParams
    from emu_mjx.sysid import DifferentiableRollout, SysidConfig, fit_cem, fit_gradient, log_batch

    proxy, log = _logs(args.logs, 0, PARAMS, "stepfields", True)
    truth = np.array([getattr(proxy.robot, p) for p in PARAMS])
    cfg = SysidConfig(params=PARAMS, steps=args.steps)
    ro = DifferentiableRollout(log.terrains, RobotParams(), PhysicsParams(), cfg)
    full = log_batch(log, ro.robot, ro.physics)
    truth_loss = float(np.asarray(ro.population_loss(truth[None], full))[0])
    per_step = (1 + len(PARAMS)) * args.logs
    rows = []
    for name, lr in (("Adam, cosine from 0.15 (default)", cfg.learning_rate), ("Adam, cosine from 0.05", 0.05)):
        fit = fit_gradient(ro.with_config(dataclasses.replace(cfg, learning_rate=lr)), log)
        rows.append(_row(name, fit.history[:-1], per_step, truth))  # the last entry is the end point's forward loss
        print(rows[-1], flush=True)
    rows.append(_row("Adam 0.15 + reduce_on_plateau(0.5, patience 1)", _plateau_fit(ro, full, args.steps, 0.15),
                     per_step, truth))
    print(rows[-1], flush=True)
    cem = fit_cem(ro.with_config(dataclasses.replace(cfg, steps=args.cem_steps)), log)
    rows.append(_row(f"CEM, {args.cem_steps} iterations of {cfg.population}", cem.history, cfg.population * args.logs,
                     truth))
    print(rows[-1], flush=True)
    device = gpu_name() or cpu_name()
    print(f"\n{args.logs} proxy logs, {device}; loss at the hidden truth {truth_loss:.2f}")
    print("| fit | best loss | logged actions to it | " + " | ".join(PARAMS) + " |")
    print("|---|---:|---:|" + "---:|" * len(PARAMS))
    for r in rows:
        print(f"| {r['fit']} | {r['best_loss']:.2f} | {r['actions_to_best']:,} | "
              + " | ".join(f"{100 * e:.1f} %" for e in r["rel_error"]) + " |")
    print("JSON " + json.dumps({"benchmark": "sysid_schedules", "device": device, "logs": args.logs,
                                "truth_loss": truth_loss, "rows": rows}))


if __name__ == "__main__":
    main()
