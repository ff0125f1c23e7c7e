"""Controllers' episodes for the pipeline's stages: `episodes_of` runs a list of
controllers on terrains (on MJX every one with a JAX policy in one batch of the JAX
episode loop, the others through the Python harness); `evaluate_controllers` does so for
one stage of a run, reading back the episodes finished before (`controller_identity` is
what their fingerprint holds); `without_rule` drives a package with the Robot Stuck rule off.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from typing import TYPE_CHECKING

import numpy as np

from cloning.app import runlog
from cloning.app.run import file_sha, fingerprint, load_results, save_results
from emu_mjx.files import FileError

if TYPE_CHECKING:
    from cloning.app.config import PipelineConfig
    from cloning.app.run import Run

__all__ = ["controller_identity", "episodes_of", "evaluate_controllers", "without_rule"]


def controller_identity(c) -> dict:
    from cloning.evaluate.cloned import ClonedController

    if isinstance(c, ClonedController):
        ident = {"cloned": file_sha(c._model_file()), "name": c.name}
        return ident if not c.stuck_override else {**ident, "stuck_override": dict(c.stuck_override)}
    params = None
    if dataclasses.is_dataclass(c):  # its settings: the fields that define it (a simulator it holds does not)
        params = {f.name: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
                  for f in dataclasses.fields(c) if f.compare for v in [getattr(c, f.name)]}
    return {"controller": type(c).__name__, "name": c.name, "params": params}



def episodes_of(controllers, backend, terrains, ec, sense, cfg: PipelineConfig, progress: bool, compiled,
                scale=None) -> list:
    """Each controller's episodes on `terrains` (`EpisodeResults`, in the controllers'
    order). On MJX every controller with a JAX policy (`episodes_jax.policy_for`: the cloned
    trees, Always Forward, Default MDP) runs inside the JAX episode loop, all of them in
    one batch (`run_policies_jax`: the trees share one compiled program, their programs
    from `compiled`, the `CompiledEpisodes` of `backend`); the others (the A* oracle) and
    every controller on the native backend run through the Python harness with the
    exported package's runtime, on the workers of `scale` where given
    (`cloning.evaluate.sharded`: the same results; not the oracle, which plans in this
    process's backend)."""
    from cloning.evaluate.episodes_jax import policy_for, run_policies_jax
    from cloning.evaluate.harness import run_episodes

    controllers = list(controllers)
    policies = [policy_for(c) if cfg.backend == "mjx" else None for c in controllers]
    jax_at = [i for i, p in enumerate(policies) if p is not None]
    out = [None] * len(controllers)
    if jax_at:
        results = run_policies_jax([policies[i] for i in jax_at], backend, terrains, ec, sensor_cell=cfg.dataset.sensor_cell,
                                   compiled=compiled)
        for i, r in zip(jax_at, results):
            out[i] = r
    for i, c in enumerate(controllers):
        if out[i] is not None:
            continue
        if scale is not None and cfg.backend == "native" and not hasattr(c, "backend"):
            from cloning.evaluate.sharded import run_episodes_sharded

            out[i] = run_episodes_sharded(c, terrains, ec, scale=scale, backend=cfg.backend,
                                          sensor_cell=cfg.dataset.sensor_cell, sensor_seed=ec.seed, progress=progress)
        else:
            out[i] = run_episodes(c, backend, np.arange(len(terrains)), ec, sense=sense, progress=progress)
    return out


def evaluate_controllers(run: Run, tag: str, controllers, backend, terrains, seed: int, progress: bool, compiled) -> dict:
    """Stage evaluate, per controller: name -> `EpisodeResults` on `terrains` (one episode
    each, noise and episode seed `seed`). A controller whose episodes were finished before
    (same identity, episode settings, terrains, backend and sensor cell) is read back from
    ``eval/<tag>/`` instead of run again; the others run together (`episodes_of`: on MJX in
    one batch of the JAX episode loop). compiled: the `episodes_jax.CompiledEpisodes` of
    `backend`, shared by every evaluation on it."""
    from cloning.evaluate.cloned import make_sensor
    from cloning.evaluate.harness import EpisodeConfig

    cfg = run.cfg
    sense = make_sensor(terrains, cell=cfg.dataset.sensor_cell, seed=seed)
    ec = EpisodeConfig(step_budget=cfg.step_budget, seed=seed)
    out, todo = {}, []
    for c in controllers:
        inputs = {"controller": controller_identity(c), "episodes": dataclasses.asdict(ec),
                  "terrains": [t.spec.to_json() for t in terrains], "backend": cfg.backend,
                  "sensor_cell": cfg.dataset.sensor_cell}
        key, fp = f"episodes/{tag}/{c.name}", fingerprint(inputs)
        path = os.path.join(run.out_dir, "eval", tag, fingerprint(c.name)[:16] + ".npz")
        if run.stages.finished(key, fp, path):
            try:
                out[c.name] = load_results(path)
                continue
            except FileError as e:  # its bytes match the record, yet it does not read: redone all the same
                print(f"[emu] {e}; redoing its episodes", file=sys.stderr, flush=True)
        todo.append((c, key, fp, path))
    t0 = time.perf_counter()
    for (c, key, fp, path), r in zip(todo, episodes_of([t[0] for t in todo], backend, terrains, ec, sense,
                                                                 cfg, progress, compiled, run.scale)):
        save_results(path, r)
        run.stages.mark(key, fp, path)
        out[c.name] = r
    took = runlog.seconds(time.perf_counter() - t0) + (f" for the {len(todo)} controllers together" if len(todo) > 1 else "")
    ran = {t[0].name for t in todo}
    for c in controllers:
        r = out[c.name]
        runlog.log(run, f"  {c.name}: {runlog.rate(r.successes, r.n)} reached the goal; {runlog.outcomes(r.breakdown())} "
             f"({took if c.name in ran else 'finished before'})")
    return out



def without_rule(c):
    """A `ClonedController` whose package ships with the Robot Stuck rule (a DAgger
    iteration's), driven with the rule off as "<its name> / no Robot Stuck": pf = 1 makes
    every penalty 1, so the runtime takes the tree's first-maximum argmax, as a package
    exported without the rule does (the report's pairing, `report.stuck_rule_rows`)."""
    from cloning.evaluate.cloned import ClonedController
    from cloning.evaluate.tables import RULE_OFF

    return ClonedController(c.package_dir, c.name + RULE_OFF, stuck_override=(("pf", 1.0),))

