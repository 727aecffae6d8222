"""The archive's exact pruned k-nearest search over uint8 (RAM) BC sequences (eqs. 5–6).

KNN (eq. 5) and LID (eq. 6) need only the k smallest padded-sequence distances from a query
BC to the archive (``common.novelty.sequence_distance``). ``SequenceIndex`` finds them with
lower bounds of the squared distance and computes exact distances only for the entries the
bounds cannot rule out, so its k distances, hence KNN and LID, are the plain reference's bit
for bit (the bounds and why they hold are in its docstring; ``_Search`` is one query).
"""

from __future__ import annotations

import contextlib
import heapq
import math
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch

from common.algorithm.novelty import as_sequence, check_k, sequence_novelty_from_distances
from common.threads import one_torch_thread

__all__ = ["SequenceIndex"]


FINE_BLOCK = 25
"""Steps per fine block of the first bound, for the fine columns (see SELECTED_GAIN)."""

COARSE_BLOCKS = 10
"""Fine blocks per coarse block, for the other columns."""

MID_BLOCK = 10
"""Steps per block of the second bound (fine columns), taken only for the entries the
first bound cannot rule out (the largest divisor of the coarse block up to this)."""

MID_BATCH = 8
"""Entries whose second bound is computed together (fewer, larger array operations)."""

EXACT_CHUNK = 500
"""Steps an exact distance adds up at a time before it checks its bound (rounded to whole
coarse blocks)."""

SELECTED_GAIN = 0.99
"""Share of what fine blocks add to the bound (over sampled pairs) that the fine and mid
columns must carry; the other columns take coarse blocks."""

GAIN_PAIRS = 64
"""Random pairs of entries that the choice of fine columns is made on."""

_UNIT = 2.0**-24
"""The unit roundoff u of float32."""


class SequenceIndex:
    """Integer BC sequences plus the summaries an exact pruned k-nearest search needs.

    For sequences padded with their last state, x̃_t = x_min(t, T−1), the plain distance is
    D(q, a)² = Σ_{t<M} ‖q̃_t − ã_t‖² with M = max(T_q, T_a). Over P = n·L steps (n blocks of
    L) the sum only grows by (P − M)·‖q_last − a_last‖², since both sequences sit on their
    last state past M; and within a block, Cauchy–Schwarz gives Σ_{t∈B} v_t² ≥ (Σ_{t∈B}
    v_t)² / L for each BC column. With the block sums S(x)_B = Σ_{t∈B} x̃_t,

        D² ≥ Σ_columns Σ_B (S(q)_B − S(a)_B)² / L_column − (P − M)·‖q_last − a_last‖²,

    where each column may use its own block length. Scaled by the coarse block length
    (250) every term is an integer, below 2^53 for BCs up to 10^6 steps. The search takes
    three steps, each only for the entries the step before cannot rule out:

    1. first bound, every entry, two matrix-vector products: fine blocks (25 steps) for
       the fine columns, coarse ones (250) for the rest. The fine columns are the bytes
       that change and carry nearly all that fine blocks add to the bound on a sample of
       entry pairs (``choose_columns``; about 40 of Frostbite's 128 RAM bytes); a column
       constant within every sequence loses nothing with coarse blocks. Both products
       run in float32 (half the bytes of float64 to stream) on exact integers ≥ 0; each
       is rounded up by its worst-case error (``_upper``), and each squared difference
       rounded down (``_floor``): still a lower bound, and an integer;
    2. second bound, per entry on demand: the fine columns over mid blocks of 10 steps
       (their sums kept per entry in float32, rounded the same safe way), the others as
       in step 1, split per chunk of the exact distance (``_Search.refine``);
    3. exact D² in integer-valued float arithmetic, chunk by chunk, largest share of the
       second bound first, stopping once the exact part plus the rest's shares reach τ; a
       chunk whose share is 0 is first compared byte for byte (related BCs share long
       prefixes), and one that is the same adds exactly 0.

    Entries go best-first: the lowest pending bound (first or second) is refined next, so
    an entry is measured only when its second bound is the lowest of all that is left, and
    the search stops when that lowest bound reaches τ, the k-th smallest exact D² so far.
    Every entry left out is then at least τ away, so the k smallest distances, hence KNN
    and LID, are the plain reference's bit for bit.
    """

    def __init__(
        self,
        fine_block: int = FINE_BLOCK,
        coarse_blocks: int = COARSE_BLOCKS,
        mid_block: int = MID_BLOCK,
    ) -> None:
        self.fine_block, self.coarse_blocks = fine_block, coarse_blocks
        self.coarse_block = fine_block * coarse_blocks
        self.mid_block = math.gcd(self.coarse_block, mid_block)
        self.chunk = self.coarse_block * max(1, EXACT_CHUNK // self.coarse_block)
        self.bcs: list[np.ndarray] = []
        self._lengths: list[int] = []
        self._last: list[np.ndarray] = []  # per entry: its last state, float64
        self._norms: list[np.ndarray] = []  # per entry: Σ_{s<t} ‖a_s‖² for t = 0..T
        self._changing = np.zeros(0, bool)  # columns that change within some entry
        self._longest = 0  # steps of the longest entry
        # The layout of everything below, chosen at each rebuild (``summaries``):
        self._columns = np.zeros(0, bool)  # the fine (and mid) columns
        self._seen = np.zeros(0, bool)  # the changing columns then
        self._chosen_at = 0  # the entries then
        self._blocks = 0  # fine blocks in the dense summaries (a multiple of coarse_blocks)
        self._rows = 0  # entries written into the summaries
        self._mid: list[tuple[np.ndarray, np.ndarray]] = []  # per entry: ``_mid_sums``
        self._fine = np.zeros((0, 0), np.float32)  # fine columns: padded fine block sums
        self._coarse = np.zeros((0, 0), np.float32)  # the others: padded coarse block sums
        self._fine_squares = np.zeros(0)  # per entry: ‖its fine row‖², exact
        self._coarse_squares = np.zeros(0)
        self._last_rows = np.zeros((0, 0))  # every entry's last state
        self._last_squares = np.zeros(0)  # ‖a_last‖²
        self._length_rows = np.zeros(0, np.int64)  # T_a
        self._buffer = np.zeros((0, 0), np.float32)  # rows of an entry being measured

    def __len__(self) -> int:
        return len(self.bcs)

    @staticmethod
    def supports(bc: np.ndarray) -> bool:
        """True for the uint8 BCs this index computes with exact integer arithmetic."""
        return np.asarray(bc).dtype == np.uint8

    def add(self, bc: np.ndarray) -> None:
        """Append one uint8 BC (a (T, d) sequence or a (d,) vector)."""
        seq = as_sequence(bc)
        if not self.supports(seq):
            raise ValueError(f"SequenceIndex holds uint8 BCs, got {seq.dtype}")
        if not seq.flags.writeable:  # torch reads it through a tensor, which wants writable
            seq = seq.copy()
        if self.bcs and seq.shape[1] != self.bcs[0].shape[1]:
            raise ValueError(f"BC widths differ: {seq.shape[1]} vs {self.bcs[0].shape[1]}")
        if not self.bcs:
            self._changing = np.zeros(seq.shape[1], bool)
        self._changing |= (seq != seq[:1]).any(axis=0)
        self.bcs.append(seq)
        self._lengths.append(seq.shape[0])
        self._last.append(seq[-1].astype(np.float64))
        self._norms.append(_prefix_norms(seq))
        self._longest = max(self._longest, seq.shape[0])

    def _blocks_for(self, length: int) -> int:
        """Fine blocks covering length steps, rounded up to whole coarse blocks."""
        return -(-length // self.coarse_block) * self.coarse_blocks

    def _mid_sums(self, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The entry's own coarse blocks of mid block sums (fine columns, last padded).

        One row per coarse block: its mid block sums side by side, float32 (integers up to
        255·mid, exact; float64 for very wide rows, ``_float_type``); and, per row,
        Σ ‖S_b‖² in float64 (exact integers).
        """
        coarse = -(-seq.shape[0] // self.coarse_block)
        mids = coarse * (self.coarse_block // self.mid_block)
        sums = _padded_block_sums(seq[:, self._columns], self.mid_block, mids)
        rows = sums.reshape(coarse, mids // coarse * sums.shape[1])  # no -1: 0 columns
        return rows.astype(_float_type(rows.shape[1])), np.einsum("ij,ij->i", rows, rows)

    def split(self, seq: np.ndarray, blocks: int) -> tuple[np.ndarray, np.ndarray]:
        """(fine sums of the fine columns, coarse sums of the others) of the padded
        sequence over blocks fine blocks, both flat, float64."""
        return self.split_sums(_padded_block_sums(seq, self.fine_block, blocks))

    def split_sums(self, sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``split`` from the fine block sums (blocks, width) of the padded sequence."""
        fine = sums[:, self._columns]
        other = sums[:, ~self._columns]
        blocks = sums.shape[0] // self.coarse_blocks
        coarse = other.reshape(blocks, self.coarse_blocks, other.shape[1]).sum(axis=1)
        return fine.reshape(-1), coarse.reshape(-1)

    def choose_columns(self) -> np.ndarray:
        """The changing columns that carry nearly all that fine blocks add to the bound.

        Only speed depends on this choice: a column left to coarse blocks still has a
        valid (Cauchy–Schwarz) bound, exact when it is constant in both sequences. The
        gain of a column is Σ_B ΔS_B²/L_fine − Σ_C ΔS_C²/L_coarse over GAIN_PAIRS random
        (fixed-seed) pairs of entries; the columns with the largest gains that make up
        SELECTED_GAIN of the total are chosen.
        """
        gain = np.zeros(self.bcs[0].shape[1])
        count = len(self.bcs)
        shape = (GAIN_PAIRS, 2) if count > 1 else (0, 2)
        pairs = np.random.default_rng(0).integers(0, count, shape)
        for i, j in pairs:
            blocks = self._blocks_for(max(self._lengths[i], self._lengths[j]))
            diff = _padded_block_sums(self.bcs[i], self.fine_block, blocks)
            diff -= _padded_block_sums(self.bcs[j], self.fine_block, blocks)
            coarse = diff.reshape(blocks // self.coarse_blocks, self.coarse_blocks, -1).sum(1)
            gain += np.einsum("bc,bc->c", diff, diff) / self.fine_block
            gain -= np.einsum("bc,bc->c", coarse, coarse) / self.coarse_block
        gain = np.where(self._changing, np.maximum(gain, 0.0), 0.0)
        if gain.sum() <= 0.0:
            return self._changing.copy()
        order = np.argsort(-gain, kind="stable")
        total = np.cumsum(gain[order])
        chosen = np.zeros(gain.size, bool)
        chosen[order[: int(np.searchsorted(total, SELECTED_GAIN * total[-1])) + 1]] = True
        return chosen & self._changing

    def summaries(self, blocks: int) -> None:
        """Bring the summaries to blocks fine blocks and every entry.

        They are rebuilt from the BCs, with the columns chosen again, when the padded
        length grows, when a column starts changing (at most d times), or when the
        archive has doubled since the last choice; else new entries are appended. They
        are float32 (exact: integers below 2^24) unless a row is so long that float32's
        rounding margin would be large (``_float_type``).
        """
        width = self.bcs[0].shape[1]
        if (
            blocks > self._blocks
            or (self._changing & ~self._seen).any()
            or len(self.bcs) >= 2 * self._chosen_at
        ):
            self._columns, self._seen = self.choose_columns(), self._changing.copy()
            self._chosen_at, self._blocks, self._rows, self._mid = len(self.bcs), blocks, 0, []
            fine, coarse = self.split(self.bcs[0][:1], blocks)
            dtype = _float_type(fine.size)
            capacity = max(2 * len(self.bcs), 16)
            self._fine = np.zeros((capacity, fine.size), dtype)
            self._coarse = np.zeros((capacity, coarse.size), _float_type(coarse.size))
            self._fine_squares, self._coarse_squares = np.zeros(capacity), np.zeros(capacity)
            self._last_rows = np.zeros((capacity, width))
            self._last_squares = np.zeros(capacity)
            self._length_rows = np.zeros(capacity, np.int64)
        if len(self.bcs) > self._fine.shape[0]:
            for name in (
                "_fine",
                "_coarse",
                "_fine_squares",
                "_coarse_squares",
                "_last_rows",
                "_last_squares",
                "_length_rows",
            ):
                old = getattr(self, name)
                grown = np.zeros((2 * len(self.bcs), *old.shape[1:]), old.dtype)
                grown[: self._rows] = old[: self._rows]
                setattr(self, name, grown)
        for row in range(self._rows, len(self.bcs)):
            fine, coarse = self.split(self.bcs[row], self._blocks)
            self._fine[row], self._coarse[row] = fine, coarse
            self._fine_squares[row] = np.einsum("i,i->", fine, fine)  # no BLAS threads
            self._coarse_squares[row] = np.einsum("i,i->", coarse, coarse)
            self._last_rows[row] = self._last[row]
            self._last_squares[row] = self._last[row] @ self._last[row]
            self._length_rows[row] = self._lengths[row]
            self._mid.append(self._mid_sums(self.bcs[row]))
        self._rows = len(self.bcs)

    def buffer(self, rows: int) -> np.ndarray:
        """A float32 scratch of rows BC rows, kept between queries (no fresh pages)."""
        if len(self._buffer) < rows:
            self._buffer = np.empty((rows, self.bcs[0].shape[1]), np.float32)
        return self._buffer[:rows]

    def nearest(
        self, query: np.ndarray, k: int, size: int, exclude: int | None = None
    ) -> np.ndarray:
        """Distances to the first size entries: exact for the k nearest, +inf where pruned."""
        check_k(k)
        out = np.full(size, np.inf)
        if size == 0:
            return out
        with one_torch_thread():
            exact = _Search(self, as_sequence(query), size).run(k, exclude)
        for j, squared in exact.items():
            out[j] = np.sqrt(np.float64(squared))
        return out

    def novelty(
        self,
        queries: Sequence[np.ndarray],
        k: int,
        size: int | None = None,
        exclude: Sequence[int] | None = None,
        clip: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """KNN and LID of each query against the first size entries: ``sequence_novelty``."""
        check_k(k)
        size = len(self.bcs) if size is None else size
        skip = list(exclude or ())
        dist = np.full((len(queries), size), np.inf)
        for row, query in enumerate(queries):
            left_out = skip[row] if row < len(skip) and 0 <= skip[row] < size else None
            dist[row] = self.nearest(query, k, size, left_out)
        return sequence_novelty_from_distances(queries, dist, k, clip)


class _Search:
    """One query's pruned k-nearest search over the first size entries of a SequenceIndex.

    Bounds are kept multiplied by the coarse block length, so that they are integers.
    """

    def __init__(self, index: SequenceIndex, seq: np.ndarray, size: int) -> None:
        width = index.bcs[0].shape[1]
        if seq.dtype != np.uint8 or seq.shape[1] != width:
            raise ValueError(
                f"query must be a uint8 BC of width {width}, got {seq.dtype} {seq.shape}"
            )
        self.index, self.size, self.seq = index, size, seq
        longest = max(index._longest, len(seq))
        index.summaries(max(index._blocks, index._blocks_for(longest)))
        self.steps = index._blocks * index.fine_block  # P: every block sum covers P steps
        self.query32 = np.empty((self.steps, width), np.float32)  # padded, exact
        self.query32[: len(seq)] = seq
        self.query32[len(seq) :] = seq[-1]
        self.base_sums = np.zeros((0, width), np.float32)  # see ``block_sums``
        self.own_fine, self.own_coarse = index.split_sums(self.block_sums(index.fine_block))
        q_last = seq[-1].astype(np.float64)
        self.q_last_norm = float(q_last @ q_last)
        cross = np.einsum("ij,j->i", index._last_rows[:size], q_last)  # one thread
        self.gap = self.q_last_norm + index._last_squares[:size] - 2.0 * cross
        self.longest = np.maximum(index._length_rows[:size], len(seq))
        self.padding = index.coarse_block * (self.steps - self.longest) * self.gap
        self.query_norms = _prefix_norms(seq, self.query32[: len(seq)])
        self.block_starts = np.arange(0, self.steps, index.coarse_block)  # coarse blocks
        self.block_ends = self.block_starts + index.coarse_block
        self.mid_rows = self.mid_squares = self.mid_block_sums = np.zeros((0, 0))

    def bounds(self) -> np.ndarray:
        """coarse block × the first lower bound of D² for every entry (exact integers)."""
        index, rows = self.index, slice(0, self.size)
        fine = _squared_differences(
            index._fine[rows], self.own_fine, index._fine_squares[rows], _upper
        )
        coarse = _squared_differences(
            index._coarse[rows], self.own_coarse, index._coarse_squares[rows], _upper
        )
        return index.coarse_blocks * fine + coarse - self.padding

    def run(self, k: int, exclude: int | None) -> dict[int, float]:
        """Exact D² of (at least) the k nearest allowed entries, by entry index.

        Best-first over two kinds of pending entries: those with only their first bound
        (in sorted order) and those with their second (a heap). The lowest is refined: a
        first bound is replaced by the second (a few entries at a time, in first-bound
        order), a second by the exact D², or dropped when the measurement shows D² ≥ τ.
        It stops once the lowest bound left reaches τ.
        """
        first = self.bounds()
        allowed = np.ones(self.size, bool)
        if exclude is not None:
            allowed[exclude] = False
        order = np.argsort(first, kind="stable")
        order = order[allowed[order]]
        first = first[order].tolist()
        scale = self.index.coarse_block
        exact: dict[int, float] = {}
        nearest: list[float] = []  # the k smallest exact D², negated: a max-heap
        tau = np.inf
        pending: list[tuple[float, int]] = []
        shares: dict[int, np.ndarray] = {}
        position = 0
        while True:
            low = first[position] if position < len(first) else np.inf
            if min(low, pending[0][0] if pending else np.inf) >= scale * tau:
                break
            if not pending or low <= pending[0][0]:
                batch = position + 1
                while batch < min(len(first), position + MID_BATCH) and first[batch] < scale * tau:
                    batch += 1
                for j, bound, share in self.refine(order[position:batch]):
                    heapq.heappush(pending, (bound, j))
                    shares[j] = share
                position = batch
                continue
            j = heapq.heappop(pending)[1]
            squared = self.measure(j, tau, shares.pop(j))
            if squared is None:
                continue
            exact[j] = squared
            heapq.heappush(nearest, -squared)
            if len(nearest) > k:
                heapq.heappop(nearest)
            if len(nearest) == k:
                tau = -nearest[0]
        return exact

    def refine(self, entries: np.ndarray) -> list[tuple[int, float, np.ndarray]]:
        """(j, second bound, its shares per chunk of [0, M)) for each entry, scaled like
        ``bounds``.

        Per coarse block: (coarse / mid) × E_B, + ‖ΔS‖² of the other columns (exact, as in
        ``bounds``), − coarse × (its steps past M) × ‖Δlast‖², where E_B ≤ Σ over its mid
        blocks b of ‖S(q)_b − S(a)_b‖² (fine columns; see ``mid_terms``). Past M both
        sequences sit on their last state, so a block's exact part is its padded exact
        part less exactly the last term, and Cauchy–Schwarz bounds the padded part: each
        share is at most its chunk's exact part. Blocks wholly past M add exactly 0 (every
        term is then the same exact integer), and the shares add up to the second bound.
        """
        index = self.index
        scale, blocks = index.coarse_block, self.block_starts.size
        other = index._coarse[entries] - self.own_coarse
        other = other.reshape(len(entries), blocks, other.shape[1] // blocks)
        longest = self.longest[entries]
        past = np.maximum(self.block_ends - np.maximum(self.block_starts, longest[:, None]), 0)
        per_block = (scale // index.mid_block) * self.mid_terms(entries)
        per_block += np.einsum("ebc,ebc->eb", other, other)
        per_block -= (scale * self.gap[entries])[:, None] * past
        per_chunk = index.chunk // scale
        chunks = -(-blocks // per_chunk)
        grid = np.zeros((len(entries), chunks * per_chunk))
        grid[:, :blocks] = per_block
        grid = grid.reshape(len(entries), chunks, per_chunk).sum(axis=2)
        out = []
        for j, row, steps in zip(entries.tolist(), grid, longest.tolist(), strict=True):
            used = -(-steps // index.chunk)
            share = row[:used].copy()
            share[-1] += row[used:].sum()  # exactly 0: chunks wholly past M
            out.append((j, float(share.sum()), share))
        return out

    def mid_terms(self, entries: np.ndarray) -> np.ndarray:
        """E_B per entry and coarse block B: integers ≤ Σ_{b∈B} ‖S(q)_b − S(a)_b‖².

        The sum is Q_B + A_B − 2 X_B with Q_B = Σ‖S(q)_b‖², A_B = Σ‖S(a)_b‖² (exact, kept)
        and X_B = Σ S(q)_b·S(a)_b. Past the entry's own blocks S(a)_b = mid·a_last, so X_B
        is an exact float64 product of integers; over its own blocks it is a float32 dot
        product, rounded up (``_inflation``), and the difference rounded down (``_floor``).
        """
        index, single = self.index, self.mid_query()
        own = np.zeros((len(entries), self.block_starts.size))
        own_squares = np.zeros_like(own)
        mine = np.zeros(own.shape, bool)
        for row, j in enumerate(entries.tolist()):
            sums, squares = index._mid[j]
            own[row, : len(sums)] = np.einsum("ij,ij->i", sums, single[: len(sums)])
            own_squares[row, : len(sums)] = squares
            mine[row, : len(sums)] = True
        mid = index.mid_block
        lasts = index._last_rows[entries][:, index._columns]
        tail_cross = mid * np.einsum("ec,bc->eb", lasts, self.mid_block_sums)
        tail_squares = (index.coarse_block // mid) * mid**2 * np.einsum("ec,ec->e", lasts, lasts)
        cross = np.where(mine, own * _inflation(single), tail_cross)
        squares = np.where(mine, own_squares, tail_squares[:, None])
        return _floor(self.mid_squares + squares - 2.0 * cross)

    def mid_query(self) -> np.ndarray:
        """The padded query's mid block sums (fine columns) as float32 rows, one per
        coarse block; on first use also Σ‖S(q)_b‖² and Σ S(q)_b per coarse block."""
        if self.mid_rows.size:
            return self.mid_rows
        index = self.index
        sums = self.block_sums(index.mid_block)[:, index._columns]
        coarse, per_coarse = self.block_starts.size, sums.shape[0] // self.block_starts.size
        rows = sums.reshape(coarse, per_coarse * sums.shape[1])  # no -1: there may be 0 columns
        self.mid_rows = rows.astype(_float_type(rows.shape[1]))
        self.mid_squares = np.einsum("ij,ij->i", rows, rows)
        self.mid_block_sums = sums.reshape(coarse, per_coarse, sums.shape[1]).sum(1)
        return self.mid_rows

    def measure(self, j: int, tau: float, shares: np.ndarray) -> float | None:
        """Exact D²(query, entry j), or None once a lower bound shows D² ≥ τ.

        Per chunk, D² gains Σ‖q̃_t‖² + Σ‖ã_t‖² − 2 Σ q̃_t·ã_t. The products of bytes and each
        row's sum of them (≤ d·255² < 2^24 for d ≤ 258) are integers that float32 holds
        exactly; the norms are prefix sums; everything adds up in float64, exactly. Chunks
        go in order of their share of the second bound, largest first, and after each one
        the exact part so far plus the shares of the chunks left is a lower bound of D².
        """
        entry, steps = self.index.bcs[j], int(self.longest[j])
        if entry.shape[1] * 255**2 >= 2**24:  # too wide for exact float32 rows
            return float(_int64_squared_distance(self.seq, entry, steps))
        scale, chunk = self.index.coarse_block, self.index.chunk
        order = np.argsort(-shares, kind="stable").tolist()
        rest, total = float(shares.sum()), 0.0
        for number, c in enumerate(order):
            start, stop = c * chunk, min(steps, (c + 1) * chunk)
            if shares[c] != 0.0 or not self.same_rows(entry, start, stop):
                total += self.exact_part(j, start, stop)
            rest -= float(shares[c])
            if number < len(order) - 1 and scale * total + rest >= scale * tau:
                return None
        return total

    def same_rows(self, entry: np.ndarray, start: int, stop: int) -> bool:
        """True if the query's and the entry's own rows [start, stop) are the same bytes
        (then that part of D² is exactly 0). Tried only where the second bound's share is
        0, which it is on such rows: archives of related BCs share long prefixes."""
        if stop > min(len(entry), len(self.seq)):
            return False
        return np.array_equal(entry[start:stop], self.seq[start:stop])

    def exact_part(self, j: int, start: int, stop: int) -> float:
        """Σ_{start≤t<stop} ‖q̃_t − ã_t‖² for entry j, exact (see ``measure``)."""
        entry, index = self.index.bcs[j], self.index
        rows = index.buffer(stop - start)
        real = min(max(len(entry) - start, 0), stop - start)
        if real:
            np.copyto(rows[:real], entry[start : start + real])
        if real < len(rows):
            rows[real:] = entry[-1]
        products = np.einsum("td,td->t", rows, self.query32[start:stop])
        own = _span_norm(index._norms[j], float(index._last_squares[j]), start, stop)
        own += _span_norm(self.query_norms, self.q_last_norm, start, stop)
        return own - 2.0 * float(products.sum(dtype=np.float64))

    def block_sums(self, step: int) -> np.ndarray:
        """The padded query's block sums over blocks of step steps (a multiple of the
        fine and mid blocks' gcd g, and a divisor of P), as float64.

        The rows are summed once over blocks of g steps, then those sums over step / g;
        in float32 when exact (integers up to 255·step < 2^24), else float64.
        """
        index, width = self.index, self.query32.shape[1]
        base = math.gcd(index.fine_block, index.mid_block)
        dtype = np.float32 if 255 * max(step, base) < 2**24 else np.float64
        if self.base_sums.dtype != dtype or not self.base_sums.size:
            rows = self.query32.reshape(-1, base, width)
            self.base_sums = rows.sum(axis=1, dtype=dtype)
        sums = self.base_sums.reshape(-1, step // base, width).sum(axis=1, dtype=dtype)
        return sums.astype(np.float64)


def _float_type(terms: int) -> type:
    """float32 for dot products of terms integers ≥ 0 below 2^24 when its rounding margin
    (``_inflation``) stays under ~2%, else float64 (exact: products and sums below 2^53)."""
    return np.float32 if terms * _UNIT <= 2**-6 else np.float64


def _inflation(rows: np.ndarray) -> float:
    """A factor c with fl(c·x̃) ≥ x for x̃ the computed value of a dot product x of n terms
    ≥ 0 along the last axis of rows (1 for float64, where the dot products are exact).

    In float32, whatever the order of evaluation (FMA or not), |x̃ − x| ≤ γ_n·x with
    γ_n = nu/(1 − nu), u = 2^-24 (Higham, Accuracy and Stability of Numerical Algorithms,
    eq. 3.5), so x ≤ x̃/(1 − γ_n) = x̃·(1 + nu/(1 − 2nu)). The factor adds a quarter of that
    again, far more than the float64 roundings of c and of c·x̃ (≤ 2^-52 relative each).
    """
    if rows.dtype == np.float64:
        return 1.0
    nu = rows.shape[-1] * _UNIT
    return 1.0 + 1.25 * nu / (1.0 - 2.0 * nu)


def _upper(matrix: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """matrix @ vector exactly when float64, else an upper bound (``_inflation``), float64.

    Both hold integers ≥ 0 below 2^24 (float32) or with products and sums below 2^53
    (float64, exact whatever the order).
    """
    with _ieee_products():
        product = torch.mv(
            torch.from_numpy(matrix), torch.from_numpy(vector.astype(matrix.dtype))
        ).numpy()
    return product.astype(np.float64) * _inflation(matrix)


@contextlib.contextmanager
def _ieee_products() -> Iterator[None]:
    """Run float32 products in IEEE float32, whatever precision the process allowed.

    torch may compute float32 matrix products through bfloat16 on this CPU (oneDNN) once
    ``torch.set_float32_matmul_precision`` or ``torch.backends.mkldnn.matmul.fp32_precision``
    allows it; ``_inflation``'s error bound holds only for float32 arithmetic.
    """
    matmul = torch.backends.mkldnn.matmul  # type: ignore[attr-defined]  # not in torch's stubs
    saved = matmul.fp32_precision
    matmul.fp32_precision = "ieee"
    try:
        yield
    finally:
        matmul.fp32_precision = saved


def _floor(values: np.ndarray) -> np.ndarray:
    """Integers ≤ the real values whose float64 roundings these are, and ≥ 0.

    Each value is the float64 result v of Q − 2·X_up with Q an exact integer below 2^53 and
    X_up at least the true X, so the real Q − 2·X_up is ≤ the integer Q − 2X (≥ 0, a sum of
    squares) and within 1/2 of v: ⌊v⌋ ≤ Q − 2X.
    """
    return np.maximum(np.floor(values), 0.0)


def _squared_differences(
    dense: np.ndarray, own: np.ndarray, squares: np.ndarray, cross: Callable
) -> np.ndarray:
    """‖own‖² + ‖row‖² − 2 row·own for every dense row, rounded down to an integer."""
    return _floor(float(np.einsum("i,i->", own, own)) + squares - 2.0 * cross(dense, own))


def _padded_block_sums(seq: np.ndarray, step: int, blocks: int) -> np.ndarray:
    """Block sums (blocks, width) of seq padded with its last state to blocks·step, float64."""
    length, width = seq.shape
    full = min(length // step, blocks)
    sums = np.empty((blocks, width), dtype=np.float64)
    if full:  # float64 sums of bytes: exact integers
        whole = seq[: full * step].reshape(full, step, width)
        np.add.reduce(whole, axis=1, dtype=np.float64, out=sums[:full])
    if full < blocks:
        last = seq[-1].astype(np.float64)
        rest = np.add.reduce(seq[full * step :], axis=0, dtype=np.float64)
        sums[full] = rest + ((full + 1) * step - length) * last
        sums[full + 1 :] = step * last
    return sums


def _span_norm(norms: np.ndarray, last_norm: float, start: int, stop: int) -> float:
    """Σ_{start≤t<stop} ‖x̃_t‖² of a last-state-padded sequence from its prefix norms."""
    length = len(norms) - 1
    own = float(norms[min(stop, length)] - norms[min(start, length)])
    return own + last_norm * max(stop - max(start, length), 0)


def _prefix_norms(seq: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Σ_{s<t} ‖x_s‖² for t = 0..T, exact (float64 holds these integers); rows: seq as
    float32, if at hand.

    A row's norm is summed in float32 when it is exactly representable (d·255² < 2^24:
    every partial sum is an integer below 2^24), else in int64.
    """
    if seq.shape[1] * 255**2 < 2**24:
        rows = seq.astype(np.float32) if rows is None else rows
        squares = np.einsum("td,td->t", rows, rows).astype(np.float64)
    else:
        wide = seq.astype(np.int64)
        squares = np.einsum("td,td->t", wide, wide).astype(np.float64)
    return np.concatenate([[0.0], np.cumsum(squares)])


def _int64_squared_distance(query: np.ndarray, entry: np.ndarray, steps: int) -> int:
    """D² in int64 for BCs too wide for the float32 rows (both unpadded, uint8)."""

    def padded(x: np.ndarray) -> np.ndarray:
        rows = np.concatenate([x, np.repeat(x[-1:], steps - x.shape[0], axis=0)])
        return rows.astype(np.int64)

    diff = padded(query) - padded(entry)
    return int(np.sum(diff * diff))
