"""Novelty of behaviour characterisations (BCs) against an archive: KNN (eq. 5) and LID (eq. 6).

Every novelty here is a function of the distances from a query BC to its k nearest archive
BCs, so the module has two layers: distance matrices (Euclidean for fixed-width BCs, the
padded-sequence distance of the published NSR-ES code for RAM sequences) and the two
estimators on top of them.

Degenerate cases, chosen so that no NaN or inf ever escapes:

* archive smaller than k: the estimate uses all archive BCs (k' = m);
* empty archive (or every entry excluded): novelty 0 for KNN and LID;
* zero distances (duplicate BCs, common in Atari when an agent dies at once): KNN counts
  them as they are. LID drops them, because a duplicate carries no scale information
  (log 0 is -inf); if every neighbour is a duplicate, LID is 0: the query sits on a point;
* all k positive distances equal (including k' = 1): the MLE diverges, so LID takes its
  upper bound, the dimension d of the BC space; every LID is clipped to [0, d].

``sequence_distance`` is the plain reference. ``SequenceIndex`` is the archive's fast path
for integer (RAM) sequences, exact by construction: it finds each query's k nearest with a
lower bound and computes exact distances only for the entries the bound cannot rule out,
then hands the same k smallest distances to the same estimators (details in its docstring).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from common.policy import one_torch_thread
from common.shaping import centered_ranks

__all__ = [
    "SequenceIndex",
    "as_sequence",
    "euclidean_distances",
    "hybrid_novelty",
    "knn_from_distances",
    "knn_novelty",
    "lid_from_distances",
    "lid_novelty",
    "sequence_distance",
    "sequence_distance_matrix",
    "sequence_novelty",
    "sequence_novelty_from_distances",
]


def _check_matrix(name: str, x: np.ndarray) -> np.ndarray:
    """Return x as a finite 2-D float64 array or raise ValueError naming it."""
    arr = np.asarray(x)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array (one BC per row), got shape {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _check_k(k: int) -> int:
    """Validate the neighbourhood size."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    return int(k)


def euclidean_distances(queries: np.ndarray, archive: np.ndarray) -> np.ndarray:
    """Pairwise Euclidean distances (n×m) between query rows and archive rows."""
    q = _check_matrix("queries", queries)
    a = _check_matrix("archive", archive)
    if a.shape[0] and q.shape[1] != a.shape[1]:
        raise ValueError(f"BC widths differ: queries have {q.shape[1]}, archive has {a.shape[1]}")
    diff = q[:, None, :] - a[None, :, :]
    return np.sqrt(np.einsum("nmd,nmd->nm", diff, diff))


def _nearest(distances: np.ndarray, k: int) -> np.ndarray:
    """The k' = min(k, #finite) smallest distances of each row, sorted; inf marks excluded."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"distances must be 2-D, got shape {d.shape}")
    k = _check_k(k)
    if d.shape[1] == 0:
        return np.empty((d.shape[0], 0))
    kk = min(k, d.shape[1])
    part = np.partition(d, kk - 1, axis=1)[:, :kk] if kk < d.shape[1] else d.copy()
    return np.sort(part, axis=1)


def knn_from_distances(distances: np.ndarray, k: int) -> np.ndarray:
    """Mean distance to the k nearest archive BCs (eq. 5); +inf entries are excluded."""
    near = _nearest(distances, k)
    finite = np.isfinite(near)
    count = finite.sum(axis=1)
    total = np.where(finite, near, 0.0).sum(axis=1)
    return np.divide(total, count, out=np.zeros(near.shape[0]), where=count > 0)


def lid_from_distances(distances: np.ndarray, k: int, dim: int) -> np.ndarray:
    """MLE local intrinsic dimensionality over the k nearest (eq. 6), clipped to [0, dim]."""
    near = _nearest(distances, k)
    out = np.zeros(near.shape[0])
    for row, r in enumerate(near):
        r = r[np.isfinite(r) & (r > 0.0)]
        if r.size == 0:
            continue
        mean_log = np.mean(np.log(r / r[-1]))
        out[row] = float(dim) if mean_log >= 0.0 else min(-1.0 / mean_log, float(dim))
    return out


def knn_novelty(queries: np.ndarray, archive: np.ndarray, k: int) -> np.ndarray:
    """KNN novelty (eq. 5) of each query row against the archive rows."""
    return knn_from_distances(euclidean_distances(queries, archive), k)


def lid_novelty(queries: np.ndarray, archive: np.ndarray, k: int) -> np.ndarray:
    """LID novelty (eq. 6) of each query row against the archive rows."""
    dim = np.asarray(queries).shape[-1] if np.asarray(queries).ndim == 2 else 1
    return lid_from_distances(euclidean_distances(queries, archive), k, dim)


def as_sequence(bc: np.ndarray) -> np.ndarray:
    """View a BC as a (T, d) sequence: a fixed-width vector BC is a sequence of length 1."""
    arr = np.asarray(bc)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(
            f"a BC must be a non-empty (T, d) sequence or (d,) vector, got {arr.shape}"
        )
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError("BC contains NaN or inf")
    return arr


def _exact(x: np.ndarray) -> np.ndarray:
    """Integer BCs (RAM bytes) compute in int64 so distances are exact; floats in float64."""
    return x.astype(np.int64 if x.dtype.kind in "iub" else np.float64, copy=False)


def sequence_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean distance of two BC sequences, padding the shorter with its last state."""
    a, b = _exact(as_sequence(a)), _exact(as_sequence(b))
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"BC widths differ: {a.shape[1]} vs {b.shape[1]}")
    if a.shape[0] < b.shape[0]:
        a, b = b, a
    common = a[: b.shape[0]] - b
    tail = a[b.shape[0] :] - b[-1]
    return float(np.sqrt(np.sum(common * common) + np.sum(tail * tail)))


def sequence_distance_matrix(
    queries: Sequence[np.ndarray], archive: Sequence[np.ndarray]
) -> np.ndarray:
    """Padded-sequence distances (n×m) from every query BC to every archive BC."""
    out = np.empty((len(queries), len(archive)))
    for i, q in enumerate(queries):
        for j, a in enumerate(archive):
            out[i, j] = sequence_distance(q, a)
    return out


def sequence_novelty(
    queries: Sequence[np.ndarray],
    archive: Sequence[np.ndarray],
    k: int,
    exclude: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """KNN and LID novelty of variable-length BC sequences; exclude[i] drops one archive entry."""
    _check_k(k)
    dist = sequence_distance_matrix(queries, archive)
    for row, index in enumerate(exclude or ()):
        if 0 <= index < dist.shape[1]:
            dist[row, index] = np.inf
    return sequence_novelty_from_distances(queries, dist, k)


def sequence_novelty_from_distances(
    queries: Sequence[np.ndarray], dist: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """KNN and LID from the query × archive distances (+inf: excluded or out of the k)."""
    # Each query's own size bounds its LID, so a BC's novelty does not depend on the batch.
    lid = np.array(
        [
            lid_from_distances(dist[i : i + 1], k, as_sequence(q).size)[0]
            for i, q in enumerate(queries)
        ],
        dtype=np.float64,
    )
    return knn_from_distances(dist, k), lid


def hybrid_novelty(knn: np.ndarray, lid: np.ndarray, knn_weight: float) -> np.ndarray:
    """Hybrid novelty: knn_weight·rank(KNN) + (1 − knn_weight)·rank(LID), centred ranks."""
    if not 0.0 <= knn_weight <= 1.0:
        raise ValueError(f"knn_weight must lie in [0, 1], got {knn_weight}")
    return knn_weight * centered_ranks(knn) + (1.0 - knn_weight) * centered_ranks(lid)


FINE_BLOCK = 50
"""Steps per fine block of the lower bound, for the BC columns that change."""

COARSE_BLOCKS = 5
"""Fine blocks per coarse block, for the columns constant within every sequence."""

EXACT_CHUNK = 1000
"""Steps an exact distance adds up at a time before it checks its bound (rounded to whole
coarse blocks)."""


class SequenceIndex:
    """Integer BC sequences plus the summaries an exact pruned k-nearest search needs.

    For sequences padded with their last state, x̃_t = x_min(t, T−1), the plain distance is
    D(q, a)² = Σ_{t<M} ‖q̃_t − ã_t‖² with M = max(T_q, T_a). Over P = n·L steps (n blocks of
    L) the sum only grows by (P − M)·‖q_last − a_last‖², since both sequences sit on their
    last state past M; and within a block, Cauchy–Schwarz gives Σ_{t∈B} v_t² ≥ (Σ_{t∈B}
    v_t)² / L for each BC column. With the block sums S(x)_B = Σ_{t∈B} x̃_t kept per entry,

        D² ≥ Σ_columns Σ_B (S(q)_B − S(a)_B)² / L_column − (P − M)·‖q_last − a_last‖²,

    where each column may use its own block length: fine blocks (50 steps) for the columns
    that change within some BC, coarse ones (250) for the rest, which lose nothing there.
    Scaled by 250 every term is an integer below 2^53 (for BCs up to 10^6 steps), so the
    bound is exact in float64 whatever the summation order: two matrix-vector products give
    it for all entries. The k entries with the lowest bound are measured exactly, which
    bounds the k-th distance by τ; the others are measured in order of their bound while it
    is below τ, lowering τ, and a measurement stops early once its exact part plus the bound
    of its unmeasured rest reaches τ. Every entry left out is at least τ away, so the k
    smallest distances, hence KNN and LID, are the plain reference's bit for bit.
    """

    def __init__(self, fine_block: int = FINE_BLOCK, coarse_blocks: int = COARSE_BLOCKS) -> None:
        self.fine_block, self.coarse_blocks = fine_block, coarse_blocks
        self.coarse_block = fine_block * coarse_blocks
        self.chunk = self.coarse_block * max(1, EXACT_CHUNK // self.coarse_block)
        self.bcs: list[np.ndarray] = []
        self._lengths: list[int] = []
        self._last: list[np.ndarray] = []
        self._own_sums: list[np.ndarray] = []  # per entry: its fine blocks, the last padded
        self._norms: list[np.ndarray] = []  # per entry: Σ_{s<t} ‖a_s‖² for t = 0..T
        self._changing = np.zeros(0, bool)  # columns that change within some entry
        self._longest = 0  # most fine blocks of any entry
        self._blocks = 0  # fine blocks in the dense summaries (a multiple of coarse_blocks)
        self._rows = 0  # entries written into the dense summaries
        self._fine = np.zeros((0, 0))  # changing columns: padded fine block sums
        self._coarse = np.zeros((0, 0))  # the other columns: padded coarse block sums
        self._fine_squares = np.zeros(0)
        self._coarse_squares = np.zeros(0)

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
        changing = (seq != seq[:1]).any(axis=0)
        if not self.bcs:
            self._changing = np.zeros(seq.shape[1], bool)
        if (changing & ~self._changing).any():  # the column split changes: rebuild
            self._changing |= changing
            self._blocks = 0
        self.bcs.append(seq)
        self._lengths.append(seq.shape[0])
        self._last.append(seq[-1].astype(np.float64))
        self._norms.append(_prefix_norms(seq))
        sums = self._block_sums(seq, self._blocks_for(seq.shape[0]))
        self._own_sums.append(sums.astype(np.float32))  # exact: integers below 2^24
        self._longest = max(self._longest, len(sums))

    def _blocks_for(self, length: int) -> int:
        """Fine blocks covering length steps, rounded up to whole coarse blocks."""
        return -(-length // self.coarse_block) * self.coarse_blocks

    def _block_sums(self, seq: np.ndarray, blocks: int) -> np.ndarray:
        """Fine block sums (blocks, width) of the last-state-padded sequence, float64."""
        length, width = seq.shape
        step = self.fine_block
        full = min(length // step, blocks)
        sums = np.empty((blocks, width), dtype=np.float64)
        if full:
            sums[:full] = seq[: full * step].reshape(full, step, width).sum(axis=1, dtype=np.int64)
        if full < blocks:
            last = seq[-1].astype(np.int64)
            rest = seq[full * step :].sum(axis=0, dtype=np.int64)
            sums[full] = rest + ((full + 1) * step - length) * last
            sums[full + 1 :] = step * last
        return sums

    def split(self, sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(fine sums of the changing columns, coarse sums of the others), both flat."""
        fine = sums[:, self._changing]
        other = sums[:, ~self._changing]
        blocks = sums.shape[0] // self.coarse_blocks
        coarse = other.reshape(blocks, self.coarse_blocks, other.shape[1]).sum(axis=1)
        return fine.reshape(-1), coarse.reshape(-1)

    def summaries(self, blocks: int) -> tuple[np.ndarray, np.ndarray]:
        """The dense (entries × ·) fine and coarse summaries, grown or rebuilt as needed."""
        if blocks > self._blocks:
            self._blocks, self._rows = blocks, 0
            fine, coarse = self.split(np.zeros((blocks, self.bcs[0].shape[1])))
            capacity = max(2 * len(self.bcs), 16)
            self._fine, self._coarse = (
                np.zeros((capacity, fine.size)),
                np.zeros((capacity, coarse.size)),
            )
            self._fine_squares, self._coarse_squares = np.zeros(capacity), np.zeros(capacity)
        if len(self.bcs) > self._fine.shape[0]:
            for name in ("_fine", "_coarse", "_fine_squares", "_coarse_squares"):
                old = getattr(self, name)
                grown = np.zeros((2 * len(self.bcs), *old.shape[1:]))
                grown[: self._rows] = old[: self._rows]
                setattr(self, name, grown)
        for row in range(self._rows, len(self.bcs)):
            own = self._own_sums[row]
            padded = np.empty((self._blocks, own.shape[1]))
            padded[: own.shape[0]] = own
            padded[own.shape[0] :] = self.fine_block * self._last[row]
            self._fine[row], self._coarse[row] = self.split(padded)
            self._fine_squares[row] = self._fine[row] @ self._fine[row]
            self._coarse_squares[row] = self._coarse[row] @ self._coarse[row]
        self._rows = len(self.bcs)
        return self._fine[: self._rows], self._coarse[: self._rows]

    def nearest(
        self, query: np.ndarray, k: int, size: int, exclude: int | None = None
    ) -> np.ndarray:
        """Distances to the first size entries: exact for the k nearest, +inf where pruned."""
        _check_k(k)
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
    ) -> tuple[np.ndarray, np.ndarray]:
        """KNN and LID of each query against the first size entries: ``sequence_novelty``."""
        _check_k(k)
        size = len(self.bcs) if size is None else size
        skip = list(exclude or ())
        dist = np.full((len(queries), size), np.inf)
        for row, query in enumerate(queries):
            left_out = skip[row] if row < len(skip) and 0 <= skip[row] < size else None
            dist[row] = self.nearest(query, k, size, left_out)
        return sequence_novelty_from_distances(queries, dist, k)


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
        self.index, self.size = index, size
        fine, coarse = index.summaries(
            max(index._blocks, index._longest, index._blocks_for(len(seq)))
        )
        self.fine, self.coarse = fine[:size], coarse[:size]
        self.steps = index._blocks * index.fine_block  # P: every block sum covers P steps
        self.own_fine, self.own_coarse = index.split(index._block_sums(seq, index._blocks))
        last = np.array(index._last[:size])
        q_last = seq[-1].astype(np.float64)
        cross = np.einsum("ij,j->i", last, q_last)
        gap = float(q_last @ q_last) + np.einsum("ij,ij->i", last, last) - 2.0 * cross
        longest = np.maximum(np.array(index._lengths[:size]), len(seq))
        self.longest = longest
        self.gap = gap
        self.padding = index.coarse_block * (self.steps - longest) * gap
        padded = np.concatenate([seq, np.repeat(seq[-1:], self.steps - len(seq), axis=0)])
        self.query = torch.from_numpy(padded).float()
        self.query_norms = _prefix_norms(padded)
        self.buffer = torch.empty(index.chunk, width)

    def bounds(self) -> np.ndarray:
        """coarse block × a lower bound of D² for every entry (exact integers)."""
        index, rows = self.index, slice(0, self.size)

        def squared_differences(dense: np.ndarray, own: np.ndarray, squares: np.ndarray):
            cross = torch.mv(torch.from_numpy(dense), torch.from_numpy(own)).numpy()
            return float(own @ own) + squares[rows] - 2.0 * cross

        fine = squared_differences(self.fine, self.own_fine, index._fine_squares)
        coarse = squared_differences(self.coarse, self.own_coarse, index._coarse_squares)
        return index.coarse_blocks * fine + coarse - self.padding

    def block_terms(self, j: int) -> np.ndarray:
        """Entry j's bound per coarse block, scaled like ``bounds`` (before the padding)."""
        index = self.index
        fine = (self.fine[j] - self.own_fine).reshape(index._blocks, -1)
        coarse = (self.coarse[j] - self.own_coarse).reshape(
            index._blocks // index.coarse_blocks, -1
        )
        per_fine = np.einsum("bc,bc->b", fine, fine).reshape(-1, index.coarse_blocks).sum(axis=1)
        return index.coarse_blocks * per_fine + np.einsum("bc,bc->b", coarse, coarse)

    def run(self, k: int, exclude: int | None) -> dict[int, float]:
        """Exact D² of (at least) the k nearest allowed entries, by entry index."""
        bounds = self.bounds()
        allowed = np.ones(self.size, bool)
        if exclude is not None:
            allowed[exclude] = False
        order = np.argsort(bounds, kind="stable")
        order = order[allowed[order]]
        exact = {int(j): self.measure(int(j)) for j in order[:k]}
        if len(exact) < k:  # no more than k entries: every one is measured
            return exact
        scale = self.index.coarse_block
        tau = sorted(exact.values())[k - 1]
        for j in order[k:].tolist():
            if bounds[j] >= scale * tau:
                break
            squared = self.measure(j, tau)
            if squared is not None:
                exact[j] = squared
                tau = min(tau, sorted(exact.values())[k - 1])
        return exact

    def measure(self, j: int, tau: float = np.inf) -> float | None:
        """Exact D²(query, entry j), or None once a lower bound shows D² ≥ τ.

        Per chunk, D² gains Σ‖q̃_t‖² + Σ‖ã_t‖² − 2 Σ q̃_t·ã_t. The products of bytes and each
        row's sum of them (≤ d·255² < 2^24 for d ≤ 258) are integers that float32 holds
        exactly; the norms are prefix sums; everything adds up in float64, exactly. Chunks
        go in order of their share of the bound, largest first, and after each one the
        exact part so far plus the bound of the chunks left is a lower bound of D².
        """
        entry, steps = self.index.bcs[j], int(self.longest[j])
        if entry.shape[1] * 255**2 >= 2**24:  # too wide for exact float32 rows
            return float(_int64_squared_distance(self.query.numpy(), entry, steps))
        scale, chunk = self.index.coarse_block, self.index.chunk
        starts = list(range(0, steps, chunk))
        shares = np.zeros(len(starts))
        if np.isfinite(tau):
            shares = self.chunk_bounds(j, steps)
            starts = [starts[c] for c in np.argsort(-shares, kind="stable")]
            shares = np.sort(shares)[::-1]
        rest = float(shares.sum())
        source, length = torch.from_numpy(entry), entry.shape[0]
        norms, last_norm = self.index._norms[j], float(self.index._last[j] @ self.index._last[j])
        total = 0.0
        last = len(starts) - 1
        for number, (share, start) in enumerate(zip(shares, starts, strict=True)):
            stop = min(steps, start + chunk)
            rows = self.buffer[: stop - start]
            real = min(max(length - start, 0), stop - start)
            rows[:real].copy_(source[start : start + real])
            rows[real:].copy_(source[-1])
            cross = float(rows.mul_(self.query[start:stop]).sum(1).sum(dtype=torch.float64))
            own = float(norms[min(stop, length)] - norms[min(start, length)])
            own += last_norm * (stop - max(start, length) if stop > length else 0)
            total += float(self.query_norms[stop] - self.query_norms[start]) + own - 2.0 * cross
            rest -= share
            if number < last and scale * total + rest >= scale * tau:
                return None
        return total

    def chunk_bounds(self, j: int, steps: int) -> np.ndarray:
        """Entry j's bound split over the chunks of [0, M): each chunk's share ≤ its exact part.

        Each coarse block's term, less what padding adds within it, bounds that block's exact
        part; blocks wholly past M contribute exactly 0, and the block holding M goes to its
        chunk. The shares add up to ``bounds()[j]``.
        """
        index = self.index
        scale = index.coarse_block
        blocks = index._blocks // index.coarse_blocks
        first = np.arange(blocks) * scale
        padded = np.minimum(np.maximum(first + scale - np.maximum(first, steps), 0), scale)
        per_block = self.block_terms(j) - scale * padded * self.gap[j]
        per_chunk, chunks = index.chunk // scale, -(-steps // index.chunk)
        grid = np.zeros(max(blocks, chunks * per_chunk))
        grid[:blocks] = per_block
        shares = grid[: chunks * per_chunk].reshape(chunks, per_chunk).sum(axis=1)
        shares[-1] += grid[chunks * per_chunk :].sum()  # exactly 0: blocks wholly past M
        return shares


def _prefix_norms(seq: np.ndarray) -> np.ndarray:
    """Σ_{s<t} ‖x_s‖² for t = 0..T, exact (float64 holds these integers)."""
    rows = np.einsum("td,td->t", seq.astype(np.int64), seq.astype(np.int64))
    return np.concatenate([[0], np.cumsum(rows)]).astype(np.float64)


def _int64_squared_distance(query: np.ndarray, entry: np.ndarray, steps: int) -> int:
    """D² in int64 for BCs too wide for the float32 rows (query: padded, float32)."""
    padded = np.concatenate([entry, np.repeat(entry[-1:], steps - entry.shape[0], axis=0)])
    diff = query[:steps].astype(np.int64) - padded.astype(np.int64)
    return int(np.sum(diff * diff))
