"""Training and export, shared by the pipeline's stages and DAgger: an instructor's
labelled examples (`Examples`, `TrainingSet`), one J48 fit of them (`Fit`: `fit_table`,
`fit_examples`, `fit_all` in worker processes), its export as a numpy-only controller
package (`export_clone` -> `Clone`) and its training set as ARFF for Weka (`training_arff`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cloning.app.config import PipelineConfig
    from cloning.app.run import Run

__all__ = ["Clone", "Examples", "Fit", "TrainingSet", "dataset_provenance", "export_clone", "fit_all",
           "fit_examples", "fit_table", "training_arff", "training_table"]


@dataclasses.dataclass(frozen=True)
class Examples:
    """Labelled examples as J48 trains on them.

    Attributes:
      table: `cloning.learn.dataset` table, one row per demonstration step.
      footprint: the sensing-footprint filter (m) for steps that have a footprint, or None.
      seed: seed of the random subset when a fraction of the examples is kept.
      dataset: the dataset file the table is (`dataset_provenance`: its name and sha256;
        every package trained on these examples records it, and its model card shows it).
    """

    table: object
    footprint: tuple[float, float] | None
    seed: int
    dataset: dict = dataclasses.field(default_factory=dict)  # `dataset_provenance` of the file `table` was read from


@dataclasses.dataclass(frozen=True)
class TrainingSet:
    """One instructor's examples and how controllers are cloned from them.

    Attributes:
      instructor: the paper's name for it ("Autonomous", "Human"); starts each controller's label.
      package_prefix: its packages are models/<prefix><extractor>-<stuck|nostuck>.
      examples: its labelled examples.
      fractions: extractor -> fraction of the examples each tree is trained on.
      provenance: extractor -> what each package records of its training (plus "examples").
      notes: entries it adds to the report's configuration.
      fits: extractor -> the `Fit` of its fraction where one was made already (the size
        selection's candidate); the others are fitted by train+export.
    """

    instructor: str
    package_prefix: str
    examples: Examples
    fractions: dict
    provenance: dict
    notes: dict
    fits: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)


@dataclasses.dataclass(frozen=True)
class Clone:
    """An exported cloned controller: the controller, its tree as text, the number of
    examples it was trained on and its number of leaves; what exported it (`export_clone`'s fit,
    extractor and provenance), so that it can be exported again with another pf."""

    controller: object  # cloning.evaluate.cloned.ClonedController
    rules: str
    examples: int
    leaves: int
    fit: object = dataclasses.field(default=None, compare=False, repr=False)  # Fit
    extractor: str | None = None
    provenance: dict | None = dataclasses.field(default=None, compare=False, repr=False)
    stuck: bool = False  # exported with the Robot Stuck rule on


def training_table(examples: Examples, fraction: float):
    """The rows J48 trains on: the sensing-footprint filter (autonomous steps; human steps
    have none), then a random `fraction` of them (seed `examples.seed`)."""
    table = examples.table
    if examples.footprint:
        from cloning.learn.dataset import filter_footprint

        table = filter_footprint(table, *examples.footprint, keep_unknown=True)
    if fraction < 1.0 and table.num_rows:
        rng = np.random.default_rng(examples.seed)
        n = table.num_rows
        table = table.take(np.sort(rng.choice(n, max(2, int(round(fraction * n))), replace=False)))
    return table


@dataclasses.dataclass(frozen=True)
class Fit:
    """One J48 fit: the model (Laplace leaves with ``cfg.laplace``), its rules as text (from
    the training counts: Weka prints the same tree with ``-A``), its training table (the
    rows it saw), their number and the tree's leaves."""

    model: object  # cloning.learn.learners.Model
    rules: str
    table: object
    examples: int
    leaves: int


def fit_table(table, extractor: str, laplace: bool, sample_weight=None, max_leaves: int | None = None) -> Fit:
    """J48 on the rows of `table` with `extractor`'s features (one fit; Laplace leaves
    derived from it); sample_weight: (n,) instance weights (None: 1 each); max_leaves: at
    most this many leaves, Weka's -M raised until the tree fits (`cloning.learn.tree_size`;
    None: the plain fit)."""
    from cloning.core.tree import num_leaves, to_text
    from cloning.learn.dataset import examples as rows
    from cloning.learn.learners import fit_learner, with_laplace
    from cloning.learn.tree_size import fit_within_leaves
    from emu_mjx.robot import ACTION_NAMES

    X, y, spec = rows(table, extractor)
    names = [f["name"] for f in spec["features"]]
    units = [f.get("unit", "") for f in spec["features"]]
    kw = {"feature_names": names, "units": units, "class_names": ACTION_NAMES, "sample_weight": sample_weight}
    plain = fit_learner("j48", X, y, **kw) if max_leaves is None else fit_within_leaves(X, y, max_leaves, **kw)[0]
    model = with_laplace(plain) if laplace else plain
    return Fit(model, to_text(plain.tree, names, units, None), table, len(y), int(num_leaves(plain.tree)))


def fit_examples(examples: Examples, extractor: str, fraction: float, laplace: bool) -> Fit:
    """J48 on `fraction` of `examples` with `extractor`'s features."""
    return fit_table(training_table(examples, fraction), extractor, laplace)


def fit_all(jobs: list[tuple]) -> list[Fit]:
    """`fit_examples` of each (examples, extractor, fraction, laplace) job: in worker processes
    when there are several jobs and cores (J48 is numpy on one core; a Block Patterns tree
    on 4,000 examples takes 15-20 s), else here. The fits are deterministic: the same
    trees either way. The workers are spawned, not forked (this process may hold JAX's
    threads)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    workers = min(len(jobs), os.cpu_count() or 1)
    if workers < 2:
        return [fit_examples(*job) for job in jobs]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(fit_examples, *zip(*jobs)))


def dataset_provenance(path: str, run_dir: str) -> dict:
    """What a package records of the dataset file ``path`` of the run folder ``run_dir``:
    {"dataset": its path relative to the run folder, "dataset_sha256": its sha256}."""
    from cloning.app.run import file_sha

    return {"dataset": os.path.relpath(path, run_dir), "dataset_sha256": file_sha(path)}


def export_clone(fit: Fit, extractor: str, stuck: bool, package: str, label: str, provenance: dict,
                 cfg: PipelineConfig, pf: float | None = None) -> Clone:
    """Export -> controller: `fit` exported to the folder `package` with the Robot Stuck
    rule (penalty factor `pf`, default ``cfg.stuck.pf``) on or off, as the controller called
    `label`."""
    from cloning.deploy.contract import terrain_count
    from cloning.deploy.export import export_controller
    from cloning.evaluate.cloned import ClonedController

    rule = cfg.stuck if pf is None else dataclasses.replace(cfg.stuck, pf=pf)
    export_controller(fit.model, package, extractor=extractor, stuck=rule, stuck_enabled=stuck, overwrite=True,
                      provenance={**provenance, "examples": fit.examples, "terrains": terrain_count(fit.table)})
    return Clone(ClonedController(package, label), fit.rules, fit.examples, fit.leaves, fit, extractor, provenance,
                 stuck)


def training_arff(run: Run, t: TrainingSet, extractor: str, table) -> str:
    """dataset.<prefix><extractor>.arff: `table`, the examples `t`'s trees with `extractor`
    were trained on (`Fit.table`; Weka's J48 on it builds the project's tree), with their
    provenance."""
    from cloning.learn.dataset import export_arff

    about = [f"emu {t.instructor.lower()}-instructor training set for J48 ({extractor}): {table.num_rows} examples",
             f"sensing footprint filter: {t.examples.footprint} m (None: all steps); fraction kept: "
             f"{t.fractions[extractor]:g} (seed {t.examples.seed})",
             f"provenance: {json.dumps(t.provenance[extractor], sort_keys=True, default=str)}",
             f"J48 options: -C 0.25 -M 2{' -A' if run.cfg.laplace else ''}"]
    return export_arff(os.path.join(run.out_dir, f"dataset.{t.package_prefix}{extractor}.arff"), table, extractor,
                       comments=about)

