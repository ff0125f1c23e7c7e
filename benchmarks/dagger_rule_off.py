"""A pipeline run's DAgger iterations with and without the Robot Stuck rule, on its held-out
terrains (issue 21): the pipeline pairs only the shipped iteration; this pairs the ones named.

Each iteration's package (models/dagger-<extractor>-<i>, exported with the rule, as it ships)
and the same package with the rule off (pf = 1, the pipeline's `without_rule`) go through
the run's own evaluation stage (`cloning.app.evaluation.evaluate_controllers`: the run's terrains, seeds
and backend; finished controllers are read back from eval/evaluation, new ones kept there),
then the report's pairing (`stuck_rule_rows`: two-sided Fisher tests).

    .venv/bin/python benchmarks/dagger_rule_off.py --run out/dagger1 --iterations 1,2 [--workers 2]
    .venv/bin/python benchmarks/dagger_rule_off.py --run out/dagger1 --iterations 2 --pf 0.2,0.1
    .venv/bin/python benchmarks/dagger_rule_off.py --run out/dagger_pf --packages planes_deviations-stuck --eval-seed 23

With ``--packages NAME,...`` it pairs those package folders under the run's models/ instead of
DAgger iterations (e.g. the plain clones' ``<extractor>-stuck``, with the pf the pipeline
chose for them), each with itself at pf = 1.

With ``--eval-seed S`` the episodes run on a fresh held-out set instead of the run's own: as
many terrains, drawn from seed S (keys and sensor noise from S too), checked disjoint from the
run's training family (its first 2,000 ids: the instructor's, DAgger's and `emu stuck-pf`'s
validation terrains), selection and held-out terrains; kept in eval/evaluation-seed<S>. A
setting chosen after looking at the run's held-out episodes is confirmed there.

With ``--pf``, the rule's pf of each package is replaced (as `emu stuck-pf` sweeps it, to
take the pf chosen there on validation terrains to the held-out ones): each such run is
named "<tree> / pf <pf>" and paired with the same rule-off run.

Prints a table and one JSON line (prefix "JSON ").
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo's cloning/, not cloning.py here


def main(argv=None) -> int:
    from cloning.app.config import PipelineConfig
    from cloning.app.evaluation import evaluate_controllers, without_rule
    from cloning.app.run import prepare_run
    from cloning.core import features as F
    from cloning.evaluate.cloned import ClonedController
    from cloning.evaluate.episodes_jax import CompiledEpisodes
    from cloning.evaluate.harness import check_disjoint
    from cloning.evaluate.tables import RULE_OFF, stuck_rule_rows
    from emu_mjx import build_terrain, make_backend, random_sequence_specs
    from search.batch import terrain_specs
    from search.distributed import Scale

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, metavar="DIR", help="a pipeline run folder with DAgger iterations")
    ap.add_argument("--iterations", default="1", help="DAgger iterations, comma-separated")
    ap.add_argument("--packages", default="", metavar="NAME,...",
                    help="package folders under models/ to pair instead of DAgger iterations, comma-separated")
    ap.add_argument("--workers", type=int, default=0, help="local worker processes for the episodes (0: this one)")
    ap.add_argument("--pf", default="", help="penalty factors to drive the packages with instead of their own, "
                                             "comma-separated (default: the package's own)")
    ap.add_argument("--eval-seed", type=int, default=None,
                    help="run on a fresh held-out set of this seed (default: the run's own held-out terrains)")
    args = ap.parse_args(argv)
    try:
        iterations = [int(i) for i in args.iterations.split(",") if i.strip()]
        pfs = [float(v) for v in args.pf.split(",") if v.strip()]
        if not all(0.0 < v < 1.0 for v in pfs):
            raise ValueError(f"--pf: expected penalty factors 0 < pf < 1, got {args.pf!r}")
        with open(os.path.join(args.run, "config.json")) as f:
            cfg = PipelineConfig.from_dict(json.load(f)["pipeline"])
    except (ValueError, OSError, KeyError) as e:
        ap.error(f"--run/--iterations: {e}")
    if not iterations or min(iterations) < 1 or args.workers < 0:
        ap.error("--iterations: expected integers >= 1; --workers: expected >= 0")
    named = [n for n in args.packages.split(",") if n.strip()]
    packages = [(n, f"package {n}") for n in named] or [
        (f"dagger-{ex}-{i}", f"Autonomous / {F.EXTRACTORS[ex].label} / DAgger {i}")
        for ex in cfg.extractors for i in iterations]
    controllers, pairs = [], []  # pairs: (tree label, with-rule name, rule-off name)
    for folder, name in packages:
        pkg = os.path.join(args.run, "models", folder)
        if not os.path.isfile(os.path.join(pkg, "emu_controller", "model.json")):
            ap.error(f"no package {pkg!r} in the run (--packages / --iterations)")
        c = ClonedController(pkg, name)
        off = without_rule(c)
        controllers += [c, off]
        pairs.append((c.name, c.name, off.name))
        for pf in pfs:
            swept = ClonedController(pkg, f"{c.name} / pf {pf:g}", stuck_override=(("pf", pf),))
            controllers.append(swept)
            pairs.append((swept.name, swept.name, off.name))
    run = prepare_run(cfg, args.run, progress=False, scale=Scale(workers=args.workers) if args.workers else None)
    specs, seed, tag = run.eval_specs, cfg.eval_seed, "evaluation"
    if args.eval_seed is not None:
        specs, seed, tag = random_sequence_specs(cfg.eval_episodes, args.eval_seed), args.eval_seed, f"evaluation-seed{args.eval_seed}"
        for which, used in (("training family's", terrain_specs(2000, cfg.train_seed)), ("selection", run.select_specs),
                            ("held-out", run.eval_specs)):
            try:
                check_disjoint(used, specs)
            except ValueError as e:
                ap.error(f"--eval-seed {args.eval_seed}: its terrains overlap the run's {which} terrains ({e})")
    terrains = [build_terrain(s) for s in specs]
    backend = make_backend(cfg.backend, terrains)
    results = evaluate_controllers(run, tag, controllers, backend, terrains, seed, True, CompiledEpisodes(backend))
    rows = []
    for tree, on, off in pairs:
        rows += [{**r, "tree": tree} for r in stuck_rule_rows({tree: results[on], tree + RULE_OFF: results[off]})]
    print("| tree | success with / without | p | stuck with / without | p | changed (of decisions) | moved |")
    print("|---|---|---:|---|---:|---|---:|")
    for r in rows:
        print(f"| {r['tree']} | {r['success_with']} / {r['success_without']} | {r['p_success']:.2f} | "
              f"{r['stuck_with']} / {r['stuck_without']} | {r['p_stuck']:.3f} | {r['changed']} (of {r['decisions']}) | "
              f"{r['changed_and_moved']} |")
    print("JSON " + json.dumps({"benchmark": "dagger_rule_off", "run": os.path.abspath(args.run), "eval_seed": seed,
                                "terrains": len(specs), "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
