"""Statistics of evaluation results: success-rate intervals and tests between controllers.

Both take counts (or `EpisodeResults`, which carry ``successes``, ``n`` and ``controller``).
"""

from __future__ import annotations

import math

__all__ = ["wilson_interval", "compare_success"]


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (as fractions)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def compare_success(a, b) -> dict:
    """Two-sided Fisher exact test that two controllers' success rates differ.

    ``a``, ``b``: `cloning.evaluate.EpisodeResults` (``successes``, ``n``, ``controller``).
    """
    from scipy.stats import fisher_exact

    table = [[a.successes, a.n - a.successes], [b.successes, b.n - b.successes]]
    _, p = fisher_exact(table)
    return {"a": a.controller, "b": b.controller, "rate_a": a.successes / max(a.n, 1),
            "rate_b": b.successes / max(b.n, 1), "p_value": float(p)}
