"""Statistics that compare arms of an experiment: exact intervals for a success rate, Fisher's
exact test between two arms, and a bootstrap interval for a mean over seeds.

They need SciPy (``pip install 'nsres[stats]'``). ``available()`` says whether it is there,
so a report can leave the columns out instead of failing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

__all__ = ["BOOTSTRAP_RESAMPLES", "available", "bootstrap_mean", "clopper_pearson", "fisher_p"]

BOOTSTRAP_RESAMPLES = 10_000
"""Resamples of a percentile bootstrap."""

Alternative = Literal["two-sided", "greater", "less"]


def available() -> bool:
    """Whether SciPy, which these statistics need, can be imported."""
    try:
        import scipy.stats  # noqa: F401
    except ImportError:
        return False
    return True


def clopper_pearson(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact two-sided interval for a binomial rate from successes out of n."""
    from scipy.stats import beta

    if not 0 <= successes <= n or n < 1:
        raise ValueError(f"need 0 <= successes <= n and n >= 1, got {successes} of {n}")
    tail = (1.0 - level) / 2.0
    low = 0.0 if successes == 0 else float(beta.ppf(tail, successes, n - successes + 1))
    high = 1.0 if successes == n else float(beta.ppf(1.0 - tail, successes + 1, n - successes))
    return low, high


def fisher_p(a: int, n_a: int, b: int, n_b: int, alternative: Alternative = "two-sided") -> float:
    """Fisher's exact p for a successes of n_a against b of n_b ('greater': a's rate higher)."""
    from scipy.stats import fisher_exact

    table = [[a, n_a - a], [b, n_b - b]]
    return float(fisher_exact(table, alternative=alternative).pvalue)


def bootstrap_mean(
    values: Sequence[float], level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """A percentile bootstrap interval of the mean (NaN for fewer than two values).

    The resampling seed is fixed, so the same values give the same interval every time.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, (BOOTSTRAP_RESAMPLES, x.size))].mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail], method="inverted_cdf")
    return float(low), float(high)
