"""Wall time of N evaluation episodes (the stepfield dash) per controller and backend.

Episodes run on held-out random Irregular sequences (seed 2, the evaluation seed), one
episode per terrain, with `cloning.evaluate.harness.run_episodes` (step budget 60 by default).
Controllers: Always Forward and Default MDP; the A* oracle with ``--oracle``; a cloned
controller with ``--model PACKAGE_DIR`` (an exported `emu_controller` package folder; it
senses with `cloning.evaluate.cloned.make_sensor`), skipped with a message when absent.

Backends: native MuJoCo on this CPU (``--native-episodes``, default 40: 500 takes long on a
2-core CPU), and MJX when JAX sees a GPU (``--episodes``, default 500; ``--mjx-cpu`` runs it
on the CPU too: a check, not a figure). On MJX every
backend call is padded to the episode batch size (`search.oracle.ChunkedBackend`), so the
episodes compile once although fewer robots stay active over time; the first run is
timed as "cold" (compilation included), a second identical run as "warm".

    python benchmarks/evaluation.py                            # native here, MJX on a GPU
    python benchmarks/evaluation.py --episodes 500 --model out/pipeline/models/planes_deviations-stuck

On MJX the script also times the same episodes with the controller inside the JAX loop
(`cloning.evaluate.episodes_jax`: Always Forward, and the cloned tree with ``--model``); there the
cloned controller runs only in the JAX loop (its Python-harness episodes would sense
with the numpy imager on the host CPU). ``--only-jax-loop`` skips the Python-harness
baselines on MJX.

Prints a table and one JSON line (prefix "JSON ") with the device names.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
from _device import cpu_name, gpu_name  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))






def controllers(args, backend, terrains, k):
    """[(controller, sense or None)] to time; the cloned one only if --model is usable."""
    from cloning.evaluate.controllers import AlwaysForward
    from search.default_mdp import DefaultMDP

    raw = getattr(backend, "backend", backend)  # the oracle pads its own calls
    mjx = type(raw).__name__ == "MjxBackend"
    out = [] if args.only_jax_loop else [(AlwaysForward(), None), (DefaultMDP(), None)]
    if args.oracle:
        from search.oracle import AStarOracle, OracleConfig

        out.append((AStarOracle(raw, k, OracleConfig(chunk=8192 if mjx else None)), None))
    if args.model and not mjx:  # on MJX the cloned controller runs inside the JAX loop
        if not os.path.isfile(os.path.join(args.model, "emu_controller", "model.json")):
            print(f"[skip] --model {args.model!r}: no emu_controller/model.json there")
        else:
            try:
                from cloning.evaluate.cloned import ClonedController, make_sensor
            except ImportError as e:
                print(f"[skip] cloned controller: {e}")
            else:
                out.append((ClonedController(args.model, "Cloned (" + os.path.basename(os.path.normpath(args.model))
                                             + ")"), make_sensor(terrains, seed=args.seed)))
    return out


def bench(backend_name: str, n: int, args) -> list[dict]:
    import emu_mjx
    from cloning.evaluate.harness import EpisodeConfig, run_episodes
    from emu_mjx import build_terrain, random_sequence_specs

    specs = random_sequence_specs(n, args.seed)
    terrains = [build_terrain(s) for s in specs]
    t0 = time.perf_counter()
    be = emu_mjx.make_backend(backend_name, terrains)
    build_s = time.perf_counter() - t0
    if backend_name == "mjx":
        from search.oracle import ChunkedBackend

        be = ChunkedBackend(be, n)  # one compiled shape for every call of the episodes
    k = np.arange(n)
    cfg = EpisodeConfig(step_budget=args.step_budget, seed=args.seed)
    rows = []
    for ctrl, sense in controllers(args, be, terrains, k):
        times, r = _timed(lambda: run_episodes(ctrl, be, k, cfg, sense=sense), 2 if backend_name == "mjx" else 1)
        rows.append(_row(backend_name, ctrl.name, args, build_s, times, r))
    if backend_name == "mjx":
        rows += bench_jax_loop(getattr(be, "backend", be), terrains, cfg, args, build_s)
    return rows


def bench_jax_loop(backend, terrains, cfg, args, build_s) -> list[dict]:
    """The same episodes with the whole control cycle inside JAX (cloning.evaluate.episodes_jax)."""
    from cloning.evaluate.episodes_jax import CompiledEpisodes, TreePolicy, run_episodes_jax

    compiled = CompiledEpisodes(backend)  # the second call of each policy reuses the first's program
    policies = [TreePolicy(name="Always Forward (JAX loop)")]
    if args.model and os.path.isfile(os.path.join(args.model, "emu_controller", "model.json")):
        policies.append(TreePolicy.from_package(args.model, "Cloned (JAX loop)"))
    rows = []
    for policy in policies:
        times, r = _timed(lambda: run_episodes_jax(policy, backend, terrains, cfg, compiled=compiled), 2)
        rows.append(_row("mjx (JAX loop)", policy.name, args, build_s, times, r))
    return rows


def _timed(fn, repeats: int):
    """(wall times of `repeats` calls, the last result); the first call includes compiling."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = fn()
        times.append(time.perf_counter() - t0)
    return times, r


def _row(backend: str, controller: str, args, build_s: float, times, r) -> dict:
    n = r.n
    print(f"  {backend:14s} {controller:32s} {n:5d} episodes  {times[-1]:8.2f} s "
          f"(cold {times[0]:.2f} s)  {r.successes}/{n} goal", flush=True)
    return {"backend": backend, "controller": controller, "episodes": n, "terrains": n,
            "step_budget": args.step_budget, "backend_build_s": round(build_s, 2),
            "wall_s_cold": round(times[0], 2), "wall_s": round(times[-1], 2),
            "episodes_per_s": round(n / times[-1], 2), "cycles": int(r.steps.sum()),
            "successes": r.successes, "breakdown": r.breakdown()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=500, help="episodes per controller on MJX (GPU)")
    p.add_argument("--native-episodes", type=int, default=40, help="episodes per controller on native MuJoCo")
    p.add_argument("--step-budget", type=int, default=60)
    p.add_argument("--seed", type=int, default=2, help="evaluation terrain and episode seed (held out)")
    p.add_argument("--model", default=None, help="exported controller package folder (optional)")
    p.add_argument("--oracle", action="store_true", help="also time the A* oracle (slow)")
    p.add_argument("--no-native", action="store_true")
    p.add_argument("--no-mjx", action="store_true")
    p.add_argument("--only-jax-loop", action="store_true",
                   help="on MJX, time only the episodes with the controller inside the JAX loop")
    p.add_argument("--mjx-cpu", action="store_true",
                   help="run the MJX rows on the CPU too when JAX sees no GPU (slow: a check, not a figure)")
    args = p.parse_args(argv)
    gpu = gpu_name()
    device = {"cpu": cpu_name(), "cpu_count": os.cpu_count(), "gpu": gpu}
    rows = []
    if not args.no_native:
        rows += bench("native", args.native_episodes, args)
    if not args.no_mjx:
        if gpu or args.mjx_cpu:
            rows += bench("mjx", args.episodes, args)
        else:
            print("[skip] MJX: JAX sees no GPU (--mjx-cpu runs it on the CPU)")
    print()
    print(f"{'backend':7s} {'controller':28s} {'episodes':>8s} {'wall s':>8s} {'cold s':>8s} {'ep/s':>7s} "
          f"{'cycles':>7s} {'goal':>5s}")
    for r in rows:
        print(f"{r['backend']:7s} {r['controller']:28s} {r['episodes']:8d} {r['wall_s']:8.2f} {r['wall_s_cold']:8.2f} "
              f"{r['episodes_per_s']:7.2f} {r['cycles']:7d} {r['successes']:5d}")
    print("JSON " + json.dumps({"benchmark": "evaluation", "device": device, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
