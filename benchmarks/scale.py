"""Scale-out of the autonomous instructor (issue 18): training examples per minute on 1, 2, ... workers.

Each row is one `emu instruct` batch (`search.batch.run_batch` with a `search.distributed.Scale`)
over the same terrains into a fresh folder, wall time from the start of the run to its manifest
(worker start-up included). Training examples = demonstration steps (one per instructor step;
"0.5-1 m" counts those the paper's sensing-footprint filter keeps). Scaling efficiency =
rate(n workers) / (n x rate(1 worker)). Every row's shard files are compared with the first
row's (they must be byte-identical). A warm-up batch with the most workers fills each worker's
JAX compilation cache first (not timed; --warmup-terrains).

    python benchmarks/scale.py                                  # native workers on this CPU: 1 and 2, 1 core each
    python benchmarks/scale.py --workers 1,2,4 --threads 1 --terrains 16
    python benchmarks/scale.py --backend mjx --gpus 1,2,4,8 --terrains 1024 --shard-size 8 --pool 256 --batch-nodes 2
    python benchmarks/scale.py --ray auto --workers 1,2          # the same through Ray actors

--gpus: local processes, one per GPU (`--devices`); with --ray, Ray places one actor per GPU.
Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _device import cpu_name  # noqa: E402


def _shard_digests(out: str) -> dict:
    folder = os.path.join(out, "shards")
    return {n: hashlib.sha256(open(os.path.join(folder, n), "rb").read()).hexdigest() for n in sorted(os.listdir(folder))}


def run_once(a, n: int, out: str, seed: int, n_terrains: int) -> dict:
    """One batch on n workers into `out`; its summary."""
    from search.astar import SearchConfig
    from search.batch import run_batch
    from search.distributed import Scale, visible_gpus
    from search.instructor import InstructorConfig

    devices = None
    if a.gpus and not a.ray:
        gpus = visible_gpus()
        if len(gpus) < n:
            raise SystemExit(f"--gpus: {n} asked, this host shows {len(gpus)} ({gpus})")
        devices = gpus[:n]
    scale = Scale(ray=a.ray, workers=None if devices else n, devices=devices, threads=a.threads, cache_dir=a.cache)
    cfg = InstructorConfig(search=SearchConfig(batch_nodes=a.batch_nodes, max_expansions=a.max_expansions,
                                               heuristic_weight=a.heuristic_weight))
    return run_batch(out, n_terrains, seed, a.backend, shard_size=a.shard_size, pool=a.pool, config=cfg,
                     terrain_kind=a.terrain_kind, progress=False, progress_every=0, scale=scale)


def _row(n: int, s: dict) -> dict:
    wall = s["wall_s"]
    workers = s["session"].get("workers", [])
    return {"workers": n, "terrains": s["terrains"], "solved": s["solved"], "steps": s["steps"],
            "examples_0.5_1m": s["examples_0.5_1m"], "expansions": s["expansions"], "rollouts": s["rollouts"],
            "wall_s": wall, "steps_per_min": round(60 * s["steps"] / wall, 1),
            "examples_0.5_1m_per_min": round(60 * s["examples_0.5_1m"] / wall, 1),
            "rollouts_per_s_per_worker": [round(w["rollouts"] / max(w["busy_s"], 1e-9), 1) for w in workers],
            "terrains_per_worker": [w["terrains"] for w in workers], "workers_lost": s["session"].get("workers_lost")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", default="1,2", help="worker counts, comma-separated (with --gpus: GPUs)")
    p.add_argument("--gpus", action="store_true", help="one worker per GPU of this host (local processes)")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS", help="through Ray actors instead")
    p.add_argument("--backend", choices=("native", "mjx"), default="native")
    p.add_argument("--threads", type=int, default=1, help="CPUs (MuJoCo threads) per native worker")
    p.add_argument("--terrains", type=int, default=8)
    p.add_argument("--terrain-kind", choices=("sequence", "small"), default="sequence")
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--shard-size", type=int, default=1)
    p.add_argument("--pool", type=int, default=None, help="searches in flight per worker (default: native 4, mjx 256)")
    p.add_argument("--batch-nodes", type=int, default=2)
    p.add_argument("--max-expansions", type=int, default=4000)
    p.add_argument("--heuristic-weight", type=float, default=2.0)
    p.add_argument("--warmup-terrains", type=int, default=None,
                   help="terrains of the warm-up batch (default: the most workers; MJX compiles per shape, so on a "
                        "GPU give the rows' terrains / workers x the most workers)")
    p.add_argument("--cache", default=None, help="root of the workers' JAX compilation caches")
    p.add_argument("--keep", default=None, metavar="DIR", help="keep the runs' folders under DIR")
    a = p.parse_args(argv)
    counts = [int(x) for x in a.workers.split(",") if x]
    root = a.keep or tempfile.mkdtemp(prefix="emu-scale-")
    os.makedirs(root, exist_ok=True)
    t = time.perf_counter()
    run_once(a, max(counts), os.path.join(root, "warmup"), a.seed + 1000, a.warmup_terrains or max(counts))
    print(f"warm-up on {max(counts)} workers: {time.perf_counter() - t:.1f} s", flush=True)
    rows, first = [], None
    for k, n in enumerate(counts):  # a count may repeat (1,2,1: drift of a shared machine)
        out = os.path.join(root, f"row{k}-workers-{n}")
        row = _row(n, run_once(a, n, out, a.seed, a.terrains))
        digests = _shard_digests(out)
        first = first or digests
        row["identical_to_first_row"] = digests == first
        rows.append(row)
        print("row " + json.dumps(row), flush=True)
    base = rows[0]["steps_per_min"] / rows[0]["workers"]
    for r in rows:
        r["scaling_efficiency"] = round(r["steps_per_min"] / (r["workers"] * base), 3) if base else None
    device = {"cpu": cpu_name(), "cores": os.cpu_count(), "load_avg": [round(x, 2) for x in os.getloadavg()],
              "backend": a.backend, "engine": "ray" if a.ray else "processes", "gpus": a.gpus}
    print(f"device: {device}")
    print(f"{'workers':>7} {'terrains':>8} {'solved':>6} {'steps':>6} {'wall s':>8} {'steps/min':>10} "
          f"{'0.5-1m/min':>10} {'efficiency':>10} {'identical':>9}  rollouts/s per worker")
    for r in rows:
        print(f"{r['workers']:7d} {r['terrains']:8d} {r['solved']:6d} {r['steps']:6d} {r['wall_s']:8.1f} "
              f"{r['steps_per_min']:10.1f} {r['examples_0.5_1m_per_min']:10.1f} {r['scaling_efficiency']:10.3f} "
              f"{str(r['identical_to_first_row']):>9}  {r['rollouts_per_s_per_worker']}")
    settings = {k: getattr(a, k) for k in ("terrains", "terrain_kind", "seed", "shard_size", "pool", "batch_nodes",
                                           "max_expansions", "heuristic_weight", "threads")}
    print("JSON " + json.dumps({"device": device, "settings": settings, "results": rows}))
    if not a.keep:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
