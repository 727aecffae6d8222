"""The shared noise table every perturbation ε is sliced from (Salimans et al. 2017, §2.1).

Noise is never shipped: a perturbation is named by an offset into a table that every
process rebuilds from the same seed, so the master recovers ε_i from (index, sign) alone.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["NoiseTable", "noise_values"]

SUM_BLOCK = 65_536
"""Elements of Σ w_i ε_i summed at a time: the running block stays in the core's cache."""


def noise_values(seed: int, size: int) -> np.ndarray:
    """The table's values: size float32 standard normals drawn from numpy's PCG64 at seed.

    The draws are sequential, so the same generator drawn in pieces gives the same bits
    (``common.storage.noisefile`` writes and checks a table's file so).
    """
    if size < 1:
        raise ValueError(f"noise table size must be >= 1, got {size}")
    return np.random.default_rng(int(seed)).standard_normal(int(size), dtype=np.float32)


class NoiseTable:
    """A seeded float32 vector of standard normals; ε for n parameters is table[i : i + n]."""

    def __init__(self, seed: int, size: int, values: np.ndarray | None = None) -> None:
        """The table of (seed, size): drawn here, or ``values`` already drawn (a shared file's
        mapping), which must be float32 of that size; whoever passes them vouches that they
        are ``noise_values(seed, size)``."""
        if size < 1:
            raise ValueError(f"noise table size must be >= 1, got {size}")
        self.seed = int(seed)
        self.size = int(size)
        if values is None:
            values = noise_values(self.seed, self.size)
        elif values.dtype != np.float32 or values.shape != (self.size,):
            raise ValueError(
                f"noise values are {values.dtype}{values.shape}, the table needs float32"
                f" ({self.size},)"
            )
        self.table = values
        self.table.setflags(write=False)

    def get(self, index: int, dim: int) -> np.ndarray:
        """The read-only noise vector ε of length dim starting at index (a view, no copy)."""
        if not 0 <= index <= self.size - dim:
            raise ValueError(f"noise index {index} out of range for dim {dim}, size {self.size}")
        return self.table[index : index + dim]

    def sample_index(self, rng: np.random.Generator, dim: int) -> int:
        """A uniformly random valid start index for a noise vector of length dim."""
        if dim > self.size:
            raise ValueError(f"strategy.noise_table_size ({self.size}) is smaller than θ ({dim})")
        return int(rng.integers(0, self.size - dim + 1))

    def weighted_sum(self, indices: np.ndarray, weights: np.ndarray, dim: int) -> np.ndarray:
        """Σ_i w_i ε_i in float64, summed in index order so the result is reproducible.

        Every element is the same sequence of float64 roundings as the plain loop
        ``total += w_i * ε_i`` (ε_i widened exactly, then scaled, then added, in index
        order), so the result is bit-identical to it. The loop runs block by block, so that
        the running block stays in cache, and the blocks are shared among threads (numpy
        releases the GIL): each block depends on nothing else.
        """
        pairs = [
            (int(index), np.float64(weight))  # np.float64: a Python float keeps float32 (NEP 50)
            for index, weight in zip(indices, weights, strict=True)
            if weight != 0.0
        ]
        for index, _ in pairs:
            self.get(index, dim)  # range check
        total = np.zeros(dim, dtype=np.float64)
        starts = range(0, dim, SUM_BLOCK)
        workers = min(len(starts), os.cpu_count() or 1, 4)
        if workers <= 1 or len(pairs) * dim < 4 * SUM_BLOCK:
            for start in starts:
                self._sum_block(pairs, total, start, min(dim, start + SUM_BLOCK))
            return total
        with ThreadPoolExecutor(workers) as pool:
            for _ in pool.map(
                lambda s: self._sum_block(pairs, total, s, min(dim, s + SUM_BLOCK)), starts
            ):
                pass
        return total

    def _sum_block(
        self, pairs: list[tuple[int, np.float64]], total: np.ndarray, start: int, stop: int
    ) -> None:
        """total[start:stop] += w_i · ε_i[start:stop] for every pair, in order."""
        block = total[start:stop]
        scratch = np.empty(stop - start)
        for index, weight in pairs:
            scratch[...] = self.table[index + start : index + stop]  # widened exactly
            scratch *= weight
            block += scratch
