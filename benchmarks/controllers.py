"""Per-decision time of every controller `emu compare` runs, on ONE CPU core.

Builds the controllers of ``emu compare`` from a pipeline run folder (baselines, the run's
exported J48 packages, the other learners trained on its examples, the MLP, the A*
controller on its map and the A* oracle), pins the process to one core with
single-threaded BLAS before anything starts a thread, and times ``act`` for one robot on
the observations of an Always Forward drive over held-out terrain 0
(`cloning.app.compare.decision_times`; the planners on the first 3 of them).

    .venv/bin/python benchmarks/controllers.py --run out/cpu400_500 [--cycles 20] [--learners cart,svm,knn,adaboost,mlp]

Prints a table and one JSON line (``{"benchmark": "controllers", ...}``).

The map A* planning on MJX (a GPU's figure; `cloning.evaluate.MapAStar` with
``backend="mjx"``) is a section of its own, and the process is then NOT pinned (the
option is read from the command line before anything is imported):

    .venv/bin/python benchmarks/controllers.py --run out/cpu400_500 --map-astar-backend mjx \
        [--map-astar-batch-nodes 16,32] [--map-astar-weights 1,2] [--map-astar-decisions 8] [--map-astar-episodes 16]

times only that controller, on the same observations and decisions as the native row,
after one untimed first decision whose wall time (the compile) is printed apart, once per
K (``--map-astar-batch-nodes``: nodes each search expands per backend call; the
oracle's is 16) and heuristic weight (``--map-astar-weights``; the oracle's is 1), with node expansions per decision and ms per search round (a GPU call
costs about the same at any small batch, so the rounds set the time). Every backend
call is one chunk of ``--map-astar-chunk`` rollouts (default 8 K, one search batch), so
one program is compiled per K. ``--map-astar-episodes N`` also drives N held-out
episodes per K, the N robots planning together (chunk 8 K N): successes show what a K
costs the controller. ``--map-astar-ladder 0.4:6`` shrinks the search (a quick check on
a CPU; not the controller's figure).
"""

from __future__ import annotations

import argparse
import os
import sys


def _number_list(kind, least, one: bool = False):
    """argparse type: a comma list (or with ``one`` a single value) of `kind` numbers >= least."""
    def parse(text):
        try:
            values = [kind(v) for v in str(text).split(",") if v.strip()]
        except ValueError:
            values = []
        if not values or (one and len(values) > 1) or not all(least <= v < float("inf") for v in values):
            what = {int: "integer", float: "number"}[kind]
            raise argparse.ArgumentTypeError(f"expected {'one ' + what if one else 'a comma list of ' + what + 's'} "
                                             f">= {least}, got {text!r}")
        return values[0] if one else values
    return parse


def _mjx_section(argv) -> bool:
    """Whether the command line asks for the map A* on MJX (then nothing is pinned)."""
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--map-astar-backend", default="native")
    return ap.parse_known_args(argv)[0].map_astar_backend == "mjx"


if not _mjx_section(sys.argv[1:]):
    for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_v, "1")
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _device import cpu_name, gpu_name  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv=None):
    from cloning.app import compare
    from emu_mjx import build_terrain, make_backend, random_sequence_specs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--learners", default="cart,svm,knn,adaboost,mlp")
    ap.add_argument("--extractors", default="planes_deviations")
    ap.add_argument("--no-planners", action="store_true", help="leave out the map A* and the oracle")
    ap.add_argument("--map-astar-backend", choices=("native", "mjx"), default="native",
                    help="mjx: time only the map A* planning on MJX, unpinned (module docstring)")
    ap.add_argument("--map-astar-chunk", type=_number_list(int, 0, one=True), default=0,
                    help="mjx: rollouts per backend call (0: 8 K per robot, one search batch)")
    ap.add_argument("--map-astar-batch-nodes", type=_number_list(int, 1), default="16",
                    help="mjx: comma list of K, nodes each search expands per backend call, timed side by side")
    ap.add_argument("--map-astar-weights", type=_number_list(float, 1), default="1",
                    help="mjx: comma list of heuristic weights w of the weighted A* (the oracle's: 1), crossed with K")
    ap.add_argument("--map-astar-decisions", type=_number_list(int, 1, one=True), default=3,
                    help="mjx: decisions timed per K")
    ap.add_argument("--map-astar-episodes", type=_number_list(int, 0, one=True), default=0,
                    help="mjx: also run this many held-out episodes per K, the robots planning together")
    ap.add_argument("--map-astar-ladder", default=None,
                    help="mjx: the search ladder as DIST:BUDGET,... (default: the oracle's, 1.0:150,0.4:50)")
    args = ap.parse_args(argv)
    if args.map_astar_backend == "mjx":
        return _map_astar_mjx(args)
    plan = 0 if args.no_planners else 1
    cfg = compare.CompareConfig(run_dir=os.path.abspath(args.run), out_dir="/tmp", episodes=1,
                                learners=tuple(args.learners.split(",")), extractors=tuple(args.extractors.split(",")),
                                map_astar_episodes=plan, oracle_episodes=plan, timing_cycles=args.cycles)
    pcfg, table = compare.read_run(cfg.run_dir)
    terrains = [build_terrain(s) for s in random_sequence_specs(1, pcfg.eval_seed)]
    entries = compare.controller_entries(cfg, pcfg, table, make_backend("native", terrains, nthread=1))
    timing = compare.decision_timing(entries, terrains, pcfg, args.cycles)
    print(f"device: CPU {cpu_name()}, one core; numpy {np.__version__}; run {args.run}")
    print(f"{'controller':<62}{'p50 ms':>10}{'p90 ms':>10}{'n':>5}")
    for name, t in timing.items():
        print(f"{name:<62}{t['p50_ms']:>10.2f}{t['p90_ms']:>10.2f}{t['n']:>5}")
    print("JSON " + json.dumps({"benchmark": "controllers", "device": cpu_name(), "one_core": True, "run": args.run,
                                "results": timing}))


def _map_astar_mjx(args):
    """The map A*'s per-decision time planning on MJX (module docstring), one row per
    ``--map-astar-batch-nodes`` K side by side; with ``--map-astar-episodes N`` also N
    held-out episodes per K, the N robots planning together. Prints rows and a JSON line."""
    import jax

    from cloning.app import compare
    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.harness import EpisodeConfig, run_episodes
    from emu_mjx import build_terrain, make_backend, random_sequence_specs

    pcfg, _ = compare.read_run(os.path.abspath(args.run), examples=False)
    n_ep = args.map_astar_episodes
    terrains = [build_terrain(s) for s in random_sequence_specs(max(1, n_ep), pcfg.eval_seed)]
    n = args.map_astar_decisions
    rec = compare.ObservationRecorder()  # the native row's observations: an Always Forward drive over terrain 0
    run_episodes(rec, make_backend("native", terrains[:1]), [0], EpisodeConfig(step_budget=max(args.cycles, n),
                                                                               seed=pcfg.eval_seed),
                 sense=make_sensor(terrains[:1], cell=pcfg.dataset.sensor_cell, seed=pcfg.eval_seed))
    obs = rec.observations[:n]
    device = gpu_name() or f"CPU {cpu_name()}"
    cores = len(os.sched_getaffinity(0))
    print(f"device: {device} (JAX {jax.__version__}, {jax.devices()[0].platform}), {cores} CPU cores; run {args.run}",
          flush=True)
    rows = []
    variants = [(k, w) for k in args.map_astar_batch_nodes for w in args.map_astar_weights]
    for k, w in variants:
        ctl = _map_astar(args, k, w, args.map_astar_chunk or 8 * k)
        row = {"batch_nodes": k, "heuristic_weight": w, "chunk": ctl.oracle.chunk, "search": ctl.oracle.to_dict(),
               **_decisions(ctl, obs)}
        if n_ep:
            ep = _map_astar(args, k, w, args.map_astar_chunk or 8 * k * n_ep)
            t0 = time.perf_counter()
            r = run_episodes(ep, make_backend("native", terrains[:n_ep]), np.arange(n_ep),
                             EpisodeConfig(step_budget=pcfg.step_budget, seed=pcfg.eval_seed),
                             sense=make_sensor(terrains[:n_ep], cell=pcfg.dataset.sensor_cell, seed=pcfg.eval_seed))
            row.update(episodes=n_ep, successes=r.successes, episode_cycles=int(np.max(r.steps)),
                       episodes_wall_s=round(time.perf_counter() - t0, 1))
        rows.append(row)
        print({k_: v for k_, v in row.items() if k_ != "search"}, flush=True)
    print(f"{'K':>4}{'w':>5}{'chunk':>7}{'first s':>9}{'p50 ms':>10}{'p90 ms':>10}{'expansions':>12}{'ms/round':>10}"
          f"{'n':>4}{'episodes':>10}{'goal':>6}{'wall s':>8}")
    for r in rows:
        print(f"{r['batch_nodes']:>4}{r['heuristic_weight']:>5.1f}{r['chunk']:>7}{r['first_decision_s']:>9.1f}{r['p50_ms']:>10.1f}{r['p90_ms']:>10.1f}"
              f"{r['mean_expansions']:>12.1f}{r['ms_per_round']:>10.1f}{r['n']:>4}{r.get('episodes', 0):>10}"
              f"{r.get('successes', '-'):>6}{r.get('episodes_wall_s', '-'):>8}")
    print("JSON " + json.dumps({"benchmark": "controllers", "section": "map_astar_mjx", "device": device,
                                "cpu_cores": cores, "run": args.run, "rows": rows}))


def _map_astar(args, batch_nodes: int, weight: float, chunk: int):
    """The MJX map A* with the oracle's search at K = ``batch_nodes`` and heuristic weight
    ``weight``, ``chunk`` rollouts per backend call."""
    import dataclasses

    from cloning.evaluate.map_astar import MapAStar
    from search.oracle import OracleConfig

    base = OracleConfig()
    oracle = OracleConfig(search=dataclasses.replace(base.search, batch_nodes=batch_nodes, heuristic_weight=weight),
                          chunk=chunk)
    if args.map_astar_ladder:
        oracle = dataclasses.replace(oracle, ladder=tuple((float(d), int(b)) for d, b in
                                                          (r.split(":") for r in args.map_astar_ladder.split(","))))
    return MapAStar(oracle=oracle, backend="mjx", name=f"A* on its map (flat unknown), MJX, K={batch_nodes}, w={weight:g}")


def _decisions(ctl, obs) -> dict:
    """One robot's decisions on `obs` after an untimed first one (its wall time: the compile):
    `compare.decision_times`, node expansions per decision and ms per search round (K nodes
    at a time)."""
    from cloning.app import compare

    t0 = time.perf_counter()
    ctl.act(ctl.reset(1), obs[0])
    first = time.perf_counter() - t0
    states, t0 = [], time.perf_counter()
    t = compare.decision_times(ctl, obs, warm_up=False, states=states)
    total_ms = (time.perf_counter() - t0) * 1e3
    ex = np.diff([0] + [int(st.expansions[0]) for st in states])
    rounds = int(np.sum(-(-ex // ctl.oracle.search.batch_nodes)))
    return {"first_decision_s": round(first, 2), **t, "mean_expansions": float(np.mean(ex)),
            "ms_per_round": total_ms / max(rounds, 1)}


if __name__ == "__main__":
    main()
