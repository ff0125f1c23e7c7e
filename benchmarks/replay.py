"""The dataset replay on workers: demonstration steps per second replayed into examples
(`cloning.learn.dataset.build_dataset`: sensors, world model, both feature extractors) in
this process and on 1, 2, ... local worker processes (or Ray actors, --ray), side by side.

The demonstrations are an instructor folder's shard files (`emu instruct` / a pipeline
run's ``instruct/``). Wall time includes the workers' start-up; every row's table is
compared with the in-process one (it must be equal, column for column).

    python benchmarks/replay.py --traces out/cpu400_500/instruct --shards 4 --workers 1,2
    python benchmarks/replay.py --traces RUN/instruct --shards 1000 --workers "" --backend jax   # a GPU

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _device import cpu_name  # noqa: E402


def _same(a, b) -> bool:
    if a.schema != b.schema or a.schema.metadata != b.schema.metadata:
        return False
    for name in a.schema.names:
        x, y = a.column(name).to_numpy(zero_copy_only=False), b.column(name).to_numpy(zero_copy_only=False)
        if not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            return False
    return True


def main(argv=None) -> int:
    from cloning.learn.dataset import DatasetConfig, ReplayFunctions, build_dataset
    from search.distributed import Scale

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--traces", required=True, metavar="DIR", help="an instructor folder (its shards/*.parquet)")
    p.add_argument("--shards", type=int, default=4, help="the folder's first N shard files")
    p.add_argument("--workers", default="1,2", help="worker counts, comma-separated")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS", help="through Ray actors instead")
    p.add_argument("--cell", type=float, default=0.01, help="the sensors' height-grid cell (m), as the pipeline's")
    p.add_argument("--backend", choices=("numpy", "jax"), default="numpy",
                   help="the replay's backend (jax: episodes batched on the default JAX device)")
    p.add_argument("--batch", type=int, default=DatasetConfig.batch, help="jax: most episodes per call")
    args = p.parse_args(argv)
    files = sorted(glob.glob(os.path.join(args.traces, "shards", "*.parquet")))[: args.shards]
    if not files:
        p.error(f"--traces {args.traces!r}: no shards/*.parquet there")
    try:
        counts = [int(w) for w in args.workers.split(",") if w.strip()]
    except ValueError:
        p.error(f"--workers: expected comma-separated integers, got {args.workers!r}")
    if counts and min(counts) < 1:
        p.error(f"--workers: expected integers >= 1 (or none), got {args.workers!r}")
    if args.batch < 1:
        p.error(f"--batch: expected >= 1 episodes per call, got {args.batch}")
    cfg = DatasetConfig(sensor_cell=args.cell, backend=args.backend, batch=args.batch)
    fns = ReplayFunctions()
    t0 = time.perf_counter()
    ref = build_dataset(files, cfg, functions=fns)
    rows = [{"where": "this process", "workers": 0, "steps": ref.num_rows, "wall_s": time.perf_counter() - t0,
             "same": True}]
    if args.backend == "jax":  # once more: the compiled programs of the first pass reused
        t0 = time.perf_counter()
        again = build_dataset(files, cfg, functions=fns)
        rows.append({"where": "this process, compiled", "workers": 0, "steps": again.num_rows,
                     "wall_s": time.perf_counter() - t0, "same": _same(again, ref)})
    for n in counts:
        t0 = time.perf_counter()
        got = build_dataset(files, cfg, scale=Scale(workers=n, ray=args.ray))
        rows.append({"where": "Ray" if args.ray else "local processes", "workers": n, "steps": got.num_rows,
                     "wall_s": time.perf_counter() - t0, "same": _same(got, ref)})
    base = rows[0]["steps"] / rows[0]["wall_s"]
    import jax

    print(f"dataset replay ({args.backend}), {len(files)} shard files, {ref.num_rows:,} steps, {cpu_name()} "
          f"({os.cpu_count()} CPUs), JAX device {jax.devices()[0].device_kind}")
    print("| where | workers | steps/s | vs this process | same table |")
    print("|---|---:|---:|---:|---|")
    for r in rows:
        r["steps_per_s"] = r["steps"] / r["wall_s"]
        print(f"| {r['where']} | {r['workers'] or '-'} | {r['steps_per_s']:.1f} | {r['steps_per_s'] / base:.2f}x | "
              f"{'yes' if r['same'] else 'NO'} |")
    print("JSON " + json.dumps({"benchmark": "replay", "backend": args.backend, "cpu": cpu_name(), "cpus": os.cpu_count(),
                                "device": jax.devices()[0].device_kind, "rows": rows}))
    return 0 if all(r["same"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
