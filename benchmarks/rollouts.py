"""One-second atomic-action rollouts per second (settling included), native MuJoCo vs MJX.

Each rollout is one atomic action from a rest state on a random stepfield sequence:
PhysicsParams.drive_time of driving plus settle_time of braking (150 steps of 10 ms by
default). Compile time of MJX is reported apart from the steady-state rate.

    python benchmarks/rollouts.py                      # CPU: native 1 thread / all threads, small MJX
    python benchmarks/rollouts.py --mjx-batches 1,1024,8192,32768,65536 --native-batches ""   # on a GPU

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time

import numpy as np
from _device import cpu_name  # noqa: E402


def _device_name() -> str:
    try:
        import jax

        d = jax.devices()[0]
        return f"{d.platform}:{d.device_kind}"
    except Exception:  # pragma: no cover - jax missing
        return "cpu"




def _start_states(backend, n_terrains: int, batch: int, seed: int):
    import jax

    rng = np.random.default_rng(seed)
    k = rng.integers(0, n_terrains, batch)
    poses = np.stack([rng.uniform(1.0, 4.3, batch), rng.uniform(0.35, 0.75, batch), rng.uniform(-0.5, 0.5, batch)], 1)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    return k, backend.teleport(k, poses, keys).state, rng.integers(0, 8, batch), keys


# name: (exact sphere-box contact, PhysicsParams.max_contacts, description)
MJX_VARIANTS = {
    "default": (True, 16, "exact sphere-box contact, 16 contacts to the solver"),
    "generic-16": (False, 16, "MJX's sphere-convex routine, 16 contacts to the solver"),
    "generic-all": (False, 0, "MJX's sphere-convex routine, every candidate pair to the solver (before 2026-12-12 10:40)"),
}


def bench(backend, n_terrains: int, batch: int, repeats: int, seed: int = 0) -> dict:
    t0 = time.perf_counter()
    k, states, actions, keys = _start_states(backend, n_terrains, batch, seed)
    first = time.perf_counter() - t0  # includes compilation for MJX (teleport shares the function)
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        res = backend.run_actions(k, states, actions, keys)
        np.asarray(res.state.qpos)
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    steps = backend.physics.action_steps
    return {
        "batch": batch,
        "first_call_s": round(first, 3),
        "seconds": round(t, 4),
        "rollouts_per_s": round(batch / t, 1),
        "steps_per_s": round(batch * steps / t, 1),
        "node_expansions_per_s": round(batch / t / 8, 1),
        "goal_fraction": float(np.mean(res.outcome == 1)),
        "flipped_fraction": float(np.mean(res.outcome == 2)),
        "pose": res.pose,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--native-batches", default="1,64,512")
    ap.add_argument("--native-threads", default=f"1,{os.cpu_count()}")
    ap.add_argument("--mjx-batches", default="1,64")
    ap.add_argument("--terrains", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mjx-variants", default="default",
                    help="comma list of MJX contact set-ups, compared side by side: "
                         + ", ".join(f"{k} ({v[2]})" for k, v in MJX_VARIANTS.items()))
    args = ap.parse_args(argv)

    from emu_mjx import build_terrain, random_sequence_specs
    from emu_mjx.sim_native import NativeBackend

    terrains = [build_terrain(s) for s in random_sequence_specs(args.terrains, seed=12345)]
    rows = []
    for nt in [int(x) for x in args.native_threads.split(",") if x]:
        if not args.native_batches:
            break
        be = NativeBackend(terrains, nthread=nt)
        for b in [int(x) for x in args.native_batches.split(",") if x]:
            r = bench(be, len(terrains), b, args.repeats)
            r.pop("pose")
            rows.append({"backend": f"native x{nt} threads", "device": cpu_name(), **r})
            print(rows[-1], flush=True)
    if args.mjx_batches:
        from emu_mjx.mjx_collision import mjx_own_sphere_box
        from emu_mjx.scene import PhysicsParams
        from emu_mjx.sim_mjx import MjxBackend

        first_pose = {}
        for variant in [v for v in args.mjx_variants.split(",") if v]:
            exact, max_contacts, _ = MJX_VARIANTS[variant]
            be = MjxBackend(terrains, physics=PhysicsParams(max_contacts=max_contacts))
            for b in [int(x) for x in args.mjx_batches.split(",") if x]:
                with contextlib.nullcontext() if exact else mjx_own_sphere_box():  # open while the step is traced
                    r = bench(be, len(terrains), b, args.repeats)
                pose = r.pop("pose")
                ref = first_pose.setdefault(b, pose)
                r["pose_diff_vs_first_variant_cm"] = {
                    q: round(float(np.percentile(np.linalg.norm(pose[:, :2] - ref[:, :2], axis=1), q)) * 100, 3)
                    for q in (50, 99, 100)}
                label = "mjx" if variant == "default" else f"mjx ({variant})"
                rows.append({"backend": label, "device": _device_name(), **r})
                print(rows[-1], flush=True)

    print()
    print("| backend | device | batch | first call s (compile) | rollouts/s | steps/s | node expansions/s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backend']} | {r['device']} | {r['batch']} | {r['first_call_s']} | {r['rollouts_per_s']:,.0f} | "
              f"{r['steps_per_s']:,.0f} | {r['node_expansions_per_s']:,.0f} |")
    print("JSON " + json.dumps({"benchmark": "rollouts", "rows": rows}))


if __name__ == "__main__":
    main()
