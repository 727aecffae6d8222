"""common.analysis.stats against values worked out by hand, and the report's use of them."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from common.analysis import runs as analysis
from common.analysis.stats import bootstrap_mean, clopper_pearson, fisher_p
from tests.support.runs import fake_run


def test_clopper_pearson_at_the_edges_has_a_closed_form() -> None:
    # 0 of n: the upper bound solves (1 - p)^n = 0.025; n of n: the lower bound p^n = 0.025.
    assert clopper_pearson(0, 5) == pytest.approx((0.0, 1 - 0.025 ** (1 / 5)), abs=1e-12)
    assert clopper_pearson(5, 5) == pytest.approx((0.025 ** (1 / 5), 1.0), abs=1e-12)
    # 1 of 2: 1 - (1 - p)^2 = 0.025 and 1 - p^2 = 0.025.
    low, high = clopper_pearson(1, 2)
    assert low == pytest.approx(1 - math.sqrt(0.975), abs=1e-12)
    assert high == pytest.approx(math.sqrt(0.975), abs=1e-12)


def test_clopper_pearson_refuses_impossible_counts() -> None:
    for successes, n in [(6, 5), (-1, 5), (0, 0)]:
        with pytest.raises(ValueError, match="successes <= n"):
            clopper_pearson(successes, n)


def test_fisher_p_sums_the_hypergeometric_tables_as_extreme_as_the_one_seen() -> None:
    # Rows of 5 and 5 with 5 successes in all: table a has probability C(5,a)C(5,5-a)/252,
    # i.e. 1, 25, 100, 100, 25, 1 over 252 for a = 0..5.
    assert fisher_p(5, 5, 0, 5) == pytest.approx(2 / 252)
    assert fisher_p(5, 5, 0, 5, alternative="greater") == pytest.approx(1 / 252)
    assert fisher_p(4, 5, 1, 5) == pytest.approx(52 / 252)  # a = 0, 1, 4, 5
    assert fisher_p(1, 5, 0, 5) == pytest.approx(1.0)
    assert fisher_p(0, 5, 0, 5) == pytest.approx(1.0)


def test_bootstrap_mean_of_two_values_spans_both_and_of_equal_values_is_a_point() -> None:
    # Resampling [0, 1] gives means 0, 1/2, 1 with probabilities 1/4, 1/2, 1/4.
    assert bootstrap_mean([0.0, 1.0]) == (0.0, 1.0)
    assert bootstrap_mean([3.0, 3.0, 3.0]) == (3.0, 3.0)
    assert all(math.isnan(v) for v in bootstrap_mean([7.0]))
    assert bootstrap_mean([1.0, 5.0, 2.0, 8.0]) == bootstrap_mean([1.0, 5.0, 2.0, 8.0])


def _run(root: Path, algorithm: str, kind: str, seed: int, scores: list[float]) -> None:
    fake_run(root, "Frostbite", algorithm, kind, seed, scores)


def test_the_report_compares_every_group_against_the_one_named(tmp_path: Path) -> None:
    for seed in range(5):  # ES reaches 9 in 4 runs of 5, LID in 1
        _run(tmp_path, "es", "lid", seed, [0.0, 9.0 if seed < 4 else 1.0])
        _run(tmp_path, "nsr-es", "lid", seed, [0.0, 9.0 if seed == 0 else 1.0])
    summaries = [
        analysis.summarise(g, "eval_return", 9.0) for g in analysis.load_groups([tmp_path])
    ]
    es, lid = analysis.compare(summaries, "ES")
    assert es.fisher_p is None and lid.against == "Frostbite ES"
    assert lid.fisher_p == pytest.approx(52 / 252)
    assert lid.success_ci == pytest.approx(clopper_pearson(1, 5))
    head, _, row = analysis.summary_table([es, lid])
    cell = dict(zip(head, row, strict=True))
    assert cell["Fisher p vs Frostbite ES"] == "0.2063"
    assert cell["95 % CI (exact)"] == "[1%, 72%]"
    with pytest.raises(ValueError, match="names no group"):
        analysis.compare(summaries, "NSR-ES (KNN)")


def test_the_mean_score_carries_its_spread_over_runs(tmp_path: Path) -> None:
    for seed, scores in enumerate([[1.0, 3.0], [5.0, 7.0], [9.0, 11.0]]):
        _run(tmp_path, "nsr-es", "knn", seed, scores)
    (summary,) = [
        analysis.summarise(g, "eval_return", 100.0) for g in analysis.load_groups([tmp_path])
    ]
    assert summary.mean_score == 6.0 and summary.mean_score_sd == pytest.approx(4.0)  # 2, 6, 10
    assert summary.mean_score_ci == bootstrap_mean([2.0, 6.0, 10.0])
    low, high = summary.mean_score_ci
    assert 2.0 <= low < 6.0 < high <= 10.0
