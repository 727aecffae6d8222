"""The archive index piece by piece: every bound is a lower bound, every measurement exact.

test_fast_paths.py checks the index's answers end to end against ``sequence_novelty``; here
each step of its search is checked on its own against plain int64 arithmetic, on data
built to break it: near-duplicates of long, high-valued sequences (the float32 products
are then huge next to D², so any rounding the wrong way shows), shared prefixes, padding
of either sequence, bytes that change but carry little (left to coarse blocks), and an
archive that grows past every rebuild trigger. No test here measures time.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.algorithm.novelty import sequence_novelty
from common.storage.sequence_index import SequenceIndex, _inflation, _Search, _upper

# --- plain references and data --------------------------------------------------------------


def padded(seq: np.ndarray, steps: int) -> np.ndarray:
    """seq padded with its last state to steps rows, int64."""
    rows = np.concatenate([seq, np.repeat(seq[-1:], steps - len(seq), axis=0)])
    return rows.astype(np.int64)


def squared(query: np.ndarray, entry: np.ndarray) -> int:
    """D² of the padded-sequence distance, in int64."""
    steps = max(len(query), len(entry))
    diff = padded(query, steps) - padded(entry, steps)
    return int(np.sum(diff * diff))


def chunk_parts(query: np.ndarray, entry: np.ndarray, chunk: int) -> np.ndarray:
    """D²'s part in each chunk [c·chunk, (c+1)·chunk) ∩ [0, M), in int64."""
    steps = max(len(query), len(entry))
    diff = padded(query, steps) - padded(entry, steps)
    rows = np.sum(diff * diff, axis=1)
    return np.array([rows[s : s + chunk].sum() for s in range(0, steps, chunk)])


def assert_identical(plain, fast) -> None:
    for a, b in zip(plain, fast, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b), (a, b)


def wiggle(rng: np.random.Generator, seq: np.ndarray, count: int) -> np.ndarray:
    """A copy of seq with count bytes moved by ±1 (kept within 0..255)."""
    out = seq.copy()
    rows = rng.integers(0, len(seq), count)
    cols = rng.integers(0, seq.shape[1], count)
    step = np.where(out[rows, cols] == 255, -1, 1).astype(np.int16)
    out[rows, cols] = (out[rows, cols].astype(np.int16) + step).astype(np.uint8)
    return out


def bright(rng: np.random.Generator, length: int, width: int = 128) -> np.ndarray:
    """A RAM-like BC with high byte values: big sums, so big float32 products."""
    bc = np.repeat(rng.integers(200, 256, (1, width), dtype=np.uint8), length, axis=0)
    slow = rng.choice(width, 40, replace=False)
    walk = np.cumsum(rng.integers(-1, 2, (length, slow.size)), axis=0)
    bc[:, slow] = 230 + np.clip(walk, -25, 25)
    bc[:, slow[:8]] = rng.integers(240, 256, (length, 8))  # a few noisy bytes
    return bc


def near_duplicates(seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Archive and queries: wiggled copies, shared prefixes, cut and extended copies."""
    rng = np.random.default_rng(seed)
    base = bright(rng, 2600)
    other = bright(rng, 2600)
    archive = [wiggle(rng, base, int(rng.integers(0, 40))) for _ in range(12)]
    archive += [np.concatenate([base[:split], other[split:]]) for split in (300, 1200, 2500)]
    archive += [base[:1733].copy(), base[:1].copy(), other.copy()]
    archive += [np.concatenate([base, np.repeat(base[-1:], 400, axis=0)])]  # same, padded
    queries = [base, wiggle(rng, base, 1), wiggle(rng, base, 3)[:2100], archive[13], other[:7]]
    return archive, queries


def index_of(archive: list[np.ndarray], **args) -> SequenceIndex:
    index = SequenceIndex(**args)
    for bc in archive:
        index.add(bc)
    return index


# --- the float32 products ---------------------------------------------------------------------


def test_float32_products_are_rounded_up_to_bounds_of_the_exact_products() -> None:
    rng = np.random.default_rng(0)
    rows = rng.integers(0, 6376, (32, 14_400))  # 25-step sums of bytes, as in the index
    vector = rng.integers(0, 6376, 14_400)
    # Rows whose float32 sums lose the small terms next to a product of 2^24, wherever
    # that product sits in the order of summation.
    rows[:3], vector[:3], vector[-3:] = 1, 4096, 4096
    rows[0, 0] = rows[1, -1] = rows[2, 7000] = 4096
    exact = rows @ vector  # int64: below 2^63
    upper = _upper(rows.astype(np.float32), vector.astype(np.float64))
    assert upper.dtype == np.float64
    assert (upper >= exact).all(), np.flatnonzero(upper < exact)
    assert (upper <= exact * (1.0 + 2e-3)).all()  # and the margin stays small
    assert np.array_equal(_upper(rows.astype(np.float64), vector.astype(np.float64)), exact)


def test_the_rounding_margin_covers_a_sum_that_float32_cannot_hold() -> None:
    # 2^24 + n·1 in float32 rounds to 2^24 after the first term: x̃ = 2^24, x = 2^24 + n.
    terms = 5000
    assert np.float32(2**24) + np.float32(1) == np.float32(2**24)
    rows = np.ones((1, terms), np.float32)
    assert 2**24 * _inflation(rows) >= 2**24 + terms
    assert _inflation(rows.astype(np.float64)) == 1.0


def test_float32_products_run_in_float32_whatever_the_process_allowed(monkeypatch) -> None:
    # With bf16 allowed, torch may round every factor to 8 bits: the margin assumes float32.
    seen, matmul = [], torch.backends.mkldnn.matmul
    real_mv = torch.mv

    def spy(*args):
        seen.append(matmul.fp32_precision)
        return real_mv(*args)

    monkeypatch.setattr(torch, "mv", spy)
    saved = matmul.fp32_precision
    try:
        matmul.fp32_precision = "bf16"
        rows = np.full((2, 8200), 257.0, np.float32)  # 257 is not a bfloat16
        assert (_upper(rows, np.full(8200, 257.0)) >= 8200 * 257**2).all()
        assert seen == ["ieee"] and matmul.fp32_precision == "bf16"
    finally:
        matmul.fp32_precision = saved


# --- each bound, each share, each measurement ---------------------------------------------


CASES = [
    {},
    {"fine_block": 50, "coarse_blocks": 5},
    {"fine_block": 3, "coarse_blocks": 5},
    {"fine_block": 25, "coarse_blocks": 10, "mid_block": 25},
]


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("args", CASES)
def test_every_bound_and_share_is_at_most_the_exact_part(seed: int, args: dict) -> None:
    archive, queries = near_duplicates(seed)
    index = index_of(archive, **args)
    scale, entries = index.coarse_block, np.arange(len(archive))
    for query in queries:
        search = _Search(index, query, len(archive))
        exact = np.array([squared(query, bc) for bc in archive])
        first = search.bounds()
        assert np.array_equal(first, np.floor(first))  # integers
        assert (first <= scale * exact).all(), np.flatnonzero(first > scale * exact)
        for j, bound, shares in search.refine(entries):
            parts = chunk_parts(query, archive[j], index.chunk)
            assert len(shares) == len(parts)
            assert bound == shares.sum() <= scale * exact[j]
            assert (shares <= scale * parts).all(), (j, shares, scale * parts)


@pytest.mark.parametrize("args", CASES[:2])
def test_a_measurement_is_exact_or_stops_only_at_or_above_tau(args: dict) -> None:
    archive, queries = near_duplicates(3)
    index = index_of(archive, **args)
    for query in queries:
        search = _Search(index, query, len(archive))
        for j, _, shares in search.refine(np.arange(len(archive))):
            exact = squared(query, archive[j])
            for tau in (np.inf, exact + 1, exact, max(exact - 1, 0), exact // 2):
                got = search.measure(j, float(tau), shares)
                if got is None:
                    assert exact >= tau
                else:
                    assert got == exact


def test_rows_swapped_within_a_block_have_zero_bounds_but_are_measured() -> None:
    # Block sums cannot see a swap of two rows inside one block, so every bound and every
    # share is 0; the measurement must still add those rows up (they are not the same).
    rng = np.random.default_rng(7)
    base = bright(rng, 1500)
    archive = []
    for t in (20, 520, 1203):  # both rows inside one mid, fine and coarse block
        bc = base.copy()
        bc[[t, t + 1]] = bc[[t + 1, t]]
        archive.append(bc)
    archive += [base[:700].copy(), wiggle(rng, base, 50), base.copy()]
    index = index_of(archive)
    search = _Search(index, base, len(archive))
    assert (search.bounds()[:3] == 0).all()
    for j, _, shares in search.refine(np.arange(3)):
        assert (shares == 0).all()
        assert search.measure(j, np.inf, shares) == squared(base, archive[j]) > 0
        assert search.measure(j, 1.0, shares) in (None, squared(base, archive[j]))
    for k in (1, 2, 4):
        assert_identical(sequence_novelty([base], archive, k), index.novelty([base], k))


@pytest.mark.parametrize("seed", range(3))
def test_near_duplicate_archives_answer_like_the_plain_reference(seed: int) -> None:
    archive, queries = near_duplicates(10 + seed)
    index = index_of(archive)
    for k in (1, 2, 5, 12):
        assert_identical(sequence_novelty(queries, archive, k), index.novelty(queries, k))
        exclude = [0, 13, 3, 13, len(archive) - 1]
        got = index.novelty(queries, k, len(archive) - 2, exclude)
        assert_identical(sequence_novelty(queries, archive[:-2], k, exclude), got)


# --- the layout: fine columns, float types, rebuilds ---------------------------------------


def stepping(rng: np.random.Generator, length: int) -> np.ndarray:
    """Ten noisy bytes that carry the distance, ten that step once, the rest constant."""
    bc = np.full((length, 64), 17, np.uint8)
    bc[:, :10] = rng.integers(0, 256, (length, 10))
    bc[int(rng.integers(length)) :, 10:20] += 1
    return bc


def test_bytes_that_carry_little_get_coarse_blocks_and_answers_stay_exact() -> None:
    rng = np.random.default_rng(4)
    archive = [stepping(rng, int(rng.integers(200, 900))) for _ in range(30)]
    queries = [stepping(rng, 600), archive[5], stepping(rng, 3)]
    queries.append(queries[0].copy())
    queries[-1][:, 40] = np.arange(600) % 7  # changes where no entry does
    index = index_of(archive)
    got = index.novelty(queries, 4)
    columns, changing = index._columns, index._changing
    assert columns[:10].all() and not columns[20:].any()
    assert columns.sum() < changing.sum() == 20
    assert_identical(sequence_novelty(queries, archive, 4), got)


@pytest.mark.parametrize("form", ["final vector", "one row", "constant rows", "all changing"])
def test_bcs_with_no_or_only_changing_columns_answer_like_the_plain_reference(form: str) -> None:
    """``ram-final`` BCs (a (d,) vector) and sequences constant in time have no column that
    changes, so no fine columns; two changing bytes wide, every column is a fine one."""
    rng = np.random.default_rng(8)

    def draw() -> np.ndarray:
        if form == "final vector":
            return rng.integers(0, 256, 128, dtype=np.uint8)
        if form == "one row":
            return rng.integers(0, 256, (1, 128), dtype=np.uint8)
        if form == "constant rows":
            return np.repeat(rng.integers(0, 256, (1, 16), dtype=np.uint8), 300, axis=0)
        return rng.integers(0, 256, (int(rng.integers(100, 400)), 2), dtype=np.uint8)

    archive, queries = [draw() for _ in range(20)], [draw() for _ in range(3)]
    index = index_of(archive)
    got = index.novelty(queries, 5)
    assert index._columns.all() if form == "all changing" else not index._columns.any()
    assert_identical(sequence_novelty(queries, archive, 5), got)
    exclude = [2, -1, 19]
    assert_identical(
        sequence_novelty(queries, archive, 5, exclude), index.novelty(queries, 5, None, exclude)
    )


def test_long_rows_fall_back_to_exact_float64_products() -> None:
    rng = np.random.default_rng(5)
    archive = [rng.integers(0, 256, (3000, 128), dtype=np.uint8) for _ in range(4)]
    archive += [wiggle(rng, archive[0], 5), archive[1][:2000].copy()]
    queries = [wiggle(rng, archive[0], 2), archive[1][:2500].copy()]
    index = index_of(archive, fine_block=1, coarse_blocks=5)
    assert_identical(sequence_novelty(queries, archive, 3), index.novelty(queries, 3))
    assert index._fine.dtype == np.float64
    short = [bc[:300] for bc in archive]
    index = index_of(short, fine_block=1, coarse_blocks=5)
    assert_identical(sequence_novelty(short[:2], short, 3), index.novelty(short[:2], 3))
    assert index._fine.dtype == np.float32


def test_a_growing_archive_is_rebuilt_and_stays_exact() -> None:
    rng = np.random.default_rng(6)
    base = bright(rng, 1600)
    stages = [
        [wiggle(rng, base[:200], 3) for _ in range(3)],  # short: P = 250 steps
        [wiggle(rng, base[:1100], 3) for _ in range(2)],  # longer: P grows
        [np.concatenate([base[:900], base[:700, ::-1]])],  # new changing bytes
        [wiggle(rng, base[: int(n)], 2) for n in rng.integers(1, 1600, 9)],  # doubles
    ]
    queries = [base[:1000], wiggle(rng, base[:150], 1), base[:1].copy()]
    index, archive, layouts = SequenceIndex(), [], []
    for stage in stages:
        for bc in stage:
            index.add(bc)
            archive.append(bc)
        for k in (1, 3):
            assert_identical(sequence_novelty(queries, archive, k), index.novelty(queries, k))
        layouts.append((index._blocks, int(index._seen.sum()), index._chosen_at))
        for size in (1, len(archive) - 1):  # snapshots after the rebuild
            exclude = [0, size - 1, 0]
            got = index.novelty(queries, 2, size, exclude)
            assert_identical(sequence_novelty(queries, archive[:size], 2, exclude), got)
    blocks, seen, chosen = zip(*layouts, strict=True)
    assert blocks[1] > blocks[0]  # the padded length grew
    assert seen[2] > seen[1]  # so did the changing columns
    assert chosen[3] > chosen[2]  # and the archive doubled
