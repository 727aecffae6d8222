"""The shared noise table every perturbation ε is sliced from (Salimans et al. 2017, §2.1).

Noise is never shipped: a perturbation is named by an offset into a table that every
process rebuilds from the same seed, so the master recovers ε_i from (index, sign) alone.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NoiseTable"]


class NoiseTable:
    """A seeded float32 vector of standard normals; ε for n parameters is table[i : i + n]."""

    def __init__(self, seed: int, size: int) -> None:
        if size < 1:
            raise ValueError(f"noise table size must be >= 1, got {size}")
        self.seed = int(seed)
        self.size = int(size)
        self.table = np.random.default_rng(self.seed).standard_normal(self.size, dtype=np.float32)
        self.table.setflags(write=False)

    def get(self, index: int, dim: int) -> np.ndarray:
        """The read-only noise vector ε of length dim starting at index (a view, no copy)."""
        if not 0 <= index <= self.size - dim:
            raise ValueError(f"noise index {index} out of range for dim {dim}, size {self.size}")
        return self.table[index : index + dim]

    def sample_index(self, rng: np.random.Generator, dim: int) -> int:
        """A uniformly random valid start index for a noise vector of length dim."""
        if dim > self.size:
            raise ValueError(f"noise table ({self.size}) is smaller than θ ({dim})")
        return int(rng.integers(0, self.size - dim + 1))

    def weighted_sum(self, indices: np.ndarray, weights: np.ndarray, dim: int) -> np.ndarray:
        """Σ_i w_i ε_i in float64, summed in index order so the result is reproducible."""
        total = np.zeros(dim, dtype=np.float64)
        for index, weight in zip(indices, weights, strict=True):
            if weight != 0.0:
                # np.float64, not float: a Python float times float32 stays float32 (NEP 50)
                total += np.float64(weight) * self.get(int(index), dim)
        return total
