"""The shared noise table: seeded, read-only, sliced by index, and its weighted sum."""

from __future__ import annotations

import numpy as np
import pytest

from common.algorithm.noise import NoiseTable


def test_same_seed_same_table_other_seed_other_table() -> None:
    a, b, c = NoiseTable(7, 5000), NoiseTable(7, 5000), NoiseTable(8, 5000)
    np.testing.assert_array_equal(a.table, b.table)
    assert not np.array_equal(a.table, c.table)
    assert a.table.dtype == np.float32
    # Standard normals: loose moment checks on 5000 draws.
    assert abs(float(a.table.mean())) < 0.1
    assert 0.9 < float(a.table.std()) < 1.1


def test_get_is_a_read_only_slice() -> None:
    noise = NoiseTable(1, 100)
    eps = noise.get(10, 5)
    np.testing.assert_array_equal(eps, noise.table[10:15])
    with pytest.raises(ValueError):
        eps[0] = 1.0
    np.testing.assert_array_equal(noise.get(95, 5), noise.table[95:])


@pytest.mark.parametrize(("index", "dim"), [(-1, 5), (96, 5), (0, 101)])
def test_get_out_of_range_raises(index: int, dim: int) -> None:
    with pytest.raises(ValueError, match="out of range"):
        NoiseTable(1, 100).get(index, dim)


def test_sample_index_is_valid_and_covers_the_range() -> None:
    noise = NoiseTable(1, 20)
    rng = np.random.default_rng(0)
    seen = {noise.sample_index(rng, 16) for _ in range(500)}
    assert seen == {0, 1, 2, 3, 4}  # every start with room for 16 floats, and only those
    with pytest.raises(ValueError, match="smaller"):
        noise.sample_index(rng, 21)


def test_weighted_sum_matches_a_loop() -> None:
    noise = NoiseTable(3, 1000)
    indices, weights = np.array([0, 17, 500, 17]), np.array([0.5, -1.0, 2.0, 0.25])
    expected = np.zeros(10)
    for i, w in zip(indices, weights, strict=True):
        expected += w * noise.table[i : i + 10].astype(np.float64)
    got = noise.weighted_sum(indices, weights, 10)
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_weighted_sum_is_float64_for_inexact_weights() -> None:
    # Weights like 1/3 are not float32 numbers: the sum must not round through float32.
    noise = NoiseTable(4, 1000)
    indices, weights = np.array([3, 40, 700]), np.array([1 / 3, 0.1, -2 / 7])
    expected = sum(
        w * noise.table[i : i + 200].astype(np.float64)
        for i, w in zip(indices, weights, strict=True)
    )
    np.testing.assert_allclose(
        noise.weighted_sum(indices, weights, 200), expected, rtol=1e-12, atol=1e-15
    )


def test_bad_size_raises() -> None:
    with pytest.raises(ValueError, match="size"):
        NoiseTable(0, 0)
