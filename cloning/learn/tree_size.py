"""J48 within a leaf budget: a readable tree of at most N leaves (issue 38, the distilled tree).

`fit_within_leaves` fits J48 (`cloning.learn.learners.fit_learner`, "j48") with Weka's
minimum leaf size ``min_num_obj`` (-M, the total instance weight a split must leave in at
least two branches) raised until the tree has at most ``max_leaves`` leaves, the
confidence factor (-C) and every other option as given (the pipeline's defaults):

1. M = the given one (default 2, Weka's): the plain fit; if it fits the budget, it is the answer;
2. else M doubles (4, 8, ...) until a fit has <= max_leaves leaves (at M >= the examples'
   total weight a tree is one leaf, so this ends);
3. then M is bisected between the last doubling that failed and the one that fitted, for
   the smallest M found that fits, M*;
4. J48's pruning can make the leaves jump (at M* - 1 over the budget, at M* a handful or a
   single leaf), so at M* - 1 the smaller confidence factors of `CONFIDENCES` (more
   pruning) are tried too, and the largest tree within the budget of all these is returned
   (ties: the first, M* at the given C).

Only fits within the budget are ever returned; leaves are not strictly monotone in M, so
M* is the smallest M the bisection found, not necessarily the smallest there is. M first,
C second: M bounds the tree directly (every leaf holds >= M of the weight, except where a
split's other branches do), while C only scales the pruning's pessimism. About
log2(M) + 5 fits.
"""

from __future__ import annotations

import numpy as np

from cloning.core.tree import num_leaves
from cloning.learn.learners import fit_learner

__all__ = ["CONFIDENCES", "fit_within_leaves"]

CONFIDENCES = (0.1, 0.05, 0.01)  # J48 -C values tried at M* - 1 (step 4), those below the given one


def fit_within_leaves(X, y, max_leaves: int, *, sample_weight=None, min_num_obj: int = 2, **options):
    """J48 on X (n, d), y (n,) with at most `max_leaves` leaves (module docstring).

    options: the other `fit_learner` arguments (j48's options, feature and class names).
    Returns (the `Model`, M: the min_num_obj it was fitted with)."""
    if isinstance(max_leaves, bool) or not (isinstance(max_leaves, (int, np.integer)) and max_leaves >= 1):
        raise ValueError(f"max_leaves: expected an integer >= 1, got {max_leaves!r}")
    weight = float(np.sum(sample_weight)) if sample_weight is not None else float(len(y))

    def fit(m: int, **c):
        model = fit_learner("j48", X, y, sample_weight=sample_weight, min_num_obj=int(m), **{**options, **c})
        return model, int(num_leaves(model.tree)) <= max_leaves

    m = int(min_num_obj)
    model, ok = fit(m)
    if ok:
        return model, m
    lo = m  # the largest M known to fail
    while not ok:
        lo, m = m, min(2 * m, max(int(np.ceil(weight)) + 1, m + 1))
        model, ok = fit(m)
    best = (model, m)
    while best[1] - lo > 1:  # the smallest M that fits, between lo (fails) and best (fits)
        mid = (lo + best[1]) // 2
        cand, ok = fit(mid)
        if ok:
            best = (cand, mid)
        else:
            lo = mid
    leaves = int(num_leaves(best[0].tree))
    for c in (c for c in CONFIDENCES if c < options.get("confidence", 0.25)):  # step 4, at M* - 1 (failed at the given C)
        cand, ok = fit(best[1] - 1, confidence=c)
        if ok and int(num_leaves(cand.tree)) > leaves:
            best, leaves = (cand, best[1] - 1), int(num_leaves(cand.tree))
    return best
