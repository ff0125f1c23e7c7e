"""J48 within a leaf budget: a readable tree of at most N leaves (issue 38, the distilled tree).

`fit_within_leaves` fits J48 (`cloning.learn.learners.fit_learner`, "j48") with Weka's
minimum leaf size ``min_num_obj`` (-M, the total instance weight a split must leave in at
least two branches) raised until the tree has at most ``max_leaves`` leaves, the
confidence factor (-C) and every other option as given (the pipeline's defaults):

1. M = the given one (default 2, Weka's): the plain fit; if it fits the budget, it is the answer;
2. else M doubles (4, 8, ...) until a fit has <= max_leaves leaves (at M >= the examples'
   total weight a tree is one leaf, so this ends);
3. then M is bisected between the last doubling that failed and the one that fitted, for
   the smallest M found that fits: the largest tree of this search within the budget.

Only fits within the budget are ever returned; leaves are not strictly monotone in M, so
the bisection's M is the smallest it found, not necessarily the smallest there is. M
rather than C: M bounds the tree directly (every leaf holds >= M of the weight, except
where a split's other branches do), while C only scales the pruning's pessimism and cannot
go below its range's end. About log2(M) + 2 fits.
"""

from __future__ import annotations

import numpy as np

from cloning.core.tree import num_leaves
from cloning.learn.learners import fit_learner

__all__ = ["fit_within_leaves"]


def fit_within_leaves(X, y, max_leaves: int, *, sample_weight=None, min_num_obj: int = 2, **options):
    """J48 on X (n, d), y (n,) with at most `max_leaves` leaves (module docstring).

    options: the other `fit_learner` arguments (j48's options, feature and class names).
    Returns (the `Model`, M: the min_num_obj it was fitted with)."""
    if isinstance(max_leaves, bool) or not (isinstance(max_leaves, (int, np.integer)) and max_leaves >= 1):
        raise ValueError(f"max_leaves: expected an integer >= 1, got {max_leaves!r}")
    weight = float(np.sum(sample_weight)) if sample_weight is not None else float(len(y))

    def fit(m: int):
        model = fit_learner("j48", X, y, sample_weight=sample_weight, min_num_obj=int(m), **options)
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
    return best
