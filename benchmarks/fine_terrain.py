"""Fine terrain (issue 17): build time and one-second rollout rate, 10 cm blocks vs the
same stepfield drawn at 1 cm vs 1 cm rubble (a 1.1 x 4.3 m field between 1 m flat ends),
the rubble on the default physics field (auto: 2 cm cells, `colliders.HFIELD_PHYSICS_CELL`)
and on its exact 1 cm grid (`hfield_cell=0.01`).

    python benchmarks/fine_terrain.py                    # native MuJoCo on this CPU
    python benchmarks/fine_terrain.py --backend mjx --batch 8192   # on a GPU

Build = TerrainSpec + build_terrain + the backend (collider representation chosen by the
data, `emu_mjx.colliders`); for MJX the first call (compile) is reported apart. Rate =
the median of `--repeats` calls of `run_actions` on `--batch` rest states (150 steps of
10 ms each, drive and settle); ``--cases`` picks some of the four terrains (numbered as
in the table). Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from _device import cpu_name, gpu_name
from rollouts import bench


def _cases(seed: int):
    from emu_mjx import TerrainSpec, rubble_heights, stepfield_spec
    from emu_mjx.terrain import field_blocks

    spec = stepfield_spec(nx=43, ny=11, seed=seed)
    fine = np.repeat(np.repeat(field_blocks(spec), 10, 0), 10, 1)
    rubble = lambda: TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=430, ny=110, seed=seed))  # noqa: E731
    return [
        ("stepfield, 10 cm blocks", lambda: spec, {}),
        ("stepfield drawn at 1 cm", lambda: TerrainSpec(kind="grid", block_width=0.01, heights=fine), {}),
        ("rubble at 1 cm (auto: 2 cm physics field)", rubble, {}),
        ("rubble at 1 cm, exact 1 cm physics field (hfield_cell=0.01)", rubble, {"hfield_cell": 0.01}),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", default="native", choices=("native", "mjx"))
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--cases", default="1,2,3,4", help="comma list of the terrains to time, 1-4 (table order)")
    args = ap.parse_args(argv)
    cases = _cases(args.seed)
    try:
        numbers = [int(c) for c in args.cases.split(",") if c.strip()]
    except ValueError:
        numbers = []
    if not numbers or not all(1 <= n <= len(cases) for n in numbers):
        ap.error(f"--cases: expected a comma list of 1-{len(cases)}, got {args.cases!r}")
    picked = [cases[n - 1] for n in numbers]

    from emu_mjx import build_terrain, make_backend

    kw = {"nthread": args.threads} if args.backend == "native" else {}
    rows = []
    for name, make_spec, extra in picked:
        t0 = time.perf_counter()
        terrain = build_terrain(make_spec())
        t1 = time.perf_counter()
        be = make_backend(args.backend, [terrain], **kw, **extra)
        t2 = time.perf_counter()
        r = bench(be, 1, args.batch, args.repeats, seed=args.seed)
        r.pop("pose")
        rows.append({"terrain": name, "representation": be.representation, "grid": list(terrain.shape),
                     "terrain_build_s": round(t1 - t0, 3), "backend_build_s": round(t2 - t1, 3), **r})
        print(rows[-1], flush=True)
    base = next((r["rollouts_per_s"] for r in rows if r["terrain"] == cases[0][0]), None)  # the 10 cm blocks
    device = (gpu_name() or cpu_name()) if args.backend == "mjx" else f"{cpu_name()}, {args.threads} threads"
    print()
    print(f"backend {args.backend}, {device}, batch {args.batch}")
    print("| terrain | grid (ny x nx) | representation | build s (terrain + backend) | first call s | rollouts/s "
          "| vs 10 cm blocks |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        build = r["terrain_build_s"] + r["backend_build_s"]
        print(f"| {r['terrain']} | {r['grid'][0]} x {r['grid'][1]} | {r['representation']} | {build:.2f} | "
              f"{r['first_call_s']} | {r['rollouts_per_s']:,.1f} | "
              f"{'-' if base is None else format(r['rollouts_per_s'] / base, '.2f')} |")
    print("JSON " + json.dumps({"benchmark": "fine_terrain", "backend": args.backend, "device": device,
                                "batch": args.batch, "rows": rows}))


if __name__ == "__main__":
    main()
