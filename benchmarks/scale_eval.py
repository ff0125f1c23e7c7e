"""Scale-out of evaluation episodes and DAgger labels (issue 18): episodes/min and labels/min in
this process and on 1, 2, ... workers.

Episodes: one controller on N held-out terrains (`random_sequence_specs(N, seed)`),
`cloning.evaluate.harness.run_episodes` here, `cloning.evaluate.sharded.run_episodes_sharded`
on n local worker processes (or Ray actors, --ray) with one MuJoCo thread each. Labels: the
instructor's label (`search.labels`) of `--label-states` states visited by the in-process
episodes (evenly spaced), `label_states` here, `label_states_sharded` on n workers. Wall time
includes the workers' start-up (process, JAX import, backend build); every row's results are
compared with the in-process row's (they must be equal array for array). Efficiency =
rate(n) / (n x rate(1 worker)).

    python benchmarks/scale_eval.py                          # Default MDP, 8 episodes; 1 and 2 workers
    python benchmarks/scale_eval.py --package out/pipeline/models/planes_deviations-stuck --episodes 32
    python benchmarks/scale_eval.py --ray auto --workers 1,2

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _device import cpu_name  # noqa: E402

FIELDS = ("outcome", "steps", "poses", "actions", "plain_actions")


def _same(a, b, fields) -> bool:
    for name in fields:
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None) or (x is not None and not np.array_equal(x, y, equal_nan=x.dtype.kind == "f")):
            return False
    return True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", default="1,2", help="worker counts, comma-separated")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS", help="through Ray actors instead")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=22)
    p.add_argument("--step-budget", type=int, default=40)
    p.add_argument("--sensor-cell", type=float, default=0.01)
    p.add_argument("--package", default=None, metavar="DIR", help="a cloned controller's package (default: Default MDP)")
    p.add_argument("--label-states", type=int, default=16, help="visited states labelled per row (0: no labels)")
    p.add_argument("--max-expansions", type=int, default=600)
    p.add_argument("--threads", type=int, default=1, help="CPUs (MuJoCo threads) per worker")
    a = p.parse_args(argv)

    from cloning.evaluate.cloned import ClonedController, make_sensor
    from cloning.evaluate.harness import EpisodeConfig, run_episodes
    from cloning.evaluate.sharded import run_episodes_sharded
    from emu_mjx import build_terrain, make_backend, random_sequence_specs
    from emu_mjx.sim import RestState
    from search.astar import SearchConfig
    from search.default_mdp import DefaultMDP
    from search.distributed import Scale
    from search.labels import Labels, label_keys, label_states, label_states_sharded

    counts = [int(x) for x in a.workers.split(",") if x]
    specs = random_sequence_specs(a.episodes, a.seed)
    terrains = [build_terrain(s) for s in specs]
    ctrl = ClonedController(a.package, "cloned") if a.package else DefaultMDP()
    ec = EpisodeConfig(step_budget=a.step_budget, seed=a.seed)
    search = SearchConfig(max_expansions=a.max_expansions, batch_nodes=4, heuristic_weight=2.0)
    t = time.perf_counter()
    backend = make_backend("native", terrains)
    ref = run_episodes(ctrl, backend, np.arange(len(terrains)), ec, record_states=True,
                       sense=make_sensor(terrains, cell=a.sensor_cell, seed=a.seed) if ctrl.needs_frames else None)
    rows = [{"workers": 0, "what": "episodes", "items": ref.n, "wall_s": round(time.perf_counter() - t, 2),
             "equal": True}]
    ep, cyc = np.nonzero(ref.steps[:, None] > np.arange(a.step_budget)[None])
    pick = np.linspace(0, len(ep) - 1, min(a.label_states, len(ep))).astype(int) if a.label_states else []
    ep, cyc = ep[pick], cyc[pick]
    st, pose = RestState(ref.qpos[ep, cyc], ref.qvel[ep, cyc]), ref.poses[ep, cyc]
    keys = label_keys(a.seed, ep, cyc)
    if len(ep):
        t = time.perf_counter()
        lab = label_states(backend, ep, st, pose, keys, search, pool=16)
        rows.append({"workers": 0, "what": "labels", "items": len(lab), "wall_s": round(time.perf_counter() - t, 2),
                     "equal": True})
    for n in counts:
        scale = Scale(ray=a.ray, workers=n, threads=a.threads)
        t = time.perf_counter()
        r = run_episodes_sharded(ctrl, terrains, ec, scale=scale, sensor_cell=a.sensor_cell, record_states=True)
        rows.append({"workers": n, "what": "episodes", "items": r.n, "wall_s": round(time.perf_counter() - t, 2),
                     "equal": _same(r, ref, FIELDS + ("qpos", "qvel"))})
        if len(ep):
            t = time.perf_counter()
            got = label_states_sharded(specs, ep, st, pose, keys, search, pool=16, scale=scale)
            rows.append({"workers": n, "what": "labels", "items": len(got),
                         "wall_s": round(time.perf_counter() - t, 2),
                         "equal": _same(got, lab, [f.name for f in dataclasses.fields(Labels)])})
        for row in rows[-2:]:
            print("row " + json.dumps(row), flush=True)
    for r in rows:
        r["per_min"] = round(60 * r["items"] / r["wall_s"], 1)
        one = next((x for x in rows if x["what"] == r["what"] and x["workers"] == 1), None)
        r["efficiency"] = round(r["per_min"] / (r["workers"] * one["per_min"]), 3) if one and r["workers"] else None
    device = {"cpu": cpu_name(), "cores": os.cpu_count(), "load_avg": [round(x, 2) for x in os.getloadavg()],
              "backend": "native", "engine": "ray" if a.ray else "processes"}
    print(f"device: {device}")
    print(f"{'what':>8} {'workers':>7} {'items':>6} {'wall s':>8} {'per min':>8} {'efficiency':>10} {'equal':>6}")
    for r in rows:
        eff = "-" if r["efficiency"] is None else f"{r['efficiency']:.3f}"
        print(f"{r['what']:>8} {r['workers'] or 'here':>7} {r['items']:6d} {r['wall_s']:8.1f} {r['per_min']:8.1f} "
              f"{eff:>10} {str(r['equal']):>6}")
    settings = {k: getattr(a, k) for k in ("episodes", "seed", "step_budget", "sensor_cell", "package",
                                           "label_states", "max_expansions", "threads")}
    settings["controller"] = ctrl.name
    print("JSON " + json.dumps({"device": device, "settings": settings, "results": rows}))
    return 0 if all(r["equal"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
