"""MJX against native MuJoCo on rubble (issue 17), per solver iteration count: how many of
B teleports and of the atomic actions after them end within the block parity bound (1 cm
and 1 degree), on the default physics field (auto: ~2 cm cells under a 1 cm grid).

The runs are the test's (tests/emu_mjx/test_fine_terrain.py, `rubble_runs`): a
`rubble_heights(nx=200, ny=110, seed)` field at 1 cm with 0.5 m flat ends, B = 16 poses in
x 0.6-2.4 m, y 0.35-0.75 m, yaw +-0.5 rad, action i % 8 after teleport i. Height fields run
at least `scene.HFIELD_SOLVER_ITERATIONS` iterations; ``--floor 1`` lowers that floor in
this process (the sweep that chose it):

    python benchmarks/rubble_parity.py --floor 1 --iterations 4,5,6,8,30 [--fields 1,2] [--x64]

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _device import cpu_name

B = 16


def parity_row(seed: int, iterations: int) -> dict:
    """Teleports and actions within 1 cm / 1 degree, and the largest gaps, on field `seed`."""
    import jax

    from emu_mjx import TerrainSpec, build_terrain, make_backend, rubble_heights
    from emu_mjx.scene import PhysicsParams

    terrain = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=200, ny=110, seed=seed),
                                        flat_before=0.5, flat_after=0.5))
    rng = np.random.default_rng(0)
    poses = np.stack([rng.uniform(0.6, 2.4, B), rng.uniform(0.35, 0.75, B), rng.uniform(-0.5, 0.5, B)], 1)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    physics = PhysicsParams(iterations=iterations)
    row = {"field": seed, "iterations": iterations, "compiled_iterations": None}
    ends = []
    for name in ("native", "mjx"):
        be = make_backend(name, [terrain], physics=physics)
        row["compiled_iterations"] = int((be.model if name == "native" else be.mj_model).opt.iterations)
        start = be.teleport(np.zeros(B, int), poses, keys)
        ends.append((start, be.run_actions(np.zeros(B, int), start.state, np.arange(B) % 8, keys)))
    for j, what in enumerate(("teleports", "actions")):
        a, b = ends[0][j], ends[1][j]
        dpos = np.hypot(*(a.pose[:, :2] - b.pose[:, :2]).T)
        dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (a.pose[:, 2] - b.pose[:, 2])))))
        row[what] = {"within": int(np.sum((dpos < 0.01) & (dyaw < 1.0))), "of": B, "max_cm": round(100 * float(dpos.max()), 2),
                     "max_deg": round(float(dyaw.max()), 2), "median_mm": round(1000 * float(np.median(dpos)), 1),
                     "outcomes_equal": bool(np.all(a.outcome == b.outcome))}
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", default="4,8", help="comma list of PhysicsParams.iterations")
    ap.add_argument("--fields", default="1,2", help="comma list of rubble field seeds")
    ap.add_argument("--x64", action="store_true", help="MJX in float64 (jax_enable_x64)")
    ap.add_argument("--floor", type=int, default=None,
                    help="height fields' least solver iterations in this process (default: scene.HFIELD_SOLVER_ITERATIONS)")
    args = ap.parse_args(argv)
    try:
        its = [int(v) for v in args.iterations.split(",") if v]
        seeds = [int(v) for v in args.fields.split(",") if v]
    except ValueError:
        ap.error(f"--iterations, --fields: expected comma lists of integers, got {args.iterations!r}, {args.fields!r}")
    if not its or not seeds or min(its) < 1:
        ap.error("--iterations: expected integers >= 1; --fields: at least one seed")
    if args.floor is not None:
        if args.floor < 1:
            ap.error(f"--floor: expected an integer >= 1, got {args.floor}")
        from emu_mjx import scene

        scene.HFIELD_SOLVER_ITERATIONS = args.floor  # read by hfield_scene_xml when a backend is built
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    rows, t0 = [], time.perf_counter()
    for seed in seeds:
        for it in its:
            rows.append(parity_row(seed, it))
            print(rows[-1], flush=True)
    print(f"\nMJX ({'float64' if args.x64 else 'float32'}) vs native, {B} runs per field, CPU {cpu_name()}, "
          f"{time.perf_counter() - t0:.0f} s")
    print("| field | iterations asked (compiled) | teleports within | actions within | largest action gap |")
    print("|---:|---|---:|---:|---|")
    for r in rows:
        a = r["actions"]
        print(f"| {r['field']} | {r['iterations']} ({r['compiled_iterations']}) | {r['teleports']['within']}/{B} | "
              f"{a['within']}/{B} | {a['max_cm']} cm, {a['max_deg']} deg |")
    print("JSON " + json.dumps({"benchmark": "rubble_parity", "device": cpu_name(), "x64": args.x64, "rows": rows}))


if __name__ == "__main__":
    main()
