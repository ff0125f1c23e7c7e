"""Denoised DAgger labels: agreement of R searches and what their majority does to J48 (issue 38).

    .venv/bin/python benchmarks/denoised_labels.py out/dagger --iterations 1 --searches 3

On a finished DAgger run (``emu pipeline --dagger N``, one search per label), for one
extractor: every visited state of iterations 1..N is labelled again with R searches under
independent keys (`search.labels.repeat_searches`: repeat 0 is the run's own key, so it
must give the stored label; the script checks it), all in one `label_states` batch on the
native backend, and their majority taken (`search.labels.majority_of`: ties give no label).
Reports

* the agreement of the R searches: states where all agree, where a strict majority does,
  ties, and the mean share agreeing with the majority;
* J48's per-step accuracy (the pipeline's learner and settings), k folds of whole terrains
  (`benchmarks.feature_accuracy.score`, ``--repeats`` fold assignments), trained and scored
  on the single-search labels and on the majority labels of the same rows (the states both
  label; the rows' features are the run's own), on the DAgger rows alone and on the
  aggregate the run trains on (the demonstrations' footprint rows plus the DAgger rows).

Prints tables and a line "JSON {...}". Results: docs/results.md, "Denoised DAgger labels
(issue 38), small CPU size".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def relabel(cfg, its, searches: int, pool: int):
    """(the stored labels' actions (V,), `Labels` of repeat 0 (V,), majority `Labels` (V,), seconds)."""
    from cloning.app.dagger import dagger_specs
    from emu_mjx import build_terrain, make_backend
    from emu_mjx.sim import RestState
    from search.labels import label_keys, label_states, majority_of, repeat_searches

    dc = cfg.dagger
    tid = np.concatenate([it.terrain_id for it in its])
    keys = np.concatenate([label_keys(dc.seed * 1000 + i, it.terrain_id, it.cycle) for i, it in enumerate(its, 1)])
    qpos, qvel = np.concatenate([it.qpos for it in its]), np.concatenate([it.qvel for it in its])
    pose = np.concatenate([it.pose for it in its])
    specs = dagger_specs(cfg.train_terrains, cfg.train_seed, dc)
    used = np.unique(tid)
    backend = make_backend("native", [build_terrain(specs[int(t) - cfg.train_terrains]) for t in used])
    t0 = time.perf_counter()
    every = label_states(backend, *repeat_searches(searches, np.searchsorted(used, tid), RestState(qpos, qvel), pose,
                                                   keys), cfg.instructor_config().search, pool, progress=True)
    secs = time.perf_counter() - t0
    stored = np.concatenate([it.labels.action for it in its])
    return stored, every.take(np.arange(len(tid))), majority_of(every, searches), secs


def main(argv=None) -> int:
    import pyarrow as pa

    from benchmarks.feature_accuracy import score
    from cloning.app.config import load_run_config
    from cloning.app.dagger import load_iteration
    from cloning.learn.dataset import filter_footprint, read_dataset, with_actions
    from search.labels import agreement_counts

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", help="a finished pipeline run with DAgger iterations (one search per label)")
    ap.add_argument("--extractor", default="planes_deviations")
    ap.add_argument("--iterations", type=int, default=1, help="iterations whose states are relabelled: 1..N")
    ap.add_argument("--searches", type=int, default=3, help="R, searches per state (default: 3)")
    ap.add_argument("--pool", type=int, default=16, help="searches in flight at once (default: 16)")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5, help="fold assignments averaged (default: 5)")
    args = ap.parse_args(argv)
    folder = os.path.join(args.run_dir, "dagger", args.extractor)
    if not os.path.isdir(folder) or args.iterations < 1 or args.searches < 2:
        ap.error(f"expected a run with {folder!r}, --iterations >= 1 and --searches >= 2")
    cfg = load_run_config(args.run_dir)
    its = [load_iteration(os.path.join(folder, f"iter-{i:02d}.parquet")) for i in range(1, args.iterations + 1)]
    stored, single, major, secs = relabel(cfg, its, args.searches, args.pool)
    same = int(np.sum(single.action == stored))
    a = agreement_counts(major, args.searches)
    print(f"{len(stored)} states, {args.searches} searches each ({secs:.0f} s); repeat 0 gives the stored label "
          f"in {same} of {len(stored)}")
    print(f"all {args.searches} agree {a['unanimous']}, a strict majority {a['majority']}, ties {a['tie']}; "
          f"mean agreement {a['agreement']:.3f}; labelled: single {int(single.labelled.sum())}, "
          f"majority {int(major.labelled.sum())}")
    # the rows: one per state the run labelled, in order; kept where the majority labels it too
    dagger = pa.concat_tables([it.table for it in its])
    rows_of = np.flatnonzero(stored >= 0)
    keep = major.labelled[rows_of]
    dagger_single = dagger.filter(pa.array(keep))
    dagger_major = with_actions(dagger_single, major.action[rows_of][keep])
    changed = int(np.sum(major.action[rows_of][keep] != stored[rows_of][keep]))
    base = read_dataset(os.path.join(args.run_dir, "dataset.parquet"))
    if cfg.footprint is not None:
        base = filter_footprint(base, *cfg.footprint)
    meta = base.schema.metadata
    agg = lambda t: pa.concat_tables([base, t.replace_schema_metadata(meta)])
    rows = []
    for data, single_t, major_t in (("DAgger rows", dagger_single, dagger_major),
                                    ("demonstrations + DAgger rows", agg(dagger_single), agg(dagger_major))):
        terrains = len(np.unique(single_t.column("terrain_seed").to_numpy()))
        if terrains < args.folds:  # a fold would hold every terrain: nothing to train on
            print(f"{data}: {terrains} terrains, fewer than --folds {args.folds}: not scored")
            continue
        for labels, t in (("single search", single_t), (f"majority of {args.searches}", major_t)):
            r = score(t, args.extractor, args.folds, args.repeats)
            rows.append({"data": data, "labels": labels, **r})
    print(f"{dagger_single.num_rows} DAgger rows labelled by both (of {len(rows_of)} single-labelled); the majority "
          f"changes {changed} of their labels")
    print(f"| data | labels | rows | J48 accuracy, {args.folds} folds by terrain (range of {args.repeats}) | "
          "majority rate | above majority | other actions recalled | leaves |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['data']} | {r['labels']} | {r['examples']} | {r['cv_acc']:.3f} ({r['cv_acc_min']:.3f}-"
              f"{r['cv_acc_max']:.3f}) | {r['majority_rate']:.3f} | {r['above_majority']:+.3f} | "
              f"{r['other_recall']:.3f} of {r['other_actions']} | {r['leaves']} |")
    print("JSON " + json.dumps({"benchmark": "denoised_labels", "run_dir": args.run_dir, "extractor": args.extractor,
                                "searches": args.searches, "states": len(stored), "repeat0_same": same,
                                "agreement": a, "seconds": round(secs, 1), "changed": changed, "scores": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
