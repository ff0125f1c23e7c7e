"""Frames per second from range image to both feature vectors (world model + Block
Patterns + Planes and Deviations), numpy on one core and JAX on the default device.

    python benchmarks/features.py                    # CPU: numpy + JAX batches up to 256
    python benchmarks/features.py --max-batch 65536  # on a GPU

Input frames are rendered once by the JAX imager from a random stepfield (16 distinct
robot poses, tiled to the batch). One timed call = one step of B robots: fuse a frame into
each robot's world store, build the robot-relative grid, extract both vectors. Batches
larger than ``--chunk`` (default 4096) are stepped as separate chunks, one jitted call
each, so no whole-batch temporary is built (the per-robot store is 192 x 192 x 2 float32
= 295 KB; 65,536 robots hold 19 GB). Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

if "--no-pin" not in sys.argv:  # numpy on one core: set before numpy is imported
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(v, "1")

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402


def make_frames(n: int, seed: int = 0):
    """n distinct frames (numpy arrays, leading axis n) over a random stepfield."""
    import jax

    from emu_mjx import sensors as S

    rng = np.random.default_rng(seed)
    cell = 0.01
    h = np.kron(rng.integers(0, 5, (14, 40)) * 0.025, np.ones((10, 10))).astype(np.float32)
    origin = np.array([-0.7, -0.7], np.float32)
    xs = np.linspace(0.0, 2.0, n)
    ps = np.stack([xs, 0.05 * np.sin(xs * 3), 0.10 + 0.02 * rng.random(n)], -1).astype(np.float32)
    Rs = np.stack([S.rpy_to_matrix(0.05 * rng.standard_normal(), 0.1 * rng.standard_normal(), 0.2 * rng.standard_normal())
                   for _ in range(n)]).astype(np.float32)
    f = S.render_batch_fn(S.SensorParams())(
        jax.random.split(jax.random.key(seed), n), np.broadcast_to(h, (n,) + h.shape), np.full(n, cell, np.float32),
        np.broadcast_to(origin, (n, 2)), ps, Rs, np.broadcast_to(np.array([-0.5, 0.5, 0.0], np.float32), (n, 3)))
    return S.Frame(*[np.asarray(a) for a in f])


def bench_numpy(frames, n_steps: int, cam, fp):
    from cloning.core import features as F
    from cloning.core import world_model as W

    st = W.init_state(fp.world)
    n = frames.range.shape[0]
    one = lambda k: S_frame(frames, k % n)  # noqa: E731
    for k in range(5):
        st, _, bp, pd = F.step(st, one(k), cam, fp, np)
    blocks = []  # best of 5 blocks: robust to other load on a shared CPU
    m = max(n_steps // 5, 1)
    for b in range(5):
        t = time.perf_counter()
        for k in range(m):
            st, _, bp, pd = F.step(st, one(b * m + k), cam, fp, np)
        blocks.append((time.perf_counter() - t) / m)
    return min(blocks), float(np.median(blocks))


def S_frame(frames, k):
    from emu_mjx.sensors import Frame

    return Frame(*[a[k] for a in frames])


def bench_jax(frames, batch: int, chunk: int, cam, fp, repeats: int):
    """Median seconds for one step of ``batch`` robots.

    Batches larger than ``chunk`` are held as separate chunk states and stepped by one
    jitted call per chunk (state donated), so no whole-batch temporary is ever built; a
    65,536-robot batch holds 19 GB of stores plus one chunk's temporaries.
    """
    import jax
    import jax.numpy as jnp

    from cloning.core import features as F

    chunk = min(chunk, batch)
    nc = batch // chunk
    one = jax.vmap(lambda s, f: F.step(s, f, cam, fp, jnp))
    fn = jax.jit(lambda s, f: (lambda o: (o[0], o[2], o[3]))(one(s, f)), donate_argnums=0)
    n = frames.range.shape[0]
    reps = -(-chunk // n)
    tile = lambda a: jnp.tile(jnp.asarray(a), (reps,) + (1,) * (a.ndim - 1))[:chunk]  # noqa: E731
    fr = frames._replace(reflectance=np.zeros((n, 1, 1), np.float32))  # not used by the world model
    fr = jax.tree.map(tile, fr)  # one chunk of frames, fed to every chunk of robots
    states = [jax.tree.map(lambda a: jnp.array(a), F.batch_state(fp, chunk)) for _ in range(nc)]

    def step_all(states):
        out = [fn(s, fr) for s in states]
        jax.block_until_ready([o[1] for o in out] + [o[0] for o in out])
        return [o[0] for o in out], out[0][1]

    t0 = time.perf_counter()
    states, bp = step_all(states)
    compile_s = time.perf_counter() - t0
    times = []  # median of repeats
    for _ in range(repeats):
        t = time.perf_counter()
        states, bp = step_all(states)
        times.append(time.perf_counter() - t)
    nan_bp = float(np.isnan(np.asarray(bp[:64])).mean())
    return float(np.median(times)), compile_s, nan_bp


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-batch", type=int, default=256)
    ap.add_argument("--chunk", type=int, default=4096, help="robots per jitted call for large batches")
    ap.add_argument("--numpy-steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-numpy", action="store_true")
    ap.add_argument("--no-pin", action="store_true", help="do not limit numpy to one thread")
    args = ap.parse_args(argv)

    import jax

    from cloning.core import features as F
    from cloning.core import world_model as W
    from emu_mjx import sensors as S

    fp = F.FeatureParams()
    cam = W.Camera(*S.camera_arrays(S.SensorParams()))
    frames = make_frames(16)
    dev = jax.devices()[0]
    result = {
        "benchmark": "features",
        "device_kind": dev.device_kind,
        "platform": dev.platform,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "cpu_count": os.cpu_count(),
        "ray_stride": list(fp.world.ray_stride),
        "window": fp.world.window,
        "bp_len": len(F.block_patterns_spec(fp)),
        "pd_len": len(F.planes_deviations_spec(fp)),
        "jax_runs": [],
    }
    rows = []
    if not args.no_numpy:
        dt, dt_med = bench_numpy(frames, args.numpy_steps, cam, fp)
        result["numpy_ms_per_frame"] = dt * 1e3
        result["numpy_ms_per_frame_median_block"] = dt_med * 1e3
        result["numpy_fps"] = 1.0 / dt
        rows.append(("numpy (1 core)", 1, dt * 1e3, 1.0 / dt, float("nan")))
    batches = [b for b in (1, 16, 256, 1024, 4096, 16384, 65536) if b <= args.max_batch]
    if args.max_batch not in batches:
        batches.append(args.max_batch)
    for b in batches:
        chunk = min(args.chunk, b)
        if b % chunk:
            print(f"skip batch {b}: not a multiple of chunk {chunk}", file=sys.stderr)
            continue
        t, comp, nan_bp = bench_jax(frames, b, chunk, cam, fp, args.repeats)
        result["jax_runs"].append({"batch": b, "chunk": chunk, "s_per_step": t, "fps": b / t,
                                   "compile_s": comp, "bp_nan_fraction": nan_bp})
        rows.append((f"jax {dev.platform}", b, t / b * 1e3, b / t, comp))
        print(f"  batch {b}: {b / t:.0f} frames/s (compile {comp:.1f} s)", flush=True)
    print(f"device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}; numpy {np.__version__}")
    print(f"{'path':<16}{'batch':>8}{'ms/frame':>12}{'frames/s':>14}{'compile s':>11}")
    for name, b, ms, fps, comp in rows:
        print(f"{name:<16}{b:>8}{ms:>12.4f}{fps:>14.0f}{comp:>11.1f}")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
