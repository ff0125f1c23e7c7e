"""Choosing the Robot Stuck rule's penalty factor pf on validation terrains.

The rule (paper II-E) takes argmax P(a|s) * pf ** n_a, n_a the failed tries of action a at
the robot's position. How fast it gives up on the tree's choice is set by pf alone; the
paper's 0.8 was chosen for its robot, not for this harness's stuck window. `sweep_stuck_pf`
drives a pipeline run's exported Robot Stuck packages with several pf values on fresh
terrains of the *training* seed family (ids from ``first`` on: disjoint from the
selection and held-out terrains, checked), so pf is chosen without looking at the
held-out evaluation. pf = 1 is the rule off (every penalty 1: the tree's own argmax).

    emu stuck-pf out/cpu400_500 --pf 1,0.8,0.5,0.3,0.2 --terrains 150
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

from cloning.app import runlog
from emu_mjx.files import atomic_write_json

__all__ = ["StuckSweepConfig", "sweep_stuck_pf", "choose_pf", "stuck_pf_markdown"]


@dataclasses.dataclass(frozen=True)
class StuckSweepConfig:
    """What the sweep drives.

    Attributes:
      pfs: penalty factors to try, each in (0, 1] (1 = the rule off).
      terrains: validation terrains (one episode each per pf and tree).
      first: id of the first validation terrain in the training seed family (the run's
        instructor used ids 0 .. train_terrains - 1, DAgger the next ones).
      extractors: trees to sweep (None: every extractor of the run with a Robot Stuck package).
    """

    pfs: tuple[float, ...] = (1.0, 0.8, 0.5, 0.3, 0.2)
    terrains: int = 150
    first: int = 1000
    extractors: tuple[str, ...] | None = None

    def __post_init__(self):
        if not self.pfs or not all(isinstance(p, (int, float)) and 0.0 < float(p) <= 1.0 for p in self.pfs):
            raise ValueError(f"StuckSweepConfig.pfs: expected penalty factors 0 < pf <= 1, got {self.pfs!r}")
        if int(self.terrains) < 1:
            raise ValueError(f"StuckSweepConfig.terrains: expected >= 1, got {self.terrains}")
        if int(self.first) < 0:
            raise ValueError(f"StuckSweepConfig.first: expected >= 0, got {self.first}")


def _validation_terrains(cfg, sc: StuckSweepConfig):
    """(validation specs, their ids) of the run's training family, checked disjoint from
    its selection and evaluation terrains."""
    from cloning.evaluate.harness import check_disjoint
    from emu_mjx import random_sequence_specs
    from search.batch import terrain_specs

    if sc.first < cfg.train_terrains:
        raise ValueError(f"first: validation terrains start at id {sc.first}, inside the run's "
                         f"{cfg.train_terrains} training terrains; use first >= {cfg.train_terrains}")
    specs = terrain_specs(sc.first + sc.terrains, cfg.train_seed)[sc.first:]
    check_disjoint(specs, random_sequence_specs(cfg.eval_episodes, cfg.eval_seed))
    if cfg.select_episodes:
        check_disjoint(specs, random_sequence_specs(cfg.select_episodes, cfg.select_seed))
    return specs


def _packages(run_dir: str, cfg, extractors) -> dict[str, str]:
    names = tuple(extractors or cfg.extractors)
    out = {}
    for e in names:
        pkg = os.path.join(run_dir, "models", f"{e}-stuck")
        if not os.path.isfile(os.path.join(pkg, "emu_controller", "model.json")):
            raise FileNotFoundError(f"extractors: no Robot Stuck package {pkg!r}; run the pipeline with the rule "
                                    f"on (stuck_variants) first, or choose among {list(cfg.extractors)}")
        out[e] = pkg
    return out


def sweep_stuck_pf(run_dir: str, sc: StuckSweepConfig = StuckSweepConfig(), progress: bool = True,
                   out: str | None = None) -> dict:
    """Drive every Robot Stuck package of the pipeline run in ``run_dir`` with each pf of
    ``sc`` on the validation terrains; writes ``out`` (default ``<run_dir>/stuck_pf.json``)
    and returns it:
    {"config", "rows": [{extractor, pf, n, successes, outcomes, changed, decisions, seconds}],
    "chosen": {extractor: pf}}."""
    from cloning.app.pipeline import PipelineConfig, _episodes
    from cloning.evaluate.cloned import ClonedController, make_sensor
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from cloning.evaluate.harness import EpisodeConfig
    from cloning.evaluate.report import rule_changes
    from emu_mjx import build_terrain, make_backend

    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = PipelineConfig.from_dict(json.load(f)["pipeline"])
    packages = _packages(run_dir, cfg, sc.extractors)
    terrains = [build_terrain(s) for s in _validation_terrains(cfg, sc)]
    backend = make_backend(cfg.backend, terrains)
    compiled = CompiledEpisodes(backend) if cfg.backend == "mjx" else None
    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=cfg.train_seed)
    sense = make_sensor(terrains, cell=cfg.sensor_cell, seed=cfg.train_seed)
    rows = []
    for extractor, pkg in packages.items():
        for pf in sc.pfs:
            t0 = time.perf_counter()
            c = ClonedController(pkg, f"{extractor} / Robot Stuck / pf {float(pf):g}", stuck_pf=float(pf))
            r = _episodes(c, backend, terrains, ec, sense, cfg, progress, compiled)
            ch = rule_changes(r)
            rows.append({"extractor": extractor, "pf": float(pf), "n": r.n, "successes": r.successes,
                         "outcomes": r.breakdown(), "decisions": None if ch is None else ch[0],
                         "changed": None if ch is None else ch[1], "seconds": round(time.perf_counter() - t0, 1)})
            print(f"[emu] {extractor}, pf {float(pf):g}: {runlog.rate(r.successes, r.n)} reached the goal; "
                  f"{runlog.outcomes(r.breakdown())}", flush=True)
    result = {"config": {**dataclasses.asdict(sc), "run_dir": os.path.abspath(run_dir), "train_seed": cfg.train_seed,
                      "backend": cfg.backend}, "rows": rows, "chosen": choose_pf(rows)}
    atomic_write_json(out or os.path.join(run_dir, "stuck_pf.json"), result)
    return result


def choose_pf(rows) -> dict[str, float]:
    """Per extractor, the pf of the most successes on the validation terrains; ties go to
    fewer stuck episodes, then to the larger pf (the nearer the paper's 0.8 and the
    gentler the rule). Key "pooled": the one pf chosen so over every tree's episodes
    together (the pipeline has one `PipelineConfig.stuck_pf`), among the pfs every tree ran."""
    def best(rs):
        return max(rs, key=lambda r: (r["successes"], -r["outcomes"].get("stuck", 0), r["pf"]))["pf"]

    extractors = sorted({r["extractor"] for r in rows})
    chosen = {e: best([r for r in rows if r["extractor"] == e]) for e in extractors}
    common = set.intersection(*({r["pf"] for r in rows if r["extractor"] == e} for e in extractors)) if rows else set()
    pooled = [{"pf": pf, "successes": sum(r["successes"] for r in rows if r["pf"] == pf),
               "outcomes": {"stuck": sum(r["outcomes"].get("stuck", 0) for r in rows if r["pf"] == pf)}}
              for pf in sorted(common)]
    return {**chosen, "pooled": best(pooled)} if pooled else chosen


def stuck_pf_markdown(result: dict) -> list[str]:
    """The sweep as a markdown table (success and stuck with Wilson intervals, Fisher p of
    stuck against pf = 1, the rule off, where that row exists)."""
    from cloning.evaluate.stats import fisher_p, wilson_interval

    lines = ["| tree | pf | n | success | 95 % Wilson | stuck | p stuck vs rule off | left corridor | "
             "decisions changed |", "|---|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in result["rows"]:
        off = next((o for o in result["rows"] if o["extractor"] == r["extractor"] and o["pf"] == 1.0), None)
        lo, hi = wilson_interval(r["successes"], r["n"])
        k = r["outcomes"].get("stuck", 0)
        p = "-" if off is None or r["pf"] == 1.0 else f"{fisher_p(k, r['n'], off['outcomes'].get('stuck', 0), off['n']):.3f}"
        mark = " (chosen)" if result["chosen"].get(r["extractor"]) == r["pf"] else ""
        lines.append(f"| {r['extractor']} | {r['pf']:g}{mark} | {r['n']} | {r['successes']} "
                     f"({100 * r['successes'] / r['n']:.1f} %) | {100 * lo:.1f} - {100 * hi:.1f} % | {k} | {p} | "
                     f"{r['outcomes'].get('left_corridor', 0)} | {r['changed']} of {r['decisions']} |")
    return lines
