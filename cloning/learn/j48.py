"""Weka J48 (C4.5 release 8) for numeric attributes and a nominal class, in numpy.

A port of the decision logic of Weka 3.8.7's ``weka.classifiers.trees.J48`` with its
default options (``-C 0.25 -M 2``: pruned, subtree raising on, collapse on, MDL
correction on, split point set to an actual data value, Laplace off), restricted to
numeric attributes:

- ``C45ModelSelection``: a node becomes a leaf if its weight is < 2 * minNumObj or it is
  pure; every attribute proposes its best binary split; only splits whose info gain is
  >= (average info gain of the valid splits - 1e-3) compete, on gain ratio.
- ``C45Split.handleNumericAttribute``: sort on the attribute (unknowns last); candidate
  cuts between values that differ by more than 1e-5; each side needs
  ``minSplit = clip(0.1 * knownWeight / numClasses, minNumObj, 25)``; info gain is
  scaled by the known fraction; best cut = first one that beats the running best by
  more than 1e-6 (Weka's ``Utils.gr``); MDL: gain -= log2(#valid cuts) / nodeWeight;
  split point = midpoint, then the largest value of the WHOLE training set <= midpoint.
- unknown values: an instance with an unknown split value goes down both branches with
  weight * (branch weight / node weight); at prediction the class distribution is the
  weighted sum over branches.
- ``C45PruneableClassifierTree``: ``collapse`` then error-based pruning with
  ``Stats.addErrs`` (CF = 0.25 as a Java float) and subtree raising (the largest branch
  is re-grown on all the node's data and re-pruned).
- ``-A`` (``useLaplace``, :attr:`J48Config.laplace`): only ``distributionForInstance``
  changes (``ClassifierTree.getProbsLaplace``); the leaves of the returned tree then hold
  Laplace pseudo-counts instead of class weights (see :func:`laplace_leaves`).

Tolerances (``Utils.SMALL = 1e-6``) and tie-breaking follow the Java code, so the trees
agree with Weka's except for floating-point ties (summation order differs).
"""

from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist
from typing import Sequence

import numpy as np

from cloning.core.tree import Tree

__all__ = ["J48Config", "fit_j48", "laplace_leaves", "weka_add_errs"]

SMALL = 1e-6
_LOG2 = math.log(2.0)


@dataclasses.dataclass(frozen=True)
class J48Config:
    """Weka J48 options (defaults = Weka's ``-C 0.25 -M 2``).

    ``laplace`` (Weka ``-A``, ``useLaplace``) smooths the leaf class distributions that
    ``distributionForInstance`` gives: n_a = training weight of class a at the leaf,
    n = its total, K = number of classes (absent ones included). It does not change
    the tree's structure (growing and pruning never read it).
    """

    confidence: float = 0.25  # -C
    min_num_obj: int = 2  # -M
    prune: bool = True  # not -U
    subtree_raising: bool = True  # not -S
    collapse: bool = True  # not -O
    use_mdl_correction: bool = True  # not -J
    split_point_actual_value: bool = True  # not -doNotMakeSplitPointActualValue
    laplace: bool = False  # -A (useLaplace): leaf P(a|s) = (n_a + 1) / (n + K)

    def __post_init__(self) -> None:
        if not (0.0 < self.confidence < 1.0):
            raise ValueError(f"J48Config.confidence: expected 0 < C < 1, got {self.confidence}")
        if self.confidence > 0.5 and self.prune:
            raise ValueError(f"J48Config.confidence: Weka ignores pruning for C > 0.5, got {self.confidence}")
        if self.min_num_obj < 1:
            raise ValueError(f"J48Config.min_num_obj: expected >= 1, got {self.min_num_obj}")


# ------------------------------------------------------------------ Weka helpers


def _gr(a: float, b: float) -> bool:
    return a - b > SMALL


def _sm(a: float, b: float) -> bool:
    return b - a > SMALL


def _eq(a: float, b: float) -> bool:
    return (a - b < SMALL) and (b - a < SMALL)


def _sm_or_eq(a: float, b: float) -> bool:
    return a - b < SMALL


def _lnf(x):
    """EntropyBasedSplitCrit.lnFunc: x ln x, 0 below 1e-6 (vectorised)."""
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros_like(x)
    np.log(x, out=out, where=x >= 1e-6)
    out *= x
    return out


def _lnf1(x: float) -> float:
    return 0.0 if x < 1e-6 else x * math.log(x)


def _max_class(counts: np.ndarray) -> int:
    """Distribution.maxClass: first class beating the running max by > 1e-6 (from 0)."""
    best, idx = 0.0, 0
    for k, c in enumerate(counts.tolist()):
        if c - best > SMALL:
            best, idx = c, k
    return idx


def _num_incorrect(counts: np.ndarray) -> float:
    return float(counts.sum()) - float(counts[_max_class(counts)])


def weka_add_errs(N: float, e: float, cf: float) -> float:
    """Stats.addErrs: extra errors of the upper confidence limit (normal approximation)."""
    cf = float(np.float32(cf))  # Weka keeps CF as a Java float
    if cf > 0.5:
        return 0.0
    if e < 1:
        base = N * (1 - math.pow(cf, 1 / N))
        if e == 0:
            return base
        return base + e * (weka_add_errs(N, 1, cf) - base)
    if e + 0.5 >= N:
        return max(N - e, 0.0)
    z = NormalDist().inv_cdf(1 - cf)
    f = (e + 0.5) / N
    r = (f + (z * z) / (2 * N) + z * math.sqrt((f / N) - (f * f / N) + (z * z / (4 * N * N)))) / (1 + (z * z) / N)
    return (r * N) - e


# ------------------------------------------------------------------ tree nodes


class _Node:
    __slots__ = ("idx", "w", "leaf", "att", "thr", "dist", "sons", "empty")

    def __init__(self):
        self.idx = None  # m_train: row indices
        self.w = None  # m_train: instance weights
        self.leaf = True
        self.att = -1
        self.thr = np.nan
        self.dist = None  # (n_bags, K): split distribution, or (1, K) at a leaf
        self.sons = None
        self.empty = False


class _Learner:
    def __init__(self, X: np.ndarray, y: np.ndarray, K: int, cfg: J48Config, vectorised: bool = True):
        self.vectorised = vectorised
        self.X = X
        self.y = y
        self.K = K
        self.cfg = cfg
        self.d = X.shape[1]
        # all training values per attribute, sorted (for setSplitPoint on m_allData)
        self.all_sorted = [np.sort(col[~np.isnan(col)]) for col in X.T]

    # ---------------------------------------------------------- distributions
    def class_dist(self, idx, w) -> np.ndarray:
        return np.bincount(self.y[idx], weights=w, minlength=self.K).astype(np.float64)

    def split_dist(self, att, thr, idx, w):
        """Distribution(data, split) as after resetDistribution / addInstWithUnknown."""
        x = self.X[idx, att]
        miss = np.isnan(x)
        left = ~miss & (x <= thr)
        right = ~miss & ~left
        dist = np.zeros((2, self.K))
        dist[0] = np.bincount(self.y[idx[left]], weights=w[left], minlength=self.K)
        dist[1] = np.bincount(self.y[idx[right]], weights=w[right], minlength=self.K)
        tot = dist.sum()
        if _eq(tot, 0):
            probs = np.array([0.5, 0.5])
        else:
            probs = dist.sum(axis=1) / tot
        if miss.any():
            um = np.bincount(self.y[idx[miss]], weights=w[miss], minlength=self.K)
            dist = dist + probs[:, None] * um[None, :]
        return dist

    def split_data(self, att, thr, dist, idx, w):
        """ClassifierSplitModel.split: unknowns go to every branch with weight > 1e-6."""
        x = self.X[idx, att]
        miss = np.isnan(x)
        tot = dist.sum()
        fr = dist.sum(axis=1) / tot if tot != 0 else np.array([np.nan, np.nan])
        out = []
        for b in range(2):
            known = ~miss & ((x <= thr) if b == 0 else (x > thr))
            if miss.any() and _gr(fr[b], 0):
                sel = known | miss
                ww = np.where(miss, w * fr[b], w)[sel]
                out.append((idx[sel], ww))
            else:
                out.append((idx[known], w[known]))
        return out

    # ---------------------------------------------------------- model selection
    def numeric_split(self, att, idx, w, ycls, sum_w):
        """C45Split.handleNumericAttribute; returns (infoGain, gainRatio, thr, dist) or None."""
        K = self.K
        x = self.X[idx, att]
        known = ~np.isnan(x)
        n_known = int(known.sum())
        xk = x[known]
        order = np.argsort(xk, kind="stable")
        xs = xk[order]
        ys = ycls[known][order]
        ws = w[known][order]
        onehot = np.zeros((n_known, K))
        onehot[np.arange(n_known), ys] = ws
        cum = np.cumsum(onehot, axis=0)  # cum[p-1] = class weights of the first p
        kdist = cum[-1] if n_known else np.zeros(K)
        ktot = float(ws.sum())
        min_split = 0.1 * ktot / K
        if _sm_or_eq(min_split, self.cfg.min_num_obj):
            min_split = self.cfg.min_num_obj
        elif _gr(min_split, 25):
            min_split = 25
        if _sm(n_known, 2 * min_split):
            return None
        old_ent = (_lnf1(ktot) - float(_lnf(kdist).sum())) / _LOG2
        # candidate cut before position p (p = 1..n_known-1): xs[p-1] + 1e-5 < xs[p]
        p = np.flatnonzero(xs[:-1] + 1e-5 < xs[1:]) + 1
        if p.size == 0:
            return None
        left = cum[p - 1]
        lw = np.cumsum(ws)[p - 1]
        rw = ktot - lw
        right = kdist[None, :] - left
        valid = (min_split - lw < SMALL) & (min_split - rw < SMALL)
        m_index = int(valid.sum())
        if m_index == 0:
            return None
        p = p[valid]
        left, right, lw, rw = left[valid], right[valid], lw[valid], rw[valid]
        new_ent = -((_lnf(left).sum(axis=1) - _lnf(lw) + _lnf(right).sum(axis=1) - _lnf(rw)) / _LOG2)
        unknown_rate = (sum_w - ktot) / sum_w
        num = (1 - unknown_rate) * (old_ent - new_ent)
        gains = np.where(np.abs(num) < SMALL, 0.0, num / ktot)
        # sequential "first that beats the running best by > 1e-6", starting from 0;
        # only strict prefix maxima can ever be chosen.
        prev_max = np.maximum.accumulate(np.concatenate([[0.0], gains[:-1]]))
        recs = np.flatnonzero(gains > prev_max)
        best, bi = 0.0, -1
        for i in recs.tolist():
            g = gains[i]
            if g - best > SMALL:
                best, bi = g, i
        info_gain = best
        if self.cfg.use_mdl_correction:
            info_gain = info_gain - math.log2(m_index) / sum_w
        if _sm_or_eq(info_gain, 0) or bi < 0:
            return None
        s = int(p[bi]) - 1  # splitIndex: last sorted position on the left
        thr = (xs[s + 1] + xs[s]) / 2
        if thr == xs[s + 1]:
            thr = xs[s]
        dist = np.stack([cum[s], kdist - cum[s]])
        # GainRatioSplitCrit.splitCritValue(dist, sum_w, info_gain)
        bags_tot = float(dist.sum())
        if _gr(bags_tot, 0):
            split_ent = (-_lnf1(float(dist[0].sum())) - _lnf1(float(dist[1].sum()))
                         - _lnf1(sum_w - bags_tot) + _lnf1(sum_w)) / _LOG2
        else:
            split_ent = 0.0
        if _eq(split_ent, 0):
            gain_ratio = 0.0
        else:
            gain_ratio = info_gain / (split_ent / sum_w)
        return info_gain, gain_ratio, float(thr), dist

    def numeric_splits_all(self, idx, w, ycls, sum_w):
        """:meth:`numeric_split` for every attribute at once (same arithmetic, vectorised)."""
        K, d, cfg = self.K, self.d, self.cfg
        Xn = self.X[idx]  # (m, d)
        m = Xn.shape[0]
        if m < 2:
            return [None] * d
        order = np.argsort(Xn, axis=0, kind="stable")  # NaN (unknown) sorts last
        xs = np.take_along_axis(Xn, order, axis=0)
        ys = ycls[order]
        ws = w[order]
        n_known = (~np.isnan(Xn)).sum(axis=0)  # (d,)
        known_sorted = np.arange(m)[:, None] < n_known[None, :]
        ws_k = np.where(known_sorted, ws, 0.0)
        oh = np.zeros((m, d, K))
        oh[np.arange(m)[:, None], np.arange(d)[None, :], ys] = ws_k
        cum = np.cumsum(oh, axis=0)  # (m, d, K)
        cumw = np.cumsum(ws_k, axis=0)  # (m, d)
        kdist = cum[-1]  # (d, K)
        ktot = ws_k.sum(axis=0)  # (d,)
        min_split = 0.1 * ktot / K
        min_split = np.where(min_split - cfg.min_num_obj < SMALL, float(cfg.min_num_obj),
                             np.where(min_split - 25 > SMALL, 25.0, min_split))
        att_ok = ~(2 * min_split - n_known > SMALL)
        old_ent = (_lnf(ktot) - _lnf(kdist).sum(axis=1)) / _LOG2  # (d,)
        # cut before sorted position p = 1..m-1 (row p-1 of the arrays below)
        with np.errstate(invalid="ignore"):
            cand = xs[:-1] + 1e-5 < xs[1:]  # False where either side is unknown
        left = cum[:-1]  # (m-1, d, K)
        lw = cumw[:-1]
        rw = ktot[None, :] - lw
        valid = cand & (min_split[None, :] - lw < SMALL) & (min_split[None, :] - rw < SMALL) & att_ok[None, :]
        m_index = valid.sum(axis=0)
        vr, va = np.nonzero(valid)  # entropies only at admissible cuts
        vleft = left[vr, va]  # (nv, K)
        vright = kdist[va] - vleft
        vlw, vrw = lw[vr, va], rw[vr, va]
        new_ent = -((_lnf(vleft).sum(axis=1) - _lnf(vlw) + _lnf(vright).sum(axis=1) - _lnf(vrw)) / _LOG2)
        unknown_rate = (sum_w - ktot) / sum_w
        num = (1 - unknown_rate)[va] * (old_ent[va] - new_ent)
        safe_ktot = np.where(ktot > 0, ktot, 1.0)
        gains = np.full(valid.shape, -np.inf)
        gains[vr, va] = np.where(np.abs(num) < SMALL, 0.0, num / safe_ktot[va])
        out = [None] * d
        best_val = gains.max(axis=0)
        first_max = gains.argmax(axis=0)
        for a in np.flatnonzero(att_ok & (m_index > 0)).tolist():
            g = gains[:, a]
            M = best_val[a]
            # Weka keeps the first cut beating the running best (from 0) by > 1e-6; that is
            # the first maximum unless an earlier value lies within 1e-6 of the maximum.
            if M - 0.0 <= SMALL:
                continue
            bi = int(first_max[a])
            if bi > 0 and g[:bi].max() >= M - SMALL:
                best, bi = 0.0, -1
                prev = np.maximum.accumulate(np.concatenate([[-np.inf], g[:-1]]))
                for i in np.flatnonzero(g > prev).tolist():
                    if g[i] - best > SMALL:
                        best, bi = g[i], i
                M = best
            info_gain = M
            if cfg.use_mdl_correction:
                info_gain = info_gain - math.log2(int(m_index[a])) / sum_w
            if _sm_or_eq(info_gain, 0):
                continue
            s = bi  # row bi = cut before position bi+1: last left position is bi
            thr = (xs[s + 1, a] + xs[s, a]) / 2
            if thr == xs[s + 1, a]:
                thr = xs[s, a]
            dist = np.stack([cum[s, a], kdist[a] - cum[s, a]])
            bags_tot = float(ktot[a])
            if _gr(bags_tot, 0):
                split_ent = (-_lnf1(float(dist[0].sum())) - _lnf1(float(dist[1].sum()))
                             - _lnf1(sum_w - bags_tot) + _lnf1(sum_w)) / _LOG2
            else:
                split_ent = 0.0
            gain_ratio = 0.0 if _eq(split_ent, 0) else info_gain / (split_ent / sum_w)
            out[a] = (info_gain, gain_ratio, float(thr), dist)
        return out

    def select_model(self, idx, w):
        ycls = self.y[idx]
        cd = np.bincount(ycls, weights=w, minlength=self.K).astype(np.float64)
        total = float(cd.sum())
        if _sm(total, 2 * self.cfg.min_num_obj) or _eq(total, float(cd[_max_class(cd)])):
            return None, cd
        sum_w = float(w.sum())
        if self.vectorised:
            models = self.numeric_splits_all(idx, w, ycls, sum_w)
        else:
            models = [self.numeric_split(a, idx, w, ycls, sum_w) for a in range(self.d)]
        valid = [m for m in models if m is not None]
        if not valid:
            return None, cd
        avg = sum(m[0] for m in valid) / len(valid)
        best, min_result = None, 0.0
        for a, m in enumerate(models):
            if m is None:
                continue
            if m[0] >= avg - 1e-3 and _gr(m[1], min_result):
                best, min_result = a, m[1]
        if best is None or _eq(min_result, 0):
            return None, cd
        _, _, thr, dist = models[best]
        # addInstWithUnknown
        x = self.X[idx, best]
        miss = np.isnan(x)
        if miss.any():
            tot = dist.sum()
            probs = np.array([0.5, 0.5]) if _eq(tot, 0) else dist.sum(axis=1) / tot
            um = np.bincount(ycls[miss], weights=w[miss], minlength=self.K)
            dist = dist + probs[:, None] * um[None, :]
        if self.cfg.split_point_actual_value:
            vals = self.all_sorted[best]
            j = int(np.searchsorted(vals, thr, side="right")) - 1
            thr = float(vals[j]) if j >= 0 else -np.finfo(np.float64).max
            if thr == 0.0:  # Weka keeps the first of equal values in data order: -0.0 or 0.0
                col = self.X[:, best]
                thr = float(col[np.flatnonzero(col == 0.0)[0]])
        return (best, thr, dist), cd

    # ---------------------------------------------------------- growing
    def build(self, idx, w) -> _Node:
        node = _Node()
        node.idx, node.w = idx, w
        model, cd = self.select_model(idx, w)
        if model is None:
            node.leaf = True
            node.dist = cd[None, :]
            node.empty = _eq(float(w.sum()), 0)
            return node
        node.leaf = False
        node.att, node.thr, node.dist = model
        node.sons = [self.build(ci, cw) for ci, cw in self.split_data(node.att, node.thr, node.dist, idx, w)]
        return node

    # ---------------------------------------------------------- collapse / prune
    def training_errors(self, node) -> float:
        if node.leaf:
            return _num_incorrect(node.dist.sum(axis=0))
        return sum(self.training_errors(s) for s in node.sons)

    def collapse(self, node) -> None:
        if node.leaf:
            return
        errors_subtree = self.training_errors(node)
        errors_tree = _num_incorrect(node.dist.sum(axis=0))
        if errors_subtree >= errors_tree - 1e-3:
            self.make_leaf(node)
        else:
            for s in node.sons:
                self.collapse(s)

    @staticmethod
    def make_leaf(node) -> None:
        node.sons = None
        node.leaf = True
        node.dist = node.dist.sum(axis=0)[None, :]
        node.att, node.thr = -1, np.nan

    def est_errors_dist(self, counts: np.ndarray) -> float:
        tot = float(counts.sum())
        if _eq(tot, 0):
            return 0.0
        e = _num_incorrect(counts)
        return e + weka_add_errs(tot, e, self.cfg.confidence)

    def est_errors(self, node) -> float:
        if node.leaf:
            return self.est_errors_dist(node.dist.sum(axis=0))
        return sum(self.est_errors(s) for s in node.sons)

    def est_errors_branch(self, node, idx, w) -> float:
        if node.leaf:
            return self.est_errors_dist(self.class_dist(idx, w))
        dist = self.split_dist(node.att, node.thr, idx, w)
        parts = self.split_data(node.att, node.thr, dist, idx, w)
        return sum(self.est_errors_branch(s, ci, cw) for s, (ci, cw) in zip(node.sons, parts))

    def new_distribution(self, node, idx, w) -> None:
        node.idx, node.w = idx, w
        if node.leaf:
            node.dist = self.class_dist(idx, w)[None, :]
            if not _eq(float(w.sum()), 0):
                node.empty = False
            return
        node.dist = self.split_dist(node.att, node.thr, idx, w)
        for s, (ci, cw) in zip(node.sons, self.split_data(node.att, node.thr, node.dist, idx, w)):
            self.new_distribution(s, ci, cw)

    def prune(self, node) -> None:
        if node.leaf:
            return
        for s in node.sons:
            self.prune(s)
        bags = node.dist.sum(axis=1)
        largest, mx = -1, 0.0
        for b, v in enumerate(bags.tolist()):  # Distribution.maxBag (grOrEq: last max wins)
            if mx - v < SMALL:
                largest, mx = b, v
        if self.cfg.subtree_raising:
            err_largest = self.est_errors_branch(node.sons[largest], node.idx, node.w)
        else:
            err_largest = np.finfo(np.float64).max
        err_leaf = self.est_errors_dist(node.dist.sum(axis=0))
        err_tree = self.est_errors(node)
        if _sm_or_eq(err_leaf, err_tree + 0.1) and _sm_or_eq(err_leaf, err_largest + 0.1):
            self.make_leaf(node)
            return
        if _sm_or_eq(err_largest, err_tree + 0.1):
            lb = node.sons[largest]
            node.sons, node.att, node.thr, node.dist, node.leaf = lb.sons, lb.att, lb.thr, lb.dist, lb.leaf
            self.new_distribution(node, node.idx, node.w)
            self.prune(node)


# ------------------------------------------------------------------ export


def _to_arrays(root: _Node, n_features: int, K: int, feature_names, units, class_names) -> Tree:
    feature, threshold, left, right, parent, mleft, value = [], [], [], [], [], [], []
    # breadth-first so that parents come first; (node, parent index, parent node, bag)
    queue = [(root, 0, None, -1)]
    head = 0
    while head < len(queue):
        node, par, pnode, bag = queue[head]
        i = head
        head += 1
        feature.append(-1 if node.leaf else int(node.att))
        threshold.append(np.nan if node.leaf else float(node.thr))
        parent.append(par)
        left.append(-1)
        right.append(-1)
        cls = node.dist.sum(axis=0)
        if node.leaf and node.empty and pnode is not None:
            # Weka: an empty son predicts the parent's bag distribution (or its total)
            pb = pnode.dist[bag]
            cls = pb.copy() if _gr(float(pb.sum()), 0) else pnode.dist.sum(axis=0)
        value.append(cls)
        if node.leaf:
            mleft.append(0.5)
        else:
            bags = node.dist.sum(axis=1)
            tot = float(bags.sum())
            mleft.append(float(bags[0] / tot) if tot > 0 else 0.5)
            for b, s in enumerate(node.sons):
                child = len(queue)
                (left if b == 0 else right)[i] = child
                queue.append((s, i, node, b))
    return Tree(
        feature=np.asarray(feature, dtype=np.int32),
        threshold=np.asarray(threshold, dtype=np.float64),
        left=np.asarray(left, dtype=np.int32),
        right=np.asarray(right, dtype=np.int32),
        parent=np.asarray(parent, dtype=np.int32),
        missing_left=np.asarray(mleft, dtype=np.float64),
        value=np.asarray(value, dtype=np.float64).reshape(len(feature), K),
        n_features=n_features,
        feature_names=None if feature_names is None else tuple(feature_names),
        units=None if units is None else tuple(units),
        class_names=None if class_names is None else tuple(class_names),
    )


def laplace_leaves(tree: Tree) -> Tree:
    """Weka's ``-A``: every leaf's class weights (n_classes,) plus one pseudo-count per class.

    Weka (``ClassifierTree.getProbsLaplace``) gives a reached leaf the probabilities
    ``Distribution.laplaceProb`` = (n_a + 1) / (n + K), and a known value that reaches an
    empty son its parent's bag the same way (or the parent's total when that bag weighs
    nothing: what an empty leaf's value already holds, see :func:`_to_arrays`). An
    unknown value sums the sons' Laplace probabilities weighted by the training
    proportions, as for the plain probabilities. The evaluator normalises every leaf's
    value before it weighs the leaves, so storing n_a + 1 gives exactly these
    probabilities on every path, fractional ones included. Inner nodes keep their
    training class weights (the evaluator does not read them).
    """
    value = np.where(tree.is_leaf[:, None], tree.value + 1.0, tree.value)
    return dataclasses.replace(tree, value=value)


def fit_j48(
    X,
    y,
    n_classes: int,
    *,
    sample_weight=None,
    config: J48Config = J48Config(),
    feature_names: Sequence[str] | None = None,
    units: Sequence[str] | None = None,
    class_names: Sequence[str] | None = None,
    reference_impl: bool = False,
) -> Tree:
    """Fit Weka J48 on numeric features.

    X: (n, d) float, NaN = unknown. y: (n,) int in [0, n_classes); classes may be absent
    (``n_classes`` is fixed by the caller and enters Weka's minSplit rule, as the number
    of values of the class attribute does). sample_weight: (n,) >= 0, default 1.
    ``reference_impl=True`` evaluates the attributes one by one (a literal transcription
    of C45Split, slower); the default evaluates all attributes of a node at once.
    With ``config.laplace`` the leaves' ``value`` are Laplace pseudo-counts n_a + 1 (so
    ``predict_proba`` is Weka's ``-A`` distribution and ``to_text`` prints n + K and the
    pseudo-count errors); the structure is that of the fit without it.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X: expected shape (n, d), got {X.shape}")
    n, d = X.shape
    if n == 0:
        raise ValueError("X: needs at least one row")
    if np.isinf(X).any():
        raise ValueError("X: infinite values are not allowed (use NaN for unknown)")
    y_arr = np.asarray(y)
    if y_arr.shape != (n,):
        raise ValueError(f"y: expected shape ({n},), got {y_arr.shape}")
    if not np.issubdtype(y_arr.dtype, np.integer):
        if not np.all(np.equal(np.mod(y_arr, 1), 0)):
            raise ValueError("y: expected integer class ids")
    y_arr = y_arr.astype(np.int64)
    K = int(n_classes)
    if K < 1 or y_arr.min() < 0 or y_arr.max() >= K:
        raise ValueError(f"y: class ids must be in [0, {K}), got range [{y_arr.min()}, {y_arr.max()}]")
    if sample_weight is None:
        w = np.ones(n)
    else:
        w = np.asarray(sample_weight, dtype=np.float64)
        if w.shape != (n,) or np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ValueError(f"sample_weight: expected ({n},) finite and >= 0, got shape {w.shape}")
    for name, seq in (("feature_names", feature_names), ("units", units)):
        if seq is not None and len(seq) != d:
            raise ValueError(f"{name}: expected {d} entries, got {len(seq)}")
    if class_names is not None and len(class_names) != K:
        raise ValueError(f"class_names: expected {K} entries, got {len(class_names)}")

    lr = _Learner(X, y_arr, K, config, vectorised=not reference_impl)
    root = lr.build(np.arange(n), w)
    if config.collapse:
        lr.collapse(root)
    if config.prune:
        lr.prune(root)
    tree = _to_arrays(root, d, K, feature_names, units, class_names)
    return laplace_leaves(tree) if config.laplace else tree
