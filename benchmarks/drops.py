"""Teleports onto rubble (issue 17): how many drops throw the robot, on the default physics
field (auto: ~2 cm cells) and on the exact 1 cm field (`hfield_cell=0.01`).

4 rubble fields (`rubble_heights(nx=200, ny=110, seed)` at 1 cm, 0.5 m flat ends), 480
drops each at random (x, y) in the corridor and any yaw, native MuJoCo. "Thrown": tilt
over 70 degrees, more than 30 cm from the asked pose, or below the floor after settling
(a blown-up step, not physics; tests/emu_mjx/test_fine_terrain.py `_thrown`).

    python benchmarks/drops.py [--drops 480] [--fields 1,2,3,4]

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from _device import cpu_name


def thrown_counts(seeds, drops: int, hfield_cell):
    """Per field seed: (thrown, drops) for `drops` teleports at any yaw."""
    import jax

    from emu_mjx import TerrainSpec, build_terrain, make_backend, rubble_heights

    out = {}
    for seed in seeds:
        t = build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=200, ny=110, seed=seed),
                                      flat_before=0.5, flat_after=0.5))
        rng = np.random.default_rng(9)
        poses = np.stack([rng.uniform(0.8, 2.2, drops), rng.uniform(0.35, 0.75, drops),
                          rng.uniform(-np.pi, np.pi, drops)], 1)
        start = make_backend("native", [t], hfield_cell=hfield_cell).teleport(
            np.zeros(drops, int), poses, jax.random.split(jax.random.PRNGKey(9), drops))
        moved = np.hypot(*(start.pose[:, :2] - poses[:, :2]).T)
        thrown = (start.tilt > np.radians(70)) | (moved > 0.3) | (start.state.qpos[:, 2] < 0)
        out[seed] = (int(thrown.sum()), drops)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drops", type=int, default=480, help="teleports per field")
    ap.add_argument("--fields", default="1,2,3,4", help="comma list of rubble seeds")
    args = ap.parse_args(argv)
    if args.drops < 1:
        ap.error(f"--drops: expected >= 1, got {args.drops}")
    seeds = [int(s) for s in args.fields.split(",") if s]
    print(f"device: CPU {cpu_name()}, native MuJoCo")
    print(f"{'physics field':<28}{'thrown':>10}{'drops':>8}")
    results = {}
    for name, cell in (("auto (~2 cm cells)", None), ("exact 1 cm", 0.01)):
        counts = thrown_counts(seeds, args.drops, cell)
        thrown, total = sum(c[0] for c in counts.values()), sum(c[1] for c in counts.values())
        results[name] = {"thrown": thrown, "drops": total, "per_field": counts}
        print(f"{name:<28}{thrown:>10}{total:>8}")
    print("JSON " + json.dumps({"benchmark": "drops", "device": cpu_name(), "results": results}))


if __name__ == "__main__":
    main()
