"""Centred ranks (§4.3.3), the NSR-ES mix w·rank(F) + (1 − w)·rank(N) (eq. 3) and weight decay."""

from __future__ import annotations

import numpy as np
import pytest

from common.algorithm.shaping import centered_ranks, combine_scores, weight_decay


@pytest.mark.parametrize(
    ("x", "expected"),
    [
        # sorted 1, 1, 3, 4, 5 → ranks 0, 1, 2, 3, 4; the two 1s share (0 + 1)/2 = 0.5;
        # rank / (n − 1) − ½ with n − 1 = 4.
        ([3, 1, 4, 1, 5], [2 / 4 - 0.5, 0.5 / 4 - 0.5, 3 / 4 - 0.5, 0.5 / 4 - 0.5, 4 / 4 - 0.5]),
        # the 1 has rank 0; the three 2s share (1 + 2 + 3)/3 = 2; n − 1 = 3.
        ([2, 2, 2, 1], [2 / 3 - 0.5, 2 / 3 - 0.5, 2 / 3 - 0.5, -0.5]),
        # distinct values: ranks 1, 0, 2 over n − 1 = 2.
        ([0.3, -7.0, 12.5], [0.0, -0.5, 0.5]),
        # two tied pairs: (0+1)/2 = 0.5 and (2+3)/2 = 2.5 over n − 1 = 3.
        ([9, 4, 9, 4], [2.5 / 3 - 0.5, 0.5 / 3 - 0.5, 2.5 / 3 - 0.5, 0.5 / 3 - 0.5]),
        ([1.0, 2.0], [-0.5, 0.5]),
        ([2.0, 1.0], [0.5, -0.5]),
        ([5.0, 5.0], [0.0, 0.0]),
        ([42.0], [0.0]),
        ([], []),
    ],
)
def test_centered_ranks_exact(x: list[float], expected: list[float]) -> None:
    got = centered_ranks(np.array(x, dtype=np.float64))
    assert got.shape == (len(x),)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("n", [1, 2, 7, 100])
def test_constant_input_gives_zeros(n: int) -> None:
    np.testing.assert_array_equal(centered_ranks(np.full(n, -3.25)), np.zeros(n))


def test_centered_ranks_of_a_permutation() -> None:
    # Distinct values: the result is {−½, …, ½} evenly spaced, summing to 0.
    rng = np.random.default_rng(0)
    x = rng.permutation(11).astype(float)
    got = centered_ranks(x)
    np.testing.assert_allclose(got, x / 10 - 0.5, atol=1e-15)
    assert abs(got.sum()) < 1e-12


@pytest.mark.parametrize(
    "transform",
    [np.exp, lambda v: v**3, lambda v: 3.0 * v + 7.0, lambda v: 0.25 * v - 100.0, np.arctan],
    ids=["exp", "cube", "affine", "affine-small-slope", "arctan"],
)
def test_invariant_under_strictly_monotone_transforms(transform) -> None:
    rng = np.random.default_rng(1)
    # Small integers (with many ties) and halves, so every transform keeps ties exactly.
    x = rng.integers(-5, 6, size=40) / 2.0
    np.testing.assert_array_equal(centered_ranks(transform(x)), centered_ranks(x))


def test_reversing_the_order_negates_the_ranks() -> None:
    x = np.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0])
    np.testing.assert_allclose(centered_ranks(-x), -centered_ranks(x), atol=1e-15)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_raises(bad: float) -> None:
    with pytest.raises(ValueError, match="NaN or inf"):
        centered_ranks(np.array([1.0, bad, 2.0]))


def test_two_dimensional_input_raises() -> None:
    with pytest.raises(ValueError, match="1-D"):
        centered_ranks(np.zeros((2, 2)))


FITNESS = np.array([10.0, 30.0, 20.0, 20.0])
NOVELTY = np.array([0.1, 0.0, 0.5, 0.3])
# Hand ranks: F → [0, 3, 1.5, 1.5]/3 − ½ = [−½, ½, 0, 0]; N → [1, 0, 3, 2]/3 − ½.
RANK_F = np.array([-0.5, 0.5, 0.0, 0.0])
RANK_N = np.array([1, 0, 3, 2]) / 3 - 0.5


@pytest.mark.parametrize(
    ("weight", "expected"),
    [(1.0, RANK_F), (0.0, RANK_N), (0.5, (RANK_F + RANK_N) / 2)],
    ids=["ES", "NS-ES", "NSR-ES"],
)
def test_combine_scores(weight: float, expected: np.ndarray) -> None:
    np.testing.assert_allclose(combine_scores(FITNESS, NOVELTY, weight), expected, atol=1e-15)


def test_combine_scores_rejects_bad_weight_and_shapes() -> None:
    for bad in (-0.01, 1.01):
        with pytest.raises(ValueError, match="reward_weight"):
            combine_scores(FITNESS, NOVELTY, bad)
    with pytest.raises(ValueError, match="shape"):
        combine_scores(FITNESS, NOVELTY[:3], 0.5)
    with pytest.raises(ValueError, match="NaN"):
        combine_scores(np.array([1.0, np.nan]), np.array([1.0, 2.0]), 0.5)


def test_weight_decay_is_coefficient_times_theta() -> None:
    theta = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(weight_decay(theta, 0.005), [0.005, -0.01, 0.0025])
    np.testing.assert_array_equal(weight_decay(theta, 0.0), np.zeros(3))
