"""KNN (eq. 5) and LID (eq. 6) novelty, the padded-sequence distance, and their edge cases.

Every expectation comes from a second implementation written here (plain loops), from
scikit-learn, or from a hand computation in the comments; nothing is copied from a run.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from sklearn.neighbors import NearestNeighbors

from common.algorithm.novelty import (
    euclidean_distances,
    hybrid_novelty,
    knn_novelty,
    lid_from_distances,
    lid_novelty,
    sequence_distance,
    sequence_distance_matrix,
    sequence_novelty,
)
from common.algorithm.shaping import centered_ranks
from common.storage.archive import Archive

# --- plain reference implementations -------------------------------------------------------


def plain_distances(query: np.ndarray, archive: np.ndarray) -> list[float]:
    """Sorted Euclidean distances from one query to every archive row, one pair at a time."""
    out = []
    for row in archive:
        total = 0.0
        for a, b in zip(query, row, strict=True):
            total += (float(a) - float(b)) ** 2
        out.append(math.sqrt(total))
    return sorted(out)


def plain_knn(distances: list[float], k: int) -> float:
    """Mean of the k smallest distances (all of them if fewer); 0 with no neighbour."""
    near = sorted(distances)[:k]
    return sum(near) / len(near) if near else 0.0


def plain_lid(distances: list[float], k: int, dim: int) -> float:
    """Eq. 6 with the module's documented degenerate handling, as a loop.

    The neighbourhood is the k nearest; a duplicate (distance 0) in it gives eq. 6's limit
    as r_1 → 0, which is 0; all distances equal → dim; clipped to [0, dim].
    """
    near = sorted(distances)[:k]
    if not near or near[0] == 0.0:
        return 0.0
    r_max = max(near)
    total = 0.0
    for r in near:
        total += math.log(r / r_max)
    mean_log = total / len(near)
    if mean_log == 0.0:
        return float(dim)
    return max(0.0, min(-1.0 / mean_log, float(dim)))


def padded(seq: np.ndarray, length: int) -> np.ndarray:
    """seq (T, d) extended to length rows by repeating its last row, as float64."""
    seq = np.asarray(seq, dtype=np.float64)
    extra = np.repeat(seq[-1:], length - seq.shape[0], axis=0)
    return np.concatenate([seq, extra], axis=0)


def plain_sequence_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Pad both to the longer length with their own last state, then the flat Euclidean norm."""
    a = np.atleast_2d(a)
    b = np.atleast_2d(b)
    length = max(a.shape[0], b.shape[0])
    diff = (padded(a, length) - padded(b, length)).ravel()
    return math.sqrt(sum(float(x) * float(x) for x in diff))


# --- KNN and LID on random data ------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "m", "d", "k"),
    [(5, 40, 3, 1), (7, 30, 8, 5), (3, 12, 2, 10), (4, 6, 5, 10), (6, 200, 16, 15)],
)
def test_knn_matches_brute_force_and_sklearn(n: int, m: int, d: int, k: int) -> None:
    rng = np.random.default_rng(n * 1000 + m)
    queries, archive = rng.standard_normal((n, d)), rng.standard_normal((m, d))
    got = knn_novelty(queries, archive, k)
    brute = [plain_knn(plain_distances(q, archive), k) for q in queries]
    nn = NearestNeighbors(n_neighbors=min(k, m)).fit(archive)
    sk_dist, _ = nn.kneighbors(queries)
    assert got.shape == (n,)
    np.testing.assert_allclose(got, brute, rtol=1e-12)
    np.testing.assert_allclose(got, sk_dist.mean(axis=1), rtol=1e-10)


@pytest.mark.parametrize(
    ("n", "m", "d", "k"),
    [(5, 40, 3, 2), (7, 30, 8, 5), (3, 12, 2, 10), (4, 6, 5, 10), (6, 200, 16, 15)],
)
def test_lid_matches_plain_implementation(n: int, m: int, d: int, k: int) -> None:
    rng = np.random.default_rng(n * 1000 + m + 1)
    queries, archive = rng.standard_normal((n, d)), rng.standard_normal((m, d))
    got = lid_novelty(queries, archive, k)
    expected = [plain_lid(plain_distances(q, archive), k, d) for q in queries]
    np.testing.assert_allclose(got, expected, rtol=1e-10)


def test_lid_matches_plain_implementation_with_duplicates() -> None:
    # Integer-valued BCs on a coarse grid give many duplicate points and equal distances.
    rng = np.random.default_rng(7)
    archive = rng.integers(0, 3, size=(60, 3)).astype(np.float64)
    queries = np.concatenate([archive[:5], rng.integers(0, 3, size=(5, 3))]).astype(np.float64)
    for k in (1, 3, 10, 100):
        got = lid_novelty(queries, archive, k)
        expected = [plain_lid(plain_distances(q, archive), k, 3) for q in queries]
        np.testing.assert_allclose(got, expected, rtol=1e-10)
        assert np.isfinite(got).all()


def test_euclidean_distances_matches_plain() -> None:
    rng = np.random.default_rng(3)
    queries, archive = rng.standard_normal((4, 6)), rng.standard_normal((9, 6))
    got = euclidean_distances(queries, archive)
    for i, q in enumerate(queries):
        np.testing.assert_allclose(np.sort(got[i]), plain_distances(q, archive), rtol=1e-12)


# --- degenerate cases ----------------------------------------------------------------------

ORIGIN = np.array([[0.0, 0.0]])


@pytest.mark.parametrize(
    ("archive", "k", "knn", "lid"),
    [
        # archive (2) smaller than k: both use all of it. Distances 1 and 4:
        # KNN = 2.5, LID = -1 / mean(log(1/4), log(4/4)) = -1 / (-ln 4 / 2) = 1 / ln 2.
        pytest.param([[1.0, 0.0], [0.0, 4.0]], 10, 2.5, 1.0 / math.log(2.0), id="archive<k"),
        # two duplicates of the query among the 4 nearest: KNN counts them; LID takes eq. 6's
        # limit as r_1 → 0, which is 0: a replayed BC is the least novel.
        pytest.param(
            [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 4.0]], 4, 1.25, 0.0, id="duplicates"
        ),
        # every neighbour is a duplicate: KNN 0, LID 0 (the query sits on a point).
        pytest.param([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]], 2, 0.0, 0.0, id="all-duplicates"),
        # the 4 nearest are all at distance 1: the MLE diverges, LID takes dim = 2.
        pytest.param(
            [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [5.0, 5.0]],
            4,
            1.0,
            2.0,
            id="all-equal",
        ),
        # k = 1: a single distance is "all equal" too, so LID = dim; KNN the nearest distance.
        pytest.param([[3.0, 4.0], [6.0, 8.0]], 1, 5.0, 2.0, id="k=1"),
        # one duplicate and one positive distance: the limit r_1 → 0 again, LID 0.
        pytest.param([[0.0, 0.0], [0.0, 3.0]], 2, 1.5, 0.0, id="duplicate+single"),
    ],
)
def test_degenerate_cases_give_documented_values(
    archive: list[list[float]], k: int, knn: float, lid: float
) -> None:
    arr = np.array(archive)
    got_knn = knn_novelty(ORIGIN, arr, k)
    got_lid = lid_novelty(ORIGIN, arr, k)
    assert got_knn[0] == pytest.approx(knn, rel=1e-12)
    assert got_lid[0] == pytest.approx(lid, rel=1e-12)
    assert np.isfinite(got_knn).all() and np.isfinite(got_lid).all()


@pytest.mark.parametrize("d", [1, 2, 10])
def test_all_equal_distances_give_the_dimension(d: int) -> None:
    # The 2d points ±e_i are all at distance 1 from the origin.
    eye = np.eye(d)
    archive = np.concatenate([eye, -eye])
    assert lid_novelty(np.zeros((1, d)), archive, 2 * d)[0] == float(d)


@pytest.mark.parametrize("k", [1, 5])
def test_empty_archive_gives_zero_novelty(k: int) -> None:
    queries = np.random.default_rng(0).standard_normal((3, 4))
    empty = np.empty((0, 4))
    for novelty in (knn_novelty(queries, empty, k), lid_novelty(queries, empty, k)):
        np.testing.assert_array_equal(novelty, np.zeros(3))


def test_lid_is_clipped_to_the_dimension() -> None:
    # Distances 1 and 1.001: mean log = log(1/1.001)/2 ≈ -0.0005, so the raw MLE is ≈ 2000,
    # far above d = 2; the estimate must be clipped to 2.
    archive = np.array([[1.0, 0.0], [0.0, 1.001]])
    assert lid_novelty(ORIGIN, archive, 2)[0] == 2.0


def test_without_the_clip_lid_keeps_eq6s_value_above_the_dimension() -> None:
    archive = np.array([[1.0, 0.0], [0.0, 1.001]])
    raw = -1.0 / np.mean(np.log(np.array([1.0, 1.001]) / 1.001))
    assert lid_novelty(ORIGIN, archive, 2, clip=False)[0] == pytest.approx(raw)
    assert raw > 2000.0
    # Where eq. 6 diverges (every distance equal) it still takes d, clip or not.
    square = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    assert lid_novelty(ORIGIN, square, 3, clip=False)[0] == 2.0
    # Below d the two agree.
    near = np.array([[0.1, 0.0], [0.0, 0.5], [2.0, 2.0]])
    assert lid_novelty(ORIGIN, near, 3, clip=False)[0] == lid_novelty(ORIGIN, near, 3)[0] < 2.0


def test_the_archive_and_its_fast_path_both_honour_the_clip_setting() -> None:
    rng = np.random.default_rng(5)
    for bcs in (
        rng.normal(size=(12, 2)).astype(np.float32),
        rng.integers(0, 3, (12, 4, 8)).astype(np.uint8),
    ):
        archive = Archive()
        for i, bc in enumerate(bcs[:10]):
            archive.add(i, np.asarray(bc, dtype=bcs.dtype))
        queries = [np.asarray(q, dtype=bcs.dtype) for q in bcs[10:]]
        for clip in (True, False):
            _, lid = archive.novelty(queries, 3, clip=clip)
            _, plain = sequence_novelty(queries, archive.bcs, 3, clip=clip)
            np.testing.assert_array_equal(lid, plain)


def test_random_degenerate_mixtures_are_always_finite() -> None:
    rng = np.random.default_rng(11)
    for trial in range(50):
        m, d = int(rng.integers(0, 8)), int(rng.integers(1, 5))
        archive = rng.integers(0, 2, size=(m, d)).astype(np.float64)
        queries = rng.integers(0, 2, size=(3, d)).astype(np.float64)
        k = int(rng.integers(1, 10))
        for novelty in (knn_novelty(queries, archive, k), lid_novelty(queries, archive, k)):
            assert np.isfinite(novelty).all(), trial
            assert (novelty >= 0).all(), trial
        assert (lid_novelty(queries, archive, k) <= d).all()


# --- bad input -----------------------------------------------------------------------------

GOOD_Q, GOOD_A = np.zeros((2, 3)), np.ones((5, 3))


@pytest.mark.parametrize("novelty", [knn_novelty, lid_novelty])
@pytest.mark.parametrize(
    ("queries", "archive", "k", "message"),
    [
        pytest.param(np.zeros((2, 3)), np.ones((5, 4)), 3, "width", id="widths"),
        pytest.param(GOOD_Q, GOOD_A, 0, "k must", id="k=0"),
        pytest.param(GOOD_Q, GOOD_A, -2, "k must", id="k<0"),
        pytest.param(GOOD_Q, GOOD_A, 2.0, "k must", id="k-float"),
        pytest.param(GOOD_Q, GOOD_A, True, "k must", id="k-bool"),
        pytest.param(GOOD_Q, GOOD_A, "3", "k must", id="k-str"),
        pytest.param(GOOD_Q, np.empty((0, 3)), 0, "k must", id="k=0-empty-archive"),
        pytest.param(np.array([[0.0, np.nan, 0.0]]), GOOD_A, 3, "NaN", id="nan-query"),
        pytest.param(GOOD_Q, np.array([[1.0, 1.0, np.nan]]), 3, "NaN", id="nan-archive"),
        pytest.param(GOOD_Q, np.array([[1.0, np.inf, 1.0]]), 3, "inf", id="inf-archive"),
        pytest.param(np.zeros(3), GOOD_A, 3, "2-D", id="1-D-query"),
        pytest.param(GOOD_Q, np.ones(3), 3, "2-D", id="1-D-archive"),
    ],
)
def test_bad_input_raises_value_error_naming_it(novelty, queries, archive, k, message) -> None:
    with pytest.raises(ValueError, match=message):
        novelty(queries, archive, k)


def test_sequence_novelty_checks_k_and_nan() -> None:
    seqs = [np.zeros((2, 3))]
    with pytest.raises(ValueError, match="k must"):
        sequence_novelty(seqs, seqs, 0)
    with pytest.raises(ValueError, match="NaN"):
        sequence_novelty([np.array([[0.0, np.nan, 0.0]])], seqs, 1)
    with pytest.raises(ValueError, match="width"):
        sequence_novelty([np.zeros((2, 4))], seqs, 1)


def test_a_distance_beyond_float64_is_refused_not_read_as_an_excluded_entry() -> None:
    """+inf marks an excluded entry, so an overflowed distance dropped the farthest BCs: a BC
    1e200 away from the whole archive scored KNN 0 and LID 0, the least novel of all."""
    archive = np.array([[0.0, 0.0], [1.0, 0.0]])
    far = np.array([[1e200, 0.0]])
    with pytest.raises(ValueError, match="overflows float64"), np.errstate(over="ignore"):
        knn_novelty(far, archive, 2)
    with pytest.raises(ValueError, match="overflows float64"), np.errstate(over="ignore"):
        lid_novelty(far, archive, 2)
    with pytest.raises(ValueError, match="overflows float64"), np.errstate(over="ignore"):
        sequence_novelty([np.array([[1e200, 0.0], [0.0, 0.0]])], list(archive), 1)
    # the largest entries whose distances still fit are measured, not refused
    near = np.array([[1e150, 0.0]])
    assert knn_novelty(near, archive, 2)[0] == pytest.approx(1e150)
    assert sequence_novelty([near[0]], list(archive), 2)[0][0] == pytest.approx(1e150)


# --- the padded-sequence distance ----------------------------------------------------------


@pytest.mark.parametrize(
    ("len_a", "len_b", "dtype"),
    [
        (5, 9, np.float32),
        (9, 5, np.float64),
        (1, 7, np.float32),
        (6, 6, np.float64),
        (3, 40, np.uint8),
        (40, 1, np.uint8),
    ],
)
def test_sequence_distance_pads_with_the_last_state(len_a: int, len_b: int, dtype) -> None:
    rng = np.random.default_rng(len_a * 100 + len_b)
    if dtype == np.uint8:
        a = rng.integers(0, 256, (len_a, 16)).astype(np.uint8)
        b = rng.integers(0, 256, (len_b, 16)).astype(np.uint8)
    else:
        a = rng.standard_normal((len_a, 16)).astype(dtype)
        b = rng.standard_normal((len_b, 16)).astype(dtype)
    expected = plain_sequence_distance(a, b)
    assert sequence_distance(a, b) == pytest.approx(expected, rel=1e-12)
    assert sequence_distance(b, a) == sequence_distance(a, b)


def test_sequence_distance_of_length_one_is_euclidean() -> None:
    rng = np.random.default_rng(5)
    a, b = rng.standard_normal(10), rng.standard_normal(10)
    euclid = math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))
    assert sequence_distance(a, b) == pytest.approx(euclid, rel=1e-12)
    assert sequence_distance(a[None], b[None]) == pytest.approx(euclid, rel=1e-12)


def test_sequence_distance_is_exact_on_uint8_ram() -> None:
    # 0 - 255 wraps to 1 in uint8; the exact distance of all-0 and all-255 RAM over T steps
    # of 128 bytes is 255·sqrt(128·T).
    zeros = np.zeros((3, 128), dtype=np.uint8)
    full = np.full((3, 128), 255, dtype=np.uint8)
    assert sequence_distance(zeros, full) == pytest.approx(255.0 * math.sqrt(128 * 3), rel=1e-15)
    # A 1-step and a 4-step sequence: the short one is padded with its only row.
    assert sequence_distance(zeros[:1], full[:1].repeat(4, 0)) == pytest.approx(
        255.0 * math.sqrt(128 * 4), rel=1e-15
    )
    # Large sums stay exact (integer arithmetic): 5000 steps of 128 bytes.
    long_a = np.zeros((5000, 128), dtype=np.uint8)
    long_b = np.full((5000, 128), 255, dtype=np.uint8)
    assert sequence_distance(long_a, long_b) ** 2 == pytest.approx(255**2 * 128 * 5000, rel=1e-15)


def test_sequence_distance_rejects_different_widths() -> None:
    with pytest.raises(ValueError, match="width"):
        sequence_distance(np.zeros((2, 3)), np.zeros((2, 4)))


def test_sequence_distance_matrix_matches_pairs() -> None:
    rng = np.random.default_rng(9)
    qs = [rng.integers(0, 256, (int(t), 8)).astype(np.uint8) for t in (1, 4, 7)]
    arch = [rng.integers(0, 256, (int(t), 8)).astype(np.uint8) for t in (2, 5, 3, 9)]
    got = sequence_distance_matrix(qs, arch)
    assert got.shape == (3, 4)
    for i, q in enumerate(qs):
        for j, a in enumerate(arch):
            assert got[i, j] == pytest.approx(plain_sequence_distance(q, a), rel=1e-12)


# --- sequence novelty ----------------------------------------------------------------------


def random_sequences(rng: np.random.Generator, lengths: list[int], width: int = 8) -> list:
    return [rng.integers(0, 256, (t, width)).astype(np.uint8) for t in lengths]


@pytest.mark.parametrize("k", [1, 3, 10])
def test_sequence_novelty_matches_plain(k: int) -> None:
    rng = np.random.default_rng(k)
    archive = random_sequences(rng, [3, 7, 1, 4, 4, 9, 2, 6])
    queries = [*random_sequences(rng, [5, 1, 8]), archive[2]]
    knn, lid = sequence_novelty(queries, archive, k)
    for i, q in enumerate(queries):
        dists = [plain_sequence_distance(q, a) for a in archive]
        assert knn[i] == pytest.approx(plain_knn(dists, k), rel=1e-12)
        assert lid[i] == pytest.approx(plain_lid(dists, k, q.size), rel=1e-12)


def test_sequence_novelty_exclude_leaves_out_exactly_that_entry() -> None:
    rng = np.random.default_rng(21)
    archive = random_sequences(rng, [3, 7, 1, 4, 4, 9, 2, 6])
    queries = [archive[3], archive[5], random_sequences(rng, [5])[0]]
    exclude = [3, 0, 7]
    knn, lid = sequence_novelty(queries, archive, 3, exclude)
    for i, (q, j) in enumerate(zip(queries, exclude, strict=True)):
        rest = archive[:j] + archive[j + 1 :]
        knn_rest, lid_rest = sequence_novelty([q], rest, 3)
        assert knn[i] == pytest.approx(knn_rest[0], rel=1e-12)
        assert lid[i] == pytest.approx(lid_rest[0], rel=1e-12)
    # A query that is archive entry 3 is a duplicate of it unless 3 is excluded.
    assert sequence_novelty([archive[3]], archive, 1)[0][0] == 0.0
    assert sequence_novelty([archive[3]], archive, 1, [3])[0][0] > 0.0


def test_sequence_novelty_excluding_the_only_entry_gives_zero() -> None:
    archive = [np.arange(6, dtype=np.uint8).reshape(2, 3)]
    knn, lid = sequence_novelty([archive[0] + 1], archive, 5, [0])
    assert knn[0] == 0.0 and lid[0] == 0.0


def test_sequence_novelty_of_a_query_does_not_depend_on_the_batch() -> None:
    # A short and a long query with one archive entry (k' = 1, LID at its upper bound):
    # each query's novelty must be what it is when asked alone.
    rng = np.random.default_rng(4)
    archive = random_sequences(rng, [6])
    queries = random_sequences(rng, [2, 30])
    knn, lid = sequence_novelty(queries, archive, 10)
    for i, q in enumerate(queries):
        alone_knn, alone_lid = sequence_novelty([q], archive, 10)
        assert knn[i] == alone_knn[0]
        assert lid[i] == alone_lid[0]


def test_sequence_novelty_of_vectors_equals_fixed_width_novelty() -> None:
    rng = np.random.default_rng(8)
    archive = rng.standard_normal((20, 4))
    queries = rng.standard_normal((5, 4))
    knn, lid = sequence_novelty(list(queries), list(archive), 4)
    np.testing.assert_allclose(knn, knn_novelty(queries, archive, 4), rtol=1e-12)
    np.testing.assert_allclose(lid, lid_novelty(queries, archive, 4), rtol=1e-12)


# --- hybrid novelty ------------------------------------------------------------------------


def test_hybrid_novelty_mixes_centred_ranks() -> None:
    knn = np.array([0.1, 3.0, 2.0, 0.5])
    lid = np.array([4.0, 1.0, 1.5, 9.0])
    np.testing.assert_allclose(hybrid_novelty(knn, lid, 1.0), centered_ranks(knn))
    np.testing.assert_allclose(hybrid_novelty(knn, lid, 0.0), centered_ranks(lid))
    # Hand: ranks(knn) = [0, 3, 2, 1]/3 − ½, ranks(lid) = [2, 0, 1, 3]/3 − ½.
    expected = 0.25 * (np.array([0, 3, 2, 1]) / 3 - 0.5) + 0.75 * (np.array([2, 0, 1, 3]) / 3 - 0.5)
    np.testing.assert_allclose(hybrid_novelty(knn, lid, 0.25), expected)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="knn_weight"):
            hybrid_novelty(knn, lid, bad)


# --- LID sees what KNN misses (thesis §3.4.3, Fig. 1) --------------------------------------


def two_density_structure(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """A 1-D structure in the plane: a dense part (spacing 0.01) and a sparse part (spacing 1).

    Queries: 0 sits 0.05 off the dense part; 1 lies ON the sparse part, between two points;
    2 lies ON the dense part, between two points.
    """
    i = np.arange(51)
    if kind == "line":
        dense = np.stack([0.01 * i, 0 * i], axis=1)
        sparse = np.stack([10.0 + i, 0 * i], axis=1)
        queries = np.array([[0.25, 0.05], [35.5, 0.0], [0.255, 0.0]])
    else:  # arcs: a unit circle (arc spacing 0.01) and a far circle of radius 100 (spacing 1)
        angle = 0.01 * i
        dense = np.stack([np.cos(angle), np.sin(angle)], axis=1)
        centre = np.array([1000.0, 0.0])
        sparse = centre + 100.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        queries = np.array(
            [
                1.05 * np.array([np.cos(0.25), np.sin(0.25)]),
                centre + 100.0 * np.array([np.cos(0.255), np.sin(0.255)]),
                [np.cos(0.255), np.sin(0.255)],
            ]
        )
    return np.concatenate([dense, sparse]), queries


@pytest.mark.parametrize("kind", ["line", "arc"])
@pytest.mark.parametrize("dim", [2, 10])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lid_ranks_the_off_structure_point_most_novel_where_knn_does_not(
    kind: str, dim: int, seed: int
) -> None:
    """Why this holds, independent of the embedding.

    From a point on a 1-D structure the k neighbour distances grow linearly with rank
    (0.5, 0.5, 1.5, 1.5, … in units of the spacing), so LID ≈ 1.2 whatever the spacing: LID is
    scale-free. From a point at height h off the structure, the distances sqrt(h² + x²)
    start flat, so the neighbourhood looks high-dimensional (LID ≈ 4.7 for h = 5 spacings,
    k = 10: -1 / mean log(r_i / r_max) with r_i / h = 1, 1.02, 1.02, 1.08, 1.08, 1.17, 1.17,
    1.28, 1.28, 1.41). KNN only sees scale: the off point is 0.05 from the dense part, the
    on-structure point of the sparse part is ~2.5 from its neighbours, so KNN calls the sparse
    one novel.
    A random rotation into ``dim`` dimensions and a shift change no distance.
    """
    archive2, queries2 = two_density_structure(kind)
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
    shift = rng.standard_normal(dim) * 10
    archive = archive2 @ basis[:, :2].T + shift
    queries = queries2 @ basis[:, :2].T + shift
    knn = knn_novelty(queries, archive, 10)
    lid = lid_novelty(queries, archive, 10)
    off, on_sparse, on_dense = 0, 1, 2
    assert int(np.argmax(lid)) == off
    # ≈ 4.7 (see above), clipped to the dimension 2 in the plane; the others stay < 1.6.
    assert lid[off] >= min(dim, 4.0)
    assert int(np.argmax(knn)) == on_sparse
    assert knn[on_sparse] > 10 * knn[off]
    # Both on-structure points look 1-dimensional to LID, at very different scales.
    assert lid[on_sparse] == pytest.approx(lid[on_dense], rel=0.05)
    assert 0.8 < lid[on_dense] < 1.6


def test_lid_of_a_duplicate_is_the_limit_of_a_vanishing_nearest_distance() -> None:
    """Eq. 6 as r_1 → 0 falls towards 0, and the duplicate itself gives exactly that limit.

    Dropping the zero distance instead (the earlier rule) gave ≈ 2.4 here while moving the
    duplicate to 1e-6 gave ≈ 0.5: novelty jumped up as the neighbour got closer.
    """
    rest = [1.0, 1.3, 1.7, 2.0, 2.2, 2.5, 2.9, 3.1, 3.6]
    values = [
        lid_from_distances(np.array([[r1, *rest]]), 10, 128)[0]
        for r1 in (0.5, 1e-2, 1e-6, 1e-12, 1e-100, 0.0)
    ]
    assert all(a > b for a, b in itertools.pairwise(values)), values
    assert values[-2] < 0.1 and values[-1] == 0.0  # log-slow, but towards 0
    dropped = lid_from_distances(np.array([rest]), 10, 128)[0]
    assert dropped > values[0]  # ignoring the duplicate ranked it above a real neighbour
