"""Choosing the Robot Stuck rule's settings on validation terrains.

The rule (paper II-E) takes argmax P(a|s) * pf ** n_a, n_a the tries of action a at the
robot's position. How fast it gives up on the tree's choice is set by pf; what counts as
"the same position" by the memory's radius and heading tolerance (`StuckParams`). The
paper's 0.8 was chosen for its robot, not for this harness's stuck window, and the paper
does not say how near a position must be to count as the same. `sweep_stuck_pf` drives a
pipeline run's exported Robot Stuck packages with every combination of the given pf,
radius and heading tolerance values on fresh terrains of the *training* seed family (ids
from ``first`` on: disjoint from the selection and held-out terrains, checked), so the
settings are chosen without looking at the held-out evaluation. pf = 1 is the rule off
(every penalty 1: the tree's own argmax).

    emu stuck-pf --run out/cpu400_500 --pf 1,0.8,0.5,0.3,0.2 --terrains 150
    emu stuck-pf --run out/cpu400_500 --pf 1,0.3 --radius 0.05,0.12,0.2 --heading-tol 10,25
"""

from __future__ import annotations

import dataclasses
import os
import time

from cloning.app import runlog
from emu_mjx.files import atomic_write_json

__all__ = ["StuckSweepConfig", "choose_setting", "drive_settings", "settings_grid", "stuck_packages", "stuck_pf_markdown",
           "sweep_stuck_pf", "validation_terrains"]


@dataclasses.dataclass(frozen=True)
class StuckSweepConfig:
    """What the sweep drives.

    Attributes:
      pfs: penalty factors to try, each in (0, 1] (1 = the rule off).
      radii, heading_tols: the memory's "same position" radius (m) and heading tolerance
        (deg) to try, each > 0; () keeps each package's own (`StuckParams`: 5 cm, 10 deg).
      terrains: validation terrains (one episode each per pf and tree).
      first: id of the first validation terrain in the training seed family (the run's
        instructor used ids 0 .. train_terrains - 1, DAgger the next ones).
      extractors: trees to sweep (None: every extractor of the run with a Robot Stuck package).
      package: the package folder under the run's models/ to drive, with ``{extractor}`` for
        the tree's extractor: "{extractor}-stuck" the plain clone, "dagger-{extractor}-2" its
        second DAgger iteration.
    """

    pfs: tuple[float, ...] = (1.0, 0.8, 0.5, 0.3, 0.2)
    radii: tuple[float, ...] = ()
    heading_tols: tuple[float, ...] = ()
    terrains: int = 150
    first: int = 1000
    extractors: tuple[str, ...] | None = None
    package: str = "{extractor}-stuck"

    def __post_init__(self):
        if not self.pfs or not all(isinstance(p, (int, float)) and 0.0 < float(p) <= 1.0 for p in self.pfs):
            raise ValueError(f"StuckSweepConfig.pfs: expected penalty factors 0 < pf <= 1, got {self.pfs!r}")
        for name in ("radii", "heading_tols"):
            values = getattr(self, name)
            if not all(isinstance(v, (int, float)) and float(v) > 0 for v in values):
                raise ValueError(f"StuckSweepConfig.{name}: expected values > 0, got {values!r}")
        if int(self.terrains) < 1:
            raise ValueError(f"StuckSweepConfig.terrains: expected >= 1, got {self.terrains}")
        if int(self.first) < 0:
            raise ValueError(f"StuckSweepConfig.first: expected >= 0, got {self.first}")
        if "{extractor}" not in self.package or os.sep in self.package.replace("{extractor}", ""):
            raise ValueError(f"StuckSweepConfig.package: expected a folder name under models/ containing "
                             f"'{{extractor}}', such as 'dagger-{{extractor}}-2', got {self.package!r}")


def validation_terrains(cfg, sc: StuckSweepConfig, run_dir: str | None = None):
    """The validation TerrainSpecs (training-family ids ``sc.first`` ..): refused where they
    overlap the ids the run's instructor, DAgger or its "more data" demonstrations used
    (the latter read from ``run_dir``'s instruct-more-<m> folders), and checked disjoint
    from its selection and evaluation terrains."""
    from cloning.evaluate.harness import check_disjoint
    from emu_mjx import random_sequence_specs
    from search.batch import terrain_specs

    used, who = cfg.train_terrains, f"the run's {cfg.train_terrains} training terrains"
    if cfg.dagger.iterations:
        used, who = used + cfg.dagger.iterations * cfg.dagger.terrains, "the run's training and DAgger terrains"
    more = [int(n.rsplit("-", 1)[1]) for n in (os.listdir(run_dir) if run_dir and os.path.isdir(run_dir) else ())
            if n.startswith("instruct-more-") and n.rsplit("-", 1)[1].isdigit()]
    if more and cfg.train_terrains + max(more) > used:
        used, who = cfg.train_terrains + max(more), "the run's training and more-data terrains"
    if sc.first < used:
        raise ValueError(f"first: validation terrains start at id {sc.first}, inside {who} (ids 0-{used - 1}); "
                         f"use first >= {used}")
    specs = terrain_specs(sc.first + sc.terrains, cfg.train_seed)[sc.first:]
    check_disjoint(specs, random_sequence_specs(cfg.eval_episodes, cfg.eval_seed))
    if cfg.select_episodes:
        check_disjoint(specs, random_sequence_specs(cfg.select_episodes, cfg.select_seed))
    return specs


def stuck_packages(run_dir: str, cfg, sc: StuckSweepConfig) -> dict[str, str]:
    """extractor -> its package folder (`StuckSweepConfig.package` under models/)."""
    out = {}
    for e in tuple(sc.extractors or cfg.extractors):
        pkg = os.path.join(run_dir, "models", sc.package.format(extractor=e))
        if not os.path.isfile(os.path.join(pkg, "emu_controller", "model.json")):
            raise FileNotFoundError(f"no package {pkg!r}; run the pipeline with the rule on (stuck_variants) "
                                    f"or DAgger first, or choose among the extractors {list(cfg.extractors)}")
        out[e] = pkg
    return out


SETTINGS = ("pf", "radius", "heading_tol_deg")  # a row's rule settings, in the order of ties (choose_setting)


def settings_grid(sc: StuckSweepConfig, own: dict) -> list[dict]:
    """Every combination of `sc`'s pf, radius and heading tolerance values (a package's
    ``own`` where `sc` gives none); pf = 1 (the rule off, where the memory's settings do
    nothing) once, with the package's own memory settings."""
    radii = sc.radii or (own["radius"],)
    headings = sc.heading_tols or (own["heading_tol_deg"],)
    grid = [{"pf": float(pf), "radius": float(r), "heading_tol_deg": float(h)}
            for pf in sc.pfs for r in radii for h in headings if float(pf) < 1.0]
    if any(float(pf) >= 1.0 for pf in sc.pfs):
        grid.insert(0, {"pf": 1.0, "radius": float(own["radius"]), "heading_tol_deg": float(own["heading_tol_deg"])})
    return grid


def _label(setting: dict) -> str:
    return f"pf {setting['pf']:g}, {100 * setting['radius']:g} cm, {setting['heading_tol_deg']:g} deg"


def sweep_stuck_pf(run_dir: str, cfg, sc: StuckSweepConfig = StuckSweepConfig(), progress: bool = True,
                   out: str | None = None, scale=None) -> dict:
    """Drive every Robot Stuck package of the pipeline run in ``run_dir`` (whose
    `PipelineConfig` is ``cfg``: `cloning.app.config.load_run_config`) with each rule
    setting of ``sc`` (`settings_grid`) on the validation terrains (native backend: on the
    workers of ``scale``, a `search.distributed.Scale`, when given; the same episodes as in
    one process); writes ``out``
    (default ``<run_dir>/stuck_pf.json``) and returns it:
    {"config", "rows": [{tree, pf, radius, heading_tol_deg, n, successes, outcomes,
    changed, decisions, seconds}], "chosen": `choose_setting` of the rows}; a row's tree is
    its extractor."""
    packages = stuck_packages(run_dir, cfg, sc)
    rows = drive_settings(packages, validation_terrains(cfg, sc, run_dir), cfg, sc, progress, scale)
    result = {"config": {**dataclasses.asdict(sc), "run_dir": os.path.abspath(run_dir), "train_seed": cfg.train_seed,
                      "backend": cfg.backend}, "packages": packages, "rows": rows, "chosen": choose_setting(rows)}
    atomic_write_json(out or os.path.join(run_dir, "stuck_pf.json"), result)
    return result


def drive_settings(packages: dict[str, str], specs, cfg, sc: StuckSweepConfig, progress: bool = True,
                   scale=None) -> list[dict]:
    """Rows {tree, pf, radius, heading_tol_deg, n, successes, outcomes, changed, decisions,
    seconds}: each Robot Stuck package of ``packages`` (tree name -> package folder) driven
    with every rule setting of ``sc`` (`settings_grid` of its own memory settings) for one
    episode on each validation terrain of ``specs`` (TerrainSpecs), with the episode
    settings, sensor and backend of the pipeline configuration ``cfg`` and its training
    seed. Every (tree, setting) runs in one `episodes_of` call (on MJX one batch of the
    JAX episode loop); "seconds" is that call's wall time over the number of rows."""
    from cloning.app.evaluation import episodes_of
    from cloning.evaluate.cloned import ClonedController, load_runtime, make_sensor
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from cloning.evaluate.harness import EpisodeConfig
    from cloning.evaluate.tables import rule_changes
    from emu_mjx import build_terrain, make_backend

    terrains = [build_terrain(s) for s in specs]
    backend = make_backend(cfg.backend, terrains)
    compiled = CompiledEpisodes(backend) if cfg.backend == "mjx" else None
    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=cfg.train_seed)
    sense = make_sensor(terrains, cell=cfg.dataset.sensor_cell, seed=cfg.train_seed)
    runs = []  # (tree, setting, controller): every setting of every tree, driven together
    for tree, pkg in packages.items():
        own = load_runtime(pkg).load_model_file(os.path.join(pkg, "emu_controller", "model.json"))["stuck"]
        runs += [(tree, setting, ClonedController(pkg, f"{tree} / Robot Stuck / {_label(setting)}",
                                                  stuck_override=tuple(setting.items())))
                 for setting in settings_grid(sc, own)]
    t0 = time.perf_counter()
    results = episodes_of([c for _, _, c in runs], backend, terrains, ec, sense, cfg, progress, compiled, scale)
    seconds = round((time.perf_counter() - t0) / max(len(runs), 1), 1)
    rows = []
    for (tree, setting, _c), r in zip(runs, results):
        ch = rule_changes(r)
        rows.append({"tree": tree, **setting, "n": r.n, "successes": r.successes,
                     "outcomes": r.breakdown(), "decisions": None if ch is None else ch[0],
                     "changed": None if ch is None else ch[1], "seconds": seconds})
        print(f"[emu] {tree}, {_label(setting)}: {runlog.rate(r.successes, r.n)} reached the goal; "
              f"{runlog.outcomes(r.breakdown())}", flush=True)
    return rows


def choose_setting(rows) -> dict[str, dict]:
    """Per tree, the rule settings ({pf, radius, heading_tol_deg}) of the most
    successes on the validation terrains; ties go to fewer stuck episodes, then to the
    larger pf (the nearer the paper's 0.8), then the smaller radius and heading tolerance
    (the gentler rule). Key "pooled": the one setting chosen so over every tree's episodes
    together (the pipeline has one rule setting for all trees), among the settings every
    tree ran."""
    def key(r):
        return r["successes"], -r["outcomes"].get("stuck", 0), r["pf"], -r["radius"], -r["heading_tol_deg"]

    def best(rs):
        return {k: max(rs, key=key)[k] for k in SETTINGS}

    def setting(r):
        return tuple(r[k] for k in SETTINGS)

    trees = sorted({r["tree"] for r in rows})
    chosen = {e: best([r for r in rows if r["tree"] == e]) for e in trees}
    common = set.intersection(*({setting(r) for r in rows if r["tree"] == e} for e in trees)) if rows else set()
    pooled = [{**dict(zip(SETTINGS, st)), "successes": sum(r["successes"] for r in rows if setting(r) == st),
               "outcomes": {"stuck": sum(r["outcomes"].get("stuck", 0) for r in rows if setting(r) == st)}}
              for st in sorted(common)]
    return {**chosen, "pooled": best(pooled)} if pooled else chosen


def stuck_pf_markdown(result: dict) -> list[str]:
    """The sweep as a markdown table (success and stuck with Wilson intervals, Fisher p of
    stuck against pf = 1, the rule off, where that row exists)."""
    from cloning.evaluate.stats import fisher_p, wilson_interval

    lines = ["| tree | pf | radius | heading tolerance | n | success | 95 % Wilson | stuck | p stuck vs rule off | "
             "left corridor | decisions changed |", "|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in result["rows"]:
        off = next((o for o in result["rows"] if o["tree"] == r["tree"] and o["pf"] == 1.0), None)
        lo, hi = wilson_interval(r["successes"], r["n"])
        k = r["outcomes"].get("stuck", 0)
        p = "-" if off is None or r["pf"] == 1.0 else f"{fisher_p(k, r['n'], off['outcomes'].get('stuck', 0), off['n']):.3f}"
        chosen = result["chosen"].get(r["tree"])
        mark = " (chosen)" if chosen is not None and all(chosen[s] == r[s] for s in SETTINGS) else ""
        lines.append(f"| {r['tree']} | {r['pf']:g}{mark} | {100 * r['radius']:g} cm | {r['heading_tol_deg']:g} deg | "
                     f"{r['n']} | {r['successes']} ({100 * r['successes'] / r['n']:.1f} %) | "
                     f"{100 * lo:.1f} - {100 * hi:.1f} % | {k} | {p} | "
                     f"{r['outcomes'].get('left_corridor', 0)} | {r['changed']} of {r['decisions']} |")
    return lines
