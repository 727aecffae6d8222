"""Fitness shaping: centred ranks (thesis §4.3.3), the NSR-ES mix (eq. 3) and weight decay.

Each is a small pure function so it can be tested exactly. Ties share the mean of the ranks
they span, so shaping is invariant under every strictly monotone transform of its input.
"""

from __future__ import annotations

import numpy as np

__all__ = ["centered_ranks", "combine_scores", "weight_decay"]


def centered_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of x mapped linearly onto [-0.5, 0.5]; ties get their mean rank; one value gives 0."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"centered_ranks takes a 1-D array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("centered_ranks got NaN or inf")
    if arr.size < 2:
        return np.zeros(arr.size)
    _, inverse, counts = np.unique(arr, return_inverse=True, return_counts=True)
    first = np.cumsum(counts) - counts
    ranks = (first + (counts - 1) / 2.0)[inverse]
    return ranks / (arr.size - 1) - 0.5


def combine_scores(fitness: np.ndarray, novelty: np.ndarray, reward_weight: float) -> np.ndarray:
    """w·rank(F) + (1 − w)·rank(N): w=1 is ES, w=0 is NS-ES, w=0.5 is NSR-ES (eq. 3)."""
    if not 0.0 <= reward_weight <= 1.0:
        raise ValueError(f"reward_weight must lie in [0, 1], got {reward_weight}")
    f, n = np.asarray(fitness), np.asarray(novelty)
    if f.shape != n.shape:
        raise ValueError(f"fitness {f.shape} and novelty {n.shape} differ in shape")
    return reward_weight * centered_ranks(f) + (1.0 - reward_weight) * centered_ranks(n)


def weight_decay(theta: np.ndarray, coefficient: float) -> np.ndarray:
    """The L2 term subtracted from the ascent direction: coefficient·θ."""
    return coefficient * np.asarray(theta)
