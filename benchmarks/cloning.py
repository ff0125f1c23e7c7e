"""Onboard decision latency of the exported controller: features + model + Robot Stuck rule.

Exports a J48 controller, or with ``--learner mlp`` the MLP (a network of ``--hidden``
units, trained for ``--epochs``), trained on a dataset of ``--extractor`` replayed from a
synthetic drive over a random Irregular stepfield sequence, imports the exported
``emu_controller`` package (numpy only) and times ``Controller.act(frame)`` on ONE CPU core
(``sched_setaffinity`` + single-threaded BLAS): world-model fusion, feature extraction,
tree or network evaluation, stuck rule, with and without the rules that fired
(``explain``; a network has none). Also the pieces: features only, model + stuck rule only.
Goal: p99 < 2 ms.

J48 training time against Weka's J48 on the same data is measured by
``benchmarks/j48_vs_weka.py`` (see docs/j48.md); it is not repeated here.

    .venv/bin/python benchmarks/cloning.py [--frames 100] [--repeats 3] [--extractor planes_deviations]
    .venv/bin/python benchmarks/cloning.py --learner mlp [--hidden 64,64] [--epochs 60]
    .venv/bin/python benchmarks/cloning.py --save out/bench      # export + frames only
    python3 benchmarks/cloning.py --run out/bench                # time a saved package: numpy only
                                                                 # (e.g. on a quieter machine)

Prints a table and one JSON line (``{"benchmark": "cloning_runtime", ...}``).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _device import cpu_name  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def drive(n_frames: int, seed: int = 0):
    """Rest states of a drive along the corridor of a random sequence (0.03 m per step)."""
    from emu_mjx import build_terrain, sequence_spec
    from search.traces import Episode

    spec = sequence_spec(seed=seed)
    t = build_terrain(spec)
    g = np.random.default_rng(seed)
    x = t.start[0] + 0.03 * np.arange(n_frames)
    y = t.start[1] + 0.05 * np.sin(np.arange(n_frames) / 7)
    yaw = 0.1 * np.sin(np.arange(n_frames) / 5)
    z = 0.11 + np.asarray([t.height_at(a, b) for a, b in zip(x, y)]).reshape(-1)
    qpos = np.zeros((n_frames, 11))
    qpos[:, 0], qpos[:, 1], qpos[:, 2] = x, y, z
    qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    pose = np.stack([x, y, yaw], 1)
    act = g.integers(0, 8, n_frames)
    return Episode(terrain_id=seed, instructor="autonomous", terrain_spec=spec.to_json(), terrain_seed=seed, seed=seed,
                   status="solved", qpos=qpos, qvel=np.zeros((n_frames, 10)), pose=pose, next_pose=pose, action=act,
                   outcome=np.zeros(n_frames, np.int8), footprint=np.full(n_frames, 0.8),
                   run=np.zeros(n_frames, np.int16), goal_x=np.full(n_frames, 1.0), key=np.zeros((n_frames, 2), np.uint32))


def frames_of(ep, seed=0):
    from cloning.learn.dataset import DatasetConfig, terrain_arrays
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import sense_numpy

    cfg = DatasetConfig()
    h, origin, goal = terrain_arrays(ep.terrain_spec, cfg.sensor_cell)
    g = np.random.default_rng(seed)
    out = []
    for s in range(ep.steps):
        fr = sense_numpy(g, h, cfg.sensor_cell, origin, ep.qpos[s, :3], quat_to_matrix(ep.qpos[s, 3:7]), goal, cfg.sensors)
        out.append({"range": fr.range, "attitude": fr.attitude, "pose": fr.pose, "goal": fr.goal})
    return out


def pct(a, q):
    return float(np.percentile(np.asarray(a) * 1e3, q))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--extractor", default="planes_deviations",
                    choices=["planes_deviations", "block_patterns", "height_patch", "paper_both"])
    ap.add_argument("--train", type=int, default=3000, help="training examples for the tree or the MLP")
    ap.add_argument("--learner", choices=["j48", "mlp"], default="j48", help="the exported model: a tree or the MLP")
    ap.add_argument("--hidden", default=None, help="the MLP's hidden widths, e.g. 64,64 (default: the learner's)")
    ap.add_argument("--epochs", type=int, default=None, help="the MLP's training epochs (default: the learner's)")
    ap.add_argument("--save", help="write the exported package and the frames here, do not time")
    ap.add_argument("--run", help="time the package and frames saved by --save (needs numpy only)")
    args = ap.parse_args(argv)
    if args.run:
        return time_package(os.path.join(args.run, "pkg"), os.path.join(args.run, "frames.npz"), args.repeats,
                            args.extractor)

    from cloning.deploy.export import export_controller
    from cloning.learn.dataset import DatasetConfig, build_dataset, examples
    from cloning.learn.learners import fit_learner

    ep = drive(args.frames)
    table = build_dataset([[ep]], DatasetConfig(seed=1, extractors=(args.extractor,)))
    X, _, _ = examples(table, args.extractor)
    # a tree of realistic size: labels from a fixed random rule on the replayed features,
    # plus resampled rows with noise so the tree has many leaves
    g = np.random.default_rng(0)
    rows = g.integers(0, len(X), args.train)
    Xt = X[rows] + g.normal(0, 0.01, (args.train, X.shape[1])).astype(np.float32)
    w = g.normal(size=X.shape[1])
    score = np.nan_to_num(Xt) @ w
    yt = np.digitize(score, np.quantile(score, np.linspace(0, 1, 9)[1:-1])) % 8
    yt = np.where(g.random(args.train) < 0.2, g.integers(0, 8, args.train), yt)
    options = {}
    if args.learner == "mlp":
        options = {k: v for k, v in (("hidden", args.hidden and tuple(int(h) for h in args.hidden.split(","))),
                                     ("epochs", args.epochs)) if v is not None}
    model = fit_learner(args.learner, Xt, yt, **options)
    root = args.save or tempfile.mkdtemp(prefix="emu-bench-")
    out = export_controller(model, os.path.join(root, "pkg"), extractor=args.extractor, overwrite=True)
    frames = frames_of(ep)
    np.savez(os.path.join(root, "frames.npz"), **{k: np.stack([f[k] for f in frames]) for k in frames[0]})
    if args.save:
        print(f"saved {out} and {root}/frames.npz")
        return
    time_package(out, os.path.join(root, "frames.npz"), args.repeats, args.extractor)


def _model_size(ctl) -> dict:
    """The package's model for the report: tree nodes and depth, or the network's widths and weights."""
    if ctl.kind == "tree":
        return {"text": f"tree {ctl.tree.n_nodes} nodes, depth {ctl.tree.max_depth}", "tree_nodes": ctl.tree.n_nodes}
    sizes = [2 * ctl.n_features, *ctl.net.hidden, ctl.net.n_classes]
    return {"text": f"network {'-'.join(map(str, sizes))} ({ctl.net.n_params:,} weights)", "net_sizes": sizes,
            "net_weights": ctl.net.n_params}


def time_package(pkg: str, frames_npz: str, repeats: int, extractor: str):
    """Time the exported package at ``pkg`` on the frames in ``frames_npz`` (numpy only)."""
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        pinned = True
    except (AttributeError, OSError):
        pinned = False
    sys.path.insert(0, pkg)
    from emu_controller import Controller

    z = np.load(frames_npz)
    frames = [{k: z[k][i] for k in ("range", "attitude", "pose", "goal")} for i in range(len(z["range"]))]
    ctl = Controller.load()
    extractor = ctl.extractor
    res = {"act": [], "act_cpu": [], "act_explain": [], "features": [], "model_stuck": []}
    for _ in range(2):  # warm-up
        for fr in frames[:5]:
            ctl.act(fr)
        ctl.reset()
    feats = []
    for r in range(repeats):
        ctl.reset()
        for fr in frames:
            c0, t0 = time.thread_time(), time.perf_counter()
            d = ctl.act(fr, explain=False)
            res["act"].append(time.perf_counter() - t0)
            res["act_cpu"].append(time.thread_time() - c0)
            feats.append((d.features, fr["pose"]))
        ctl.reset()
        for fr in frames:
            t0 = time.perf_counter()
            ctl.act(fr, explain=True)
            res["act_explain"].append(time.perf_counter() - t0)
        ctl.reset()
        for fr in frames:
            t0 = time.perf_counter()
            ctl.features(fr)
            res["features"].append(time.perf_counter() - t0)
        ctl.reset()
        for x, pose in feats[-len(frames):]:
            t0 = time.perf_counter()
            ctl.decide(x, pose=pose, explain=False)
            res["model_stuck"].append(time.perf_counter() - t0)
    model = _model_size(ctl)
    print(f"device: CPU {cpu_name()}, one core pinned={pinned}; numpy {np.__version__}; "
          f"{model['text']}; {extractor}; {len(frames)} frames x {repeats}")
    print(f"{'what':<28}{'p50 ms':>10}{'p99 ms':>10}{'max ms':>10}")
    rows_out = {}
    for k, label in (("act", f"act (features+{ctl.kind}+stuck)"), ("act_cpu", "  the same, thread CPU time"),
                     ("act_explain", "act + rules_fired"),
                     ("features", "features only"), ("model_stuck", f"{ctl.kind} + stuck only")):
        p50, p99, mx = pct(res[k], 50), pct(res[k], 99), float(np.max(res[k]) * 1e3)
        rows_out[k] = {"p50_ms": round(p50, 4), "p99_ms": round(p99, 4), "max_ms": round(mx, 4), "n": len(res[k])}
        print(f"{label:<28}{p50:>10.3f}{p99:>10.3f}{mx:>10.3f}")
    ok = rows_out["act"]["p99_ms"] < 2.0
    print(f"goal p99 < 2 ms (wall clock): {'met' if ok else 'NOT met'}; thread CPU time p99 "
          f"{rows_out['act_cpu']['p99_ms']:.3f} ms (time the process was not running is not in it: "
          "a wall-clock tail above it was spent off the core)")
    print(json.dumps({"benchmark": "cloning_runtime", "device": cpu_name(), "one_core": pinned,
                      "numpy": np.__version__, "extractor": extractor, "model_kind": ctl.kind,
                      **{k: v for k, v in model.items() if k != "text"},
                      "frames": len(frames), "repeats": repeats, "results": rows_out, "goal_p99_met": ok}))




if __name__ == "__main__":
    main()
