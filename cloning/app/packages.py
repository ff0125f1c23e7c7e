"""The run's controller packages after the held-out evaluation (the report stage):

- every package's model card (emu_controller/MODEL.md) is written again with the held-out
  success of the controllers that ran its model, with the Wilson interval and the report
  (`cloning.deploy.write_model_card`); folders of the same model file get the same card;
- one wheel per distinct model: folders of the same model share the wheel of the first,
  the evaluated folders first (`cloning.deploy.share_wheels`);
- one row per package folder for the report's package listing
  (`cloning.evaluate.tables.packages_markdown`).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from cloning.app import runlog

if TYPE_CHECKING:
    from cloning.app.run import Run

__all__ = ["ship_packages"]


def _rule(stuck: bool, pf: float, override) -> str:
    if dict(override).get("pf") == 1.0:
        return "off (pf 1 at run time)"
    return f"on, pf {pf:g}" if stuck else "off"


def _role(prov: dict, names: list[str]) -> str:
    """What a folder is: the held-out controllers that ran it, else its part in the run
    (from its provenance)."""
    if names:
        return "; ".join(names)
    if "dagger_iteration" in prov:
        return f"DAgger iteration {prov['dagger_iteration']} (selection terrains only)"
    if "fraction" in prov:
        return f"training-size candidate on {prov['fraction']:.0%} of the examples (selection terrains only)"
    return "not evaluated on the held-out terrains"


def ship_packages(run: Run, clones: list, results: dict, report_dir: str) -> list[dict]:
    """Model cards, shared wheels and the listing of every package folder under models/
    (module doc). ``clones``: the evaluated `training.Clone`s; ``results``: controller
    name -> held-out `EpisodeResults`; ``report_dir``: the report folder. Returns one row
    per folder (`describe_package` plus ``controller``, ``wheel`` relative to models/),
    the evaluated folders first, in the order of ``clones``."""
    from cloning.deploy import describe_package, share_wheels, write_model_card
    from cloning.evaluate.stats import wilson_interval

    cfg, models = run.cfg, run.models_dir
    folders = sorted(os.path.join(models, d) for d in os.listdir(models)
                     if os.path.isfile(os.path.join(models, d, "export.json")))
    described = {f: describe_package(f) for f in folders}
    ran: dict = {}  # folder -> [controller names]
    evaluation: dict = {}  # model sha256 -> card entries
    clone_folders = [os.path.join(models, os.path.basename(os.path.abspath(c.controller.package_dir))) for c in clones]
    for c, folder in zip(clones, clone_folders):
        ctl, res = c.controller, results.get(c.controller.name)
        if res is None or folder not in described:
            continue
        d = described[folder]
        lo, hi = wilson_interval(res.successes, res.n)
        ran.setdefault(folder, []).append(ctl.name)
        evaluation.setdefault(d["model_sha256"], []).append(
            {"controller": ctl.name, "rule": _rule(d["stuck"], d["pf"], ctl.stuck_override), "n": int(res.n),
             "successes": int(res.successes), "ci_low": lo, "ci_high": hi,
             "terrains": f"{res.n} of seed {cfg.eval_seed} ({cfg.backend} backend)",
             "report": os.path.join(os.path.abspath(report_dir), "summary.md")})
    for f in folders:
        write_model_card(f, evaluation.get(described[f]["model_sha256"]))
    order = [f for f in dict.fromkeys(clone_folders) if f in described]
    order += [f for f in folders if f not in order]
    wheels = share_wheels(order)
    runlog.log(run, f"    packages: {len(order)} folders in models/, {len(set(wheels.values()))} wheels (one per "
                    "distinct model), their model cards with the held-out success")
    return [{**(d := describe_package(f)), "controller": _role(d["provenance"], ran.get(f, [])),
             "wheel": os.path.relpath(wheels[os.path.abspath(f)], models)} for f in order]
