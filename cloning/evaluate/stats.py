"""Statistics of evaluation results: success-rate intervals and tests between controllers.

Both take counts (or `EpisodeResults`, which carry ``successes``, ``n`` and ``controller``).
"""

from __future__ import annotations

__all__ = ["wilson_interval", "compare_success", "fisher_p", "holm"]


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (fractions), scipy's
    (``binomtest(successes, n).proportion_ci(confidence, method="wilson")``); (0, 1) when
    there are no trials."""
    if n <= 0:
        return (0.0, 1.0)
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def compare_success(a, b) -> dict:
    """Two-sided Fisher exact test that two controllers' success rates differ.

    ``a``, ``b``: `cloning.evaluate.EpisodeResults` (``successes``, ``n``, ``controller``).
    """
    return {"a": a.controller, "b": b.controller, "rate_a": a.successes / max(a.n, 1),
            "rate_b": b.successes / max(b.n, 1), "p_value": fisher_p(a.successes, a.n, b.successes, b.n)}


def fisher_p(k_a: int, n_a: int, k_b: int, n_b: int, alternative: str = "two-sided") -> float:
    """Fisher's exact test that k_a of n_a and k_b of n_b come from the same rate; with
    ``alternative="less"``, that a's rate is lower. Returns the p-value."""
    from scipy.stats import fisher_exact

    _, p = fisher_exact([[k_a, n_a - k_a], [k_b, n_b - k_b]], alternative=alternative)
    return float(p)


def holm(p_values) -> list[float]:
    """Holm's step-down adjustment of m p-values for multiple comparisons (family-wise
    error rate): with the p-values sorted ascending, p_(i) becomes
    max over j <= i of min(1, (m - j + 1) p_(j)); returned in the input order. Reject at
    level alpha where the adjusted p-value is <= alpha."""
    p = [float(v) for v in p_values]
    if any(not (0.0 <= v <= 1.0) for v in p):
        raise ValueError(f"p_values: expected probabilities in [0, 1], got {p}")
    m = len(p)
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda k: p[k])):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out
