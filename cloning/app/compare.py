"""`emu compare`: every learner and planner on the same held-out episodes, one table, one figure.

From a pipeline run folder (its config.json, dataset.parquet and exported packages in
models/), on the run's held-out terrains (its ``eval_seed``; the first ``--episodes``):

- baselines: Always Forward, Default MDP;
- the clones: the run's exported J48 packages (models/<extractor>-stuck|nostuck), driven
  by their own runtime (`cloning.evaluate.ClonedController`);
- other learners, trained here on the same examples as the clones (the run's sensing
  footprint filter; every filtered example, as the run's size selection kept): CART, SVM,
  kNN (for LWR), AdaBoost (`cloning.learn.learners`) and the MLP (`cloning.learn.neural`),
  with and without the Robot Stuck rule (the run's pf), through
  `cloning.evaluate.LearnerController` (the runtime's feature pipeline);
- the A* controller on the robot's own map (`cloning.evaluate.MapAStar`) on the first
  ``--map-astar-episodes`` terrains, and the A* oracle (true terrain and state) on the
  first ``--oracle-episodes``.

Writes into ``--out``: compare.md (the table: n, success, 95 % Wilson interval,
two-sided Fisher p against Default MDP on the same episodes and its Holm-corrected
value over the whole family, failures by kind, per-decision time on one CPU core, model
size, training time), compare.json (the same numbers), compare.png (success with
intervals and per-decision time, every controller), episodes/ (each controller's
episodes, reused when started again with the same inputs: `stages.json`).

Per-decision time: before any evaluation, the process is pinned to one CPU core (BLAS
threads limited to one) and each controller decides, one robot, on the observations of an
Always Forward drive over held-out terrain 0 (``--timing-cycles`` of them, 3 for the
planners); the median and 90th percentile of ``act`` are reported.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import numpy as np

from cloning.app.sim_commands import check_count
from cloning.learn.learners import LEARNERS
from emu_mjx.files import atomic_write, atomic_write_json, read_json

__all__ = ["CompareConfig", "CompareEntry", "ObservationRecorder", "add_compare_arguments", "compare_markdown",
           "controller_entries", "decision_timing", "decision_times", "holm_table", "read_run", "run_compare"]

# the registered learners trained here, by label (J48 is compared as the run's exported clones)
LEARNER_LABELS = {k: s.label for k, s in LEARNERS.items() if k != "j48"}
DEFAULT_MDP = "Default MDP"
PLANNER_TIMING_CYCLES = 3


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    """What `emu compare` runs (module docstring). learners: of `LEARNER_LABELS`;
    extractors: feature sets the learners are trained on; stuck_variants: the Robot Stuck
    rule on and/or off for them; map_unknown: the map A*'s rule for unknown cells;
    map_astar_backend: where the map A* runs its rollouts ("native" or "mjx": a GPU's);
    map_astar_weight: the heuristic weight w of its weighted A* searches (the oracle's: 1)."""

    run_dir: str
    out_dir: str
    episodes: int = 100
    learners: tuple[str, ...] = ("cart", "svm", "knn", "adaboost", "mlp")
    extractors: tuple[str, ...] = ("planes_deviations",)
    stuck_variants: tuple[bool, ...] = (True, False)
    clones: bool = True
    map_astar_episodes: int = 0
    map_unknown: str = "flat"
    map_astar_backend: str = "native"
    map_astar_weight: float = 1.0
    oracle_episodes: int = 0
    timing_cycles: int = 20

    def __post_init__(self):
        bad = [k for k in self.learners if k not in LEARNER_LABELS]
        if bad:
            raise ValueError(f"--learners: unknown {bad}; expected some of {', '.join(LEARNER_LABELS)}")
        if self.map_astar_backend not in ("native", "mjx"):
            raise ValueError(f"--map-astar-backend: expected native or mjx, got {self.map_astar_backend!r}")
        w = self.map_astar_weight
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 1):
            raise ValueError(f"--map-astar-weight: expected a number >= 1, got {w!r}")
        for name in ("episodes", "map_astar_episodes", "oracle_episodes", "timing_cycles"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < (1 if name == "episodes" else 0):
                raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= "
                                 f"{1 if name == 'episodes' else 0}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class CompareEntry:
    """One controller of the comparison: the controller, the episodes it runs (the first
    n held-out terrains), what it is (JSON-able, its identity for the episode cache)."""

    controller: object
    n: int
    info: dict


def read_run(run_dir: str, examples: bool = True):
    """(PipelineConfig, training table, or None without `examples`) of a pipeline run folder."""
    from cloning.app.config import load_run_config
    from cloning.learn.dataset import filter_footprint, read_dataset

    if not os.path.isfile(os.path.join(run_dir, "config.json")):
        raise ValueError(f"--run {run_dir!r}: no config.json (a pipeline run folder is expected)")
    cfg = load_run_config(run_dir)
    if not examples:
        return cfg, None
    table = read_dataset(os.path.join(run_dir, "dataset.parquet"))
    if cfg.footprint:
        table = filter_footprint(table, *cfg.footprint, keep_unknown=True)
    return cfg, table


def _fit(kind: str, X, y):
    """(model, training seconds, size text) of learner `kind` on X, y, without the examples
    of classes rarer than it can fit (`LearnerSpec.min_class_examples`; svm: classes seen
    only once, which its Platt scaling cannot calibrate)."""
    from cloning.learn.learners import fit_learner

    spec = LEARNERS[kind]
    if spec.min_class_examples > 1:
        keep = np.bincount(y, minlength=8)[y] >= spec.min_class_examples
        X, y = X[keep], y[keep]
    t0 = time.perf_counter()
    m = fit_learner(kind, X, y, seed=0)
    return m, time.perf_counter() - t0, spec.size_of(m, len(y))


def _learners(cfg: CompareConfig, pcfg, table) -> list[CompareEntry]:
    from cloning.core import features as F
    from cloning.evaluate.learner_controller import LearnerController
    from cloning.learn.dataset import examples

    out = []
    for ex in cfg.extractors if cfg.learners else ():  # no learners: no examples read (run_compare's table is None)
        X, y, _ = examples(table, ex)
        for kind in cfg.learners:
            model, took, size = _fit(kind, X, y)
            print(f"[emu] {LEARNER_LABELS[kind]} on {len(y):,} {ex} examples: {took:.1f} s, {size}", flush=True)
            for stuck in cfg.stuck_variants:
                name = f"{LEARNER_LABELS[kind]} / {F.EXTRACTORS[ex].label} / {'Robot Stuck' if stuck else 'no Robot Stuck'}"
                c = LearnerController(model, name, extractor=ex, stuck=pcfg.stuck if stuck else None)
                out.append(CompareEntry(c, cfg.episodes, {"kind": kind, "extractor": ex, "stuck": stuck, "examples": len(y),
                                                    "size": size, "train_s": round(took, 2),
                                                    "exportable": LEARNERS[kind].exportable,
                                                    "options": model.options}))
    return out


def _clones(cfg: CompareConfig, pcfg) -> list[CompareEntry]:
    from cloning.app.run import file_sha
    from cloning.core import features as F
    from cloning.core.tree import num_leaves, tree_from_dict
    from cloning.evaluate.cloned import ClonedController, load_runtime

    out = []
    for ex in pcfg.extractors:
        for stuck in pcfg.stuck_variants:
            pkg = os.path.join(cfg.run_dir, "models", f"{ex}-{'stuck' if stuck else 'nostuck'}")
            model = os.path.join(pkg, "emu_controller", "model.json")
            if not os.path.isfile(model):
                continue
            rt = load_runtime(pkg)
            payload = rt.load_model_file(model)
            leaves = int(num_leaves(tree_from_dict(payload["tree"])))
            name = f"J48 (exported) / {F.EXTRACTORS[ex].label} / {'Robot Stuck' if stuck else 'no Robot Stuck'}"
            out.append(CompareEntry(ClonedController(pkg, name), cfg.episodes,
                              {"kind": "j48", "extractor": ex, "stuck": stuck, "model_sha": file_sha(model),
                               "examples": payload["provenance"].get("examples"), "size": f"{leaves} leaves",
                               "exportable": True}))
    return out


def controller_entries(cfg: CompareConfig, pcfg, table, backend) -> list[CompareEntry]:
    from cloning.evaluate.controllers import AlwaysForward
    from cloning.evaluate.map_astar import MapAStar, MapConfig
    from search.default_mdp import DefaultMDP
    from search.oracle import AStarOracle, OracleConfig

    out = [CompareEntry(AlwaysForward(), cfg.episodes, {"kind": "baseline"}),
           CompareEntry(DefaultMDP(), cfg.episodes, {"kind": "baseline", **dataclasses.asdict(DefaultMDP())})]
    if cfg.clones:
        out += _clones(cfg, pcfg)
    out += _learners(cfg, pcfg, table)
    if cfg.map_astar_episodes:
        mjx = cfg.map_astar_backend == "mjx"
        w = float(cfg.map_astar_weight)
        search = dataclasses.replace(OracleConfig().search, heuristic_weight=w)
        m = MapAStar(map=MapConfig(unknown=cfg.map_unknown), oracle=OracleConfig(search=search),
                     backend=cfg.map_astar_backend,
                     name=f"A* on its map ({cfg.map_unknown} unknown{', MJX' if mjx else ''}{f', w={w:g}' if w != 1 else ''})")
        out.append(CompareEntry(m, min(cfg.map_astar_episodes, cfg.episodes),
                          {"kind": "map_astar", "map": m.map.to_dict(), "search": m.oracle.to_dict(),
                           **({"backend": "mjx"} if mjx else {})}))  # native keys as before: cached episodes hold
    if cfg.oracle_episodes:
        o = AStarOracle(backend)
        out.append(CompareEntry(o, min(cfg.oracle_episodes, cfg.episodes), {"kind": "oracle", "search": o.config.to_dict()}))
    return out


# ------------------------------------------------------------------------------ timing


class ObservationRecorder:
    """Always Forward that keeps every observation it was given."""

    name, needs_frames = "recorder", True

    def __init__(self):
        self.observations = []

    def reset(self, batch):
        return None

    def act(self, state, obs):
        self.observations.append(obs)
        return np.ones(len(obs.pose), np.int32), state


def decision_times(controller, observations, warm_up: bool = True, states: list | None = None) -> dict:
    """Wall time of ``controller.act`` for one robot on `observations` (in order, from one
    reset, after one untimed warm-up decision on the first unless ``warm_up`` is False):
    {"p50_ms", "p90_ms", "n"}. ``states``: a list the controller's state after each
    decision is appended to (its counters, e.g. `MapAStarState.expansions`)."""
    if warm_up:
        controller.act(controller.reset(1), observations[0])
    state, dt = controller.reset(1), []
    for obs in observations:
        t0 = time.perf_counter()
        _, state = controller.act(state, obs)
        dt.append(time.perf_counter() - t0)
        if states is not None:
            states.append(state)
    dt = np.asarray(dt) * 1e3
    return {"p50_ms": float(np.median(dt)), "p90_ms": float(np.percentile(dt, 90)), "n": len(dt)}


def decision_timing(entries: list[CompareEntry], terrains, pcfg, cycles: int) -> dict:
    """name -> `decision_times` on one pinned CPU core (module docstring); the affinity is
    restored afterwards. Planners get a single-threaded backend of their own."""
    from threadpoolctl import threadpool_limits

    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.harness import EpisodeConfig, run_episodes
    from cloning.evaluate.map_astar import MapAStar
    from emu_mjx import make_backend
    from search.oracle import AStarOracle

    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    try:
        with threadpool_limits(1):
            backend = make_backend("native", terrains[:1], nthread=1)
            rec = ObservationRecorder()
            run_episodes(rec, backend, [0], EpisodeConfig(step_budget=max(cycles, PLANNER_TIMING_CYCLES),
                                                          seed=pcfg.eval_seed),
                         sense=make_sensor(terrains[:1], cell=pcfg.dataset.sensor_cell, seed=pcfg.eval_seed))
            out = {}
            for e in entries:
                c, obs = e.controller, rec.observations[:cycles]
                if isinstance(c, AStarOracle):
                    c, obs = AStarOracle(backend), obs[:PLANNER_TIMING_CYCLES]
                elif isinstance(c, MapAStar):
                    c, obs = dataclasses.replace(c, nthread=1), obs[:PLANNER_TIMING_CYCLES]
                out[e.controller.name] = decision_times(c, obs)
                print(f"[emu] decision time {e.controller.name}: {out[e.controller.name]['p50_ms']:.1f} ms", flush=True)
            return out
    finally:
        os.sched_setaffinity(0, before)


def _timed(cfg: CompareConfig, pcfg, entries: list[CompareEntry], terrains) -> dict:
    """`decision_timing`, reused from ``out/timing.json`` when measured before for the same
    controllers and cycles (`stages.json`): a resumed run does not time again."""
    from cloning.app.run import Stages

    inputs = {"controllers": [[e.controller.name, {k: v for k, v in e.info.items() if k != "train_s"}]
                              for e in entries], "cycles": cfg.timing_cycles,
              "terrain": terrains[0].spec.to_json()}
    t, _ = Stages(cfg.out_dir).reuse("timing", inputs, os.path.join(cfg.out_dir, "timing.json"),
                                      lambda: decision_timing(entries, terrains, pcfg, cfg.timing_cycles), atomic_write_json,
                                      lambda p: read_json(p, dict))
    return t


# ------------------------------------------------------------------------------ episodes


def episode_inputs(e: CompareEntry, ec, terrains, sensor_cell: float, dataset_sha: str | None) -> dict:
    """What one controller's episodes depend on (their cache key): its name and identity
    (`CompareEntry.info` without the measured training time), the episode settings, its terrains,
    the sensing cell and, for a learner trained here, the dataset's SHA-256."""
    info = {k: v for k, v in e.info.items() if k != "train_s"}
    inputs = {"name": e.controller.name, "info": info, "episodes": dataclasses.asdict(ec), "n": e.n,
              "terrains": [t.spec.to_json() for t in terrains[:e.n]], "sensor_cell": sensor_cell}
    if e.info.get("kind") in LEARNER_LABELS:
        inputs["dataset"] = dataset_sha
    return inputs


def _episodes(cfg: CompareConfig, pcfg, entries: list[CompareEntry], backend, terrains, progress: bool = False) -> dict:
    """name -> `EpisodeResults` of each entry on its first n held-out terrains, reused from
    ``out/episodes/`` when finished before from the same inputs (`stages.json`); progress:
    a bar over each entry's episodes."""
    from cloning.app.run import Stages, file_sha, fingerprint, load_results, save_results
    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.harness import EpisodeConfig, run_episodes

    stages = Stages(cfg.out_dir)
    sense = make_sensor(terrains, cell=pcfg.dataset.sensor_cell, seed=pcfg.eval_seed)
    ec = EpisodeConfig(step_budget=pcfg.step_budget, seed=pcfg.eval_seed)
    dataset_sha = file_sha(os.path.join(cfg.run_dir, "dataset.parquet")) if cfg.learners else None
    out = {}
    for e in entries:
        name = e.controller.name
        inputs = episode_inputs(e, ec, terrains, pcfg.dataset.sensor_cell, dataset_sha)
        path = os.path.join(cfg.out_dir, "episodes", fingerprint(name)[:16] + ".npz")
        t0 = time.perf_counter()
        r, reused = stages.reuse(f"episodes/{name}", inputs, path,
                                 lambda e=e: run_episodes(e.controller, backend, np.arange(e.n), ec, sense=sense,
                                                          progress=progress),
                                 save_results, load_results)
        out[name] = r
        print(f"[emu] {name}: {r.successes}/{r.n} reached the goal "
              f"({'finished before' if reused else f'{time.perf_counter() - t0:.0f} s'})", flush=True)
    return out


# ------------------------------------------------------------------------------ numbers


def holm_table(results: dict, reference: str = DEFAULT_MDP) -> list[dict]:
    """One row per controller (the `cloning.evaluate.report.summary_rows` fields) plus
    p_value: two-sided Fisher exact test against `reference` on the same episodes (its
    first n, a controller with fewer episodes ran on the first n terrains), and p_holm:
    Holm's correction over every controller compared (None for the reference itself)."""
    from cloning.evaluate.harness import SUCCESS
    from cloning.evaluate.stats import fisher_p, holm
    from cloning.evaluate.tables import summary_rows

    rows = summary_rows(results, baselines=[n for n in ("Always Forward", reference) if n in results])
    ref = np.asarray(results[reference].outcome) == SUCCESS
    tested = [r for r in rows if r["name"] != reference]
    for r in tested:
        k = int(ref[: r["n"]].sum())
        r["p_value"] = fisher_p(r["successes"], r["n"], k, r["n"])
        r["reference_successes"] = k
    for r, p in zip(tested, holm([r["p_value"] for r in tested])):
        r["p_holm"] = p
    for r in rows:
        r.setdefault("p_value", None)
        r.setdefault("p_holm", None)
    return rows


def _p(p) -> str:
    return "-" if p is None else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def compare_markdown(rows: list[dict], info: dict, timing: dict, header: str) -> str:
    lines = [header, "",
             "| controller | n | success | 95 % Wilson | vs Default MDP (same episodes) | Fisher p | Holm p | "
             "flipped | stuck | left corridor | budget | decision ms p50 (p90), one core | model | training s |",
             "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---|---|---:|"]
    for r in rows:
        i, t = info.get(r["name"], {}), timing.get(r["name"])
        ref = "-" if r["p_value"] is None else f"{r['reference_successes']}/{r['n']}"
        ms = "-" if t is None else f"{t['p50_ms']:.3g} ({t['p90_ms']:.3g})"
        size = i.get("size", "-") + (" (numpy-only package)" if i.get("exportable") else "")
        lines.append(f"| {r['name']} | {r['n']} | {r['successes']} ({100 * r['rate']:.1f} %) | "
                     f"{100 * r['ci_low']:.1f} - {100 * r['ci_high']:.1f} % | {ref} | {_p(r['p_value'])} | "
                     f"{_p(r['p_holm'])} | {r['flipped']} | {r['stuck']} | {r['left_corridor']} | {r['budget']} | "
                     f"{ms} | {size} | {i.get('train_s', '-')} |")
    return "\n".join(lines) + "\n"


def compare_chart(rows: list[dict], timing: dict, path: str) -> str:
    """PNG: success rate with 95 % Wilson intervals (left) and per-decision time on one
    core, log scale (right), one row per controller."""
    from cloning.evaluate.charts import pyplot, save_png

    plt = pyplot()
    n = len(rows)
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 0.42 * n + 1.6), sharey=True,
                               gridspec_kw={"width_ratios": [3, 2]})
    y = np.arange(n)[::-1]
    rate = np.array([100 * r["rate"] for r in rows])
    err = np.array([[100 * (r["rate"] - r["ci_low"]) for r in rows], [100 * (r["ci_high"] - r["rate"]) for r in rows]])
    err = np.maximum(err, 0.0)  # 10/10: the Wilson bound is 1 up to rounding
    colour = ["#95a5a6" if r["group"] == "baseline" else "#2e86c1" for r in rows]
    a.barh(y, rate, xerr=err, color=colour, edgecolor="black", linewidth=0.5, capsize=3)
    for yi, r in zip(y, rows):
        a.text(1, yi, f"{100 * r['rate']:.0f} % (n={r['n']})", va="center", fontsize=7, color="white")
    a.set_yticks(y, [r["name"] for r in rows], fontsize=7)
    a.set_xlim(0, 100)
    a.set_xlabel("success rate (%), 95 % Wilson interval")
    ms = np.array([timing.get(r["name"], {}).get("p50_ms", np.nan) for r in rows])
    b.barh(y, np.where(np.isfinite(ms), ms, 0), color=colour, edgecolor="black", linewidth=0.5)
    if np.any(ms > 0):
        b.set_xscale("log")
        b.set_xlabel("per-decision time, ms (median, one CPU core)")
    else:  # --timing-cycles 0: nothing was timed (a log axis of no values warns)
        b.set_xlabel("per-decision time: not measured (--timing-cycles 0)")
    for ax in (a, b):
        ax.grid(axis="x", alpha=0.3)
        ax.set_axisbelow(True)
    fig.suptitle("Every controller on the same held-out Irregular stepfield sequences", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)


# ------------------------------------------------------------------------------ command


def add_compare_arguments(p) -> None:
    """`emu compare` flags."""
    p.add_argument("--run", required=True, metavar="DIR",
                   help="a pipeline run folder (config.json, dataset.parquet, models/)")
    p.add_argument("--out", default="out/compare", metavar="DIR", help="output folder (resumable)")
    p.add_argument("--episodes", type=int, default=100, help="held-out episodes per controller (the run's eval seed)")
    p.add_argument("--learners", default=",".join(LEARNER_LABELS), metavar="NAME,...",
                   help=f"learners trained on the run's examples, of {', '.join(LEARNER_LABELS)}")
    p.add_argument("--extractors", default="planes_deviations", metavar="NAME,...",
                   help="feature sets the learners are trained on")
    p.add_argument("--stuck", choices=("both", "on", "off"), default="both",
                   help="the learners with the Robot Stuck rule on, off or both")
    p.add_argument("--no-clones", action="store_true", help="leave out the run's exported J48 packages")
    p.add_argument("--map-astar-episodes", type=int, default=0,
                   help="episodes of the A* controller on the robot's own map (the first held-out terrains)")
    p.add_argument("--map-unknown", choices=("flat", "pessimistic"), default="flat",
                   help="the map A*'s rule for unknown cells")
    p.add_argument("--map-astar-backend", choices=("native", "mjx"), default="native",
                   help="where the map A* runs its rollouts (mjx: on the GPU)")
    p.add_argument("--map-astar-weight", type=float, default=1.0,
                   help="heuristic weight w >= 1 of the map A*'s weighted A* searches (the oracle's: 1)")
    p.add_argument("--oracle-episodes", type=int, default=0, help="episodes of the A* oracle (true terrain)")
    p.add_argument("--timing-cycles", type=int, default=20,
                   help="decisions timed per controller on one core (3 for the planners; 0: no timing)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run_compare(args) -> int:
    """Run `emu compare` (module docstring)."""
    from cloning.core.features import EXTRACTORS
    from emu_mjx import build_terrain, make_backend, random_sequence_specs

    check_count(args.episodes, "--episodes")  # before the output folder exists
    for flag, value in (("--map-astar-episodes", args.map_astar_episodes), ("--oracle-episodes", args.oracle_episodes),
                        ("--timing-cycles", args.timing_cycles)):
        check_count(value, flag, minimum=0)
    extractors = tuple(e.strip() for e in args.extractors.split(",") if e.strip())
    if not extractors or any(e not in EXTRACTORS for e in extractors):
        raise ValueError(f"--extractors: expected names of {', '.join(EXTRACTORS)}, got {args.extractors!r}")
    cfg = CompareConfig(run_dir=os.path.abspath(args.run), out_dir=os.path.abspath(args.out), episodes=args.episodes,
                        learners=tuple(k.strip() for k in args.learners.split(",") if k.strip()),  # "": none
                        extractors=extractors,
                        stuck_variants={"both": (True, False), "on": (True,), "off": (False,)}[args.stuck],
                        clones=not args.no_clones, map_astar_episodes=args.map_astar_episodes,
                        map_unknown=args.map_unknown, map_astar_backend=args.map_astar_backend,
                        map_astar_weight=args.map_astar_weight,
                        oracle_episodes=args.oracle_episodes,
                        timing_cycles=args.timing_cycles)
    os.makedirs(cfg.out_dir, exist_ok=True)
    pcfg, table = read_run(cfg.run_dir, examples=bool(cfg.learners))
    terrains = [build_terrain(s) for s in random_sequence_specs(cfg.episodes, pcfg.eval_seed)]
    backend = make_backend("native", terrains)
    entries = controller_entries(cfg, pcfg, table, backend)
    timing = _timed(cfg, pcfg, entries, terrains) if cfg.timing_cycles else {}
    results = _episodes(cfg, pcfg, entries, backend, terrains, progress=not args.no_progress)
    rows = holm_table(results)
    info = {e.controller.name: e.info for e in entries}
    header = (f"# Every controller on the task\n\nRun {cfg.run_dir} (eval seed {pcfg.eval_seed}, step budget "
              f"{pcfg.step_budget}, native backend); {cfg.episodes} held-out episodes per controller unless n says "
              "fewer (the first n terrains). Fisher: two-sided exact test against Default MDP on the same episodes; "
              f"Holm: corrected over the {sum(r['p_value'] is not None for r in rows)} comparisons.")
    atomic_write(os.path.join(cfg.out_dir, "compare.md"), compare_markdown(rows, info, timing, header))
    atomic_write_json(os.path.join(cfg.out_dir, "compare.json"),
                      {"config": dataclasses.asdict(cfg), "rows": rows, "info": info, "timing": timing})
    compare_chart(rows, timing, os.path.join(cfg.out_dir, "compare.png"))
    print(f"[emu] open {os.path.join(cfg.out_dir, 'compare.md')}")
    return 0
