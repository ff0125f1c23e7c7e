"""Issue 17: each MuJoCo lever on 1 cm rubble, its closeness to the exact 1 cm reference
(the parity test's measure: within 1 cm and 1 degree after teleports and after actions,
equal outcome codes) and its rollout rate against the 10 cm block field.

    nice -n 10 python benchmarks/fine_terrain_levers.py parity [LEVER ...]  # 2 fields x 16 (--seeds 1,2,3,4 for 4)
    nice -n 10 python benchmarks/fine_terrain_levers.py parity calib        # the reference against itself, 0.1 mm shifts
    nice -n 10 python benchmarks/fine_terrain_levers.py rate [LEVER ...]    # wall time, batch 64, 2 threads
    nice -n 10 python benchmarks/fine_terrain_levers.py cpu [LEVER ...]     # CPU time, one MuJoCo thread

(``--runs``, ``--rounds`` and ``--batch`` shrink a mode, e.g. for a quick check.) Prints its
rows and one JSON line (prefix "JSON ").

The reference is the exact 1 cm field (`hfield_cell=0.01`)
"2 cm physics field (default)"
is what a 1 cm grid gets by default (`colliders.HFIELD_PHYSICS_CELL`). Levers reach into
the native backend's per-run models (private attributes): an exploration tool, not an API.
Results: docs/decisions.md and docs/benchmarks.md (Fine terrain).
"""
import argparse
import json
import os
import sys
import time

import jax
import mujoco
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import rollouts  # noqa: E402
from _device import cpu_name  # noqa: E402

from emu_mjx import TerrainSpec, build_terrain, make_backend, rubble_heights, stepfield_spec  # noqa: E402

EXACT = {"hfield_cell": 0.01}


def cases(seed=3):
    spec = stepfield_spec(nx=43, ny=11, seed=seed)
    rubble = TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=430, ny=110, seed=seed))
    return {"blocks": spec, "rubble": rubble}

def start(be, batch, seed=3):
    rng = np.random.default_rng(seed)
    k = np.zeros(batch, int)
    poses = np.stack([rng.uniform(1.0, 4.3, batch), rng.uniform(0.35, 0.75, batch), rng.uniform(-0.5, 0.5, batch)], 1)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    return k, be.teleport(k, poses, keys).state, rng.integers(0, 8, batch), keys


D = mujoco.mjtDisableBit

def _opt(**kw):
    def f(be, m):
        for k, v in kw.items():
            setattr(m.opt, k, v)
    return f

def _flag(bit):
    def f(be, m):
        m.opt.disableflags = m.opt.disableflags | int(bit)
    return f

def _pairs(which, **kw):
    def f(be, m):
        ids = be._collider_ids
        g = np.where(np.isin(m.pair_geom1, ids), m.pair_geom1, m.pair_geom2)
        sel = np.isin(g, ids[4:]) if which == "belly" else np.isin(g, ids[:4])
        for k, v in kw.items():
            getattr(m, k)[sel] = v
    return f

LEVERS = {
    "reference (exact 1 cm field)": (None, EXACT),
    "ccd_iterations=10": (_opt(ccd_iterations=10), EXACT),
    "ccd_tolerance=1e-3": (_opt(ccd_tolerance=1e-3), EXACT),
    "libccd (nativeccd off)": (_flag(D.mjDSBL_NATIVECCD), EXACT),
    "multiccd off": (_flag(D.mjDSBL_MULTICCD), EXACT),
    "solver iterations=3": (_opt(iterations=3), EXACT),
    "solver iterations=2": (_opt(iterations=2), EXACT),
    "ls_iterations=3": (_opt(ls_iterations=3), EXACT),
    "tolerance=1e-5": (_opt(tolerance=1e-5), EXACT),
    "solver CG": (_opt(solver=1), EXACT),
    "solver PGS": (_opt(solver=0), EXACT),
    "elliptic cone": (_opt(cone=1), EXACT),
    "noslip_iterations=2": (_opt(noslip_iterations=2), EXACT),
    "islands off": (_flag(D.mjDSBL_ISLAND), EXACT),
    "pair margin 1 mm (gap 1 mm)": (_pairs("all", pair_margin=1e-3, pair_gap=1e-3), EXACT),
    "belly-field pairs off": (_pairs("belly", pair_margin=-10.0), EXACT),
    "wheel-field condim 1": (_pairs("wheels", pair_dim=1), EXACT),
    "2 cm physics field (default)": (None, {}),
}

def backend(terrain, name, nthread, shift=0.0):
    mutate, kw = LEVERS[name]
    be = make_backend("native", [terrain], nthread=nthread, **kw)
    be._run_models(np.ones(64), np.zeros(64, int))  # make the per-run models, then change them all
    for m in [be.model, *be._models]:
        if mutate:
            mutate(be, m)
    if shift:
        be._hfield.pos[:, 2] += shift
    return be

def runs(be, poses, keys):
    ti = np.zeros(len(poses), int)
    s = be.teleport(ti, poses, keys)
    return s, be.run_actions(ti, s.state, np.arange(len(poses)) % 8, keys)

def gaps(a, b):
    dpos = np.hypot(*(a.pose[:, :2] - b.pose[:, :2]).T)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (a.pose[:, 2] - b.pose[:, 2])))))
    return dpos, dyaw

def poses16(seed=0, n=16):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0.6, 2.4, n), rng.uniform(0.35, 0.75, n), rng.uniform(-0.5, 0.5, n)], 1)

def parity(names, seeds=(1, 2), n_runs=16):
    terr = {s: build_terrain(TerrainSpec(kind="grid", block_width=0.01, heights=rubble_heights(nx=200, ny=110, seed=s),
                                         flat_before=0.5, flat_after=0.5)) for s in seeds}
    poses, keys = poses16(n=n_runs), jax.random.split(jax.random.PRNGKey(0), n_runs)
    ref = {s: runs(backend(terr[s], "reference (exact 1 cm field)", 2), poses, keys) for s in seeds}
    rows = []
    variants = [(n, n, 0.0) for n in names]
    if "calib" in names:
        variants = [("reference, heights +0.1 mm", "reference (exact 1 cm field)", "heights"),
                    ("reference, field geom +0.1 mm", "reference (exact 1 cm field)", 1e-4)]
    for label, name, shift in variants:
        tele, act, out, dp = 0, 0, 0, []
        for s in seeds:
            a = ref[s]
            if shift == "heights":
                t2 = build_terrain(TerrainSpec(kind="grid", block_width=0.01, flat_before=0.5, flat_after=0.5,
                                               heights=rubble_heights(nx=200, ny=110, seed=s) + 1e-4))
                b = runs(backend(t2, name, 2), poses, keys)
            else:
                b = runs(backend(terr[s], name, 2, shift), poses, keys)
            for j in (0, 1):
                dpos, dyaw = gaps(a[j], b[j])
                close = int(np.sum((dpos < 0.01) & (dyaw < 1.0)))
                tele, act = (tele + close, act) if j == 0 else (tele, act + close)
                out += int(np.sum(a[j].outcome == b[j].outcome))
                dp.append(dpos)
        n = n_runs * len(seeds)
        row = dict(lever=label, teleports_close=f"{tele}/{n}", actions_close=f"{act}/{n}", outcomes_equal=f"{out}/{2*n}",
                   median_dpos_mm=round(float(np.median(np.concatenate(dp))) * 1e3, 2))
        print(row, flush=True)
        rows.append(row)
    return rows

def rate(names, rounds=3, batch=64, threads=2):
    c = cases()
    blocks = make_backend("native", [build_terrain(c["blocks"])], nthread=threads)
    rub = build_terrain(c["rubble"])
    bes = {n: backend(rub, n, threads) for n in names}
    ratios = {n: [] for n in names}
    rates = {n: [] for n in names}
    for r in range(rounds):
        base = rollouts.bench(blocks, 1, batch, 2, seed=3)["rollouts_per_s"]
        for n in names:
            x = rollouts.bench(bes[n], 1, batch, 2, seed=3)["rollouts_per_s"]
            base2 = rollouts.bench(blocks, 1, batch, 2, seed=3)["rollouts_per_s"]
            ratios[n].append(x / ((base + base2) / 2))
            rates[n].append(x)
            base = base2
        print("round", r, {n: round(ratios[n][-1], 3) for n in names}, flush=True)
    for n in names:
        print(f"{n:34s} rate {np.median(rates[n]):7.1f}/s  vs blocks {np.median(ratios[n]):.3f} (rounds: {[round(x, 3) for x in ratios[n]]})")
    return {n: float(np.median(ratios[n])) for n in names}

def cpu_rate(names, rounds=3, batch=32):
    """CPU seconds per rollout (process_time, one MuJoCo thread): less sensitive to the load than wall time."""
    c = cases()
    blocks = make_backend("native", [build_terrain(c["blocks"])], nthread=1)
    rub = build_terrain(c["rubble"])
    bes = {n: backend(rub, n, 1) for n in names}
    st = {n: start(b, batch) for n, b in [("blocks", blocks), *bes.items()]}
    def cpu(be, s):
        k, states, acts, keys = s
        t0 = time.process_time()
        be.run_actions(k, states, acts, keys)
        return time.process_time() - t0
    ratios = {n: [] for n in names}
    for r in range(rounds):
        for n in names:
            b0 = cpu(blocks, st["blocks"])
            x = cpu(bes[n], st[n])
            b1 = cpu(blocks, st["blocks"])
            ratios[n].append((b0 + b1) / 2 / x)
        print("round", r, {n: round(ratios[n][-1], 3) for n in names}, flush=True)
    for n in names:
        print(f"{n:34s} CPU-time rate vs blocks {np.median(ratios[n]):.3f} (rounds: {[round(x, 3) for x in ratios[n]]})")
    return {n: float(np.median(ratios[n])) for n in names}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("parity", "rate", "cpu"))
    ap.add_argument("levers", nargs="*", metavar="LEVER", help=f"default: all ({', '.join(LEVERS)}); parity: also calib")
    ap.add_argument("--seeds", default=os.environ.get("SEEDS", "1,2"), help="parity: rubble field seeds, comma-separated")
    ap.add_argument("--runs", type=int, default=16, help="parity: teleports (and actions after them) per field")
    ap.add_argument("--rounds", type=int, default=3, help="rate, cpu: rounds against the block field")
    ap.add_argument("--batch", type=int, default=None, help="rate, cpu: rollouts per call (default: 64 rate, 32 cpu)")
    args = ap.parse_args(argv)
    names = args.levers or list(LEVERS)
    unknown = [n for n in names if n not in LEVERS and not (n == "calib" and args.what == "parity")]
    if unknown or min(args.runs, args.rounds, args.batch or 1) < 1:
        ap.error(f"unknown levers {unknown} or --runs/--rounds/--batch < 1")
    if args.what == "cpu":
        results = cpu_rate(names, args.rounds, args.batch or 32)
    elif args.what == "parity":
        seeds = tuple(int(x) for x in args.seeds.split(",") if x)
        results = parity([n for n in names if n != "reference (exact 1 cm field)"], seeds, args.runs)
    else:
        results = rate(names, args.rounds, args.batch or 64)
    print("JSON " + json.dumps({"benchmark": "fine_terrain_levers", "mode": args.what, "device": cpu_name(),
                                "results": results}))


if __name__ == "__main__":
    main()

