"""Novelty of behaviour characterisations (BCs) against an archive: KNN (eq. 5) and LID (eq. 6).

Every novelty here is a function of the distances from a query BC to its k nearest archive
BCs, so the module has two layers: distance matrices (Euclidean for fixed-width BCs, the
padded-sequence distance of the published NSR-ES code for RAM sequences) and the two
estimators on top of them.

Degenerate cases, chosen so that no NaN or inf ever escapes:

* archive smaller than k: the estimate uses all archive BCs (k' = m);
* empty archive (or every entry excluded): novelty 0 for KNN and LID;
* zero distances (duplicate BCs, common in Atari when many offspring die the same way): KNN
  counts them as they are. LID takes eq. 6's limit as r_1 → 0: log(r_1/r_max) → −∞, so the
  mean log-ratio → −∞ and LID → 0. A BC that replays an archived one is the least novel,
  whatever its other neighbours (also when every neighbour is a duplicate);
* all k positive distances equal (including k' = 1): the MLE diverges, so LID takes its
  upper bound, the dimension d of the BC space; every LID is clipped to [0, d] unless
  ``clip=False`` (``novelty.lid_clip``), which keeps eq. 6's value above d: the thesis has
  no clip, and on a low-dimensional BC such as the maze's final (x, y) the clip binds.
* a distance beyond float64 (float BC entries of magnitude about 1e154 or more): refused
  with a ValueError. It would read as +inf, the mark of an excluded entry, so the farthest
  BCs would count as absent and a BC far from every other would score 0.

``sequence_distance`` is the plain reference. The archive's fast path for integer (RAM)
sequences, ``common.sequence_index.SequenceIndex``, finds the same k smallest distances and
hands them to the same estimators (``sequence_novelty_from_distances``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common import portable
from common.algorithm.shaping import centered_ranks

__all__ = [
    "as_sequence",
    "check_k",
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


def check_k(k: int) -> int:
    """The neighbourhood size k of eqs. 5–6 as an int, or ValueError unless it is ≥ 1."""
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
    return _finite(np.sqrt(portable.fixed_sum(diff * diff)))


def _finite(distances: np.ndarray) -> np.ndarray:
    """distances, or ValueError if one overflowed float64: +inf marks an excluded entry."""
    if np.isfinite(distances).all():
        return distances
    raise ValueError(
        "a distance between two BCs overflows float64 (BC entries of magnitude about 1e154"
        " or more): scale the BCs down"
    )


def _nearest(distances: np.ndarray, k: int) -> np.ndarray:
    """The k' = min(k, #finite) smallest distances of each row, sorted; inf marks excluded."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"distances must be 2-D, got shape {d.shape}")
    k = check_k(k)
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
    total = portable.fixed_sum(np.where(finite, near, 0.0))
    return np.divide(total, count, out=np.zeros(near.shape[0]), where=count > 0)


def lid_from_distances(distances: np.ndarray, k: int, dim: int, clip: bool = True) -> np.ndarray:
    """MLE local intrinsic dimensionality over the k nearest (eq. 6), clipped to [0, dim].

    A zero distance among the k gives eq. 6's limit as r_1 → 0, which is 0; all k distances
    equal diverge and give dim. ``clip=False`` keeps finite estimates above dim.
    """
    near = _nearest(distances, k)
    out = np.zeros(near.shape[0])
    for row, r in enumerate(near):
        r = r[np.isfinite(r)]
        if r.size == 0 or r[0] == 0.0:
            continue
        mean_log = float(portable.mean(portable.log(r / r[-1])))
        lid = float(dim) if mean_log >= 0.0 else -1.0 / mean_log
        out[row] = min(lid, float(dim)) if clip else lid
    return out


def knn_novelty(queries: np.ndarray, archive: np.ndarray, k: int) -> np.ndarray:
    """KNN novelty (eq. 5) of each query row against the archive rows."""
    return knn_from_distances(euclidean_distances(queries, archive), k)


def lid_novelty(queries: np.ndarray, archive: np.ndarray, k: int, clip: bool = True) -> np.ndarray:
    """LID novelty (eq. 6) of each query row against the archive rows."""
    dim = np.asarray(queries).shape[-1] if np.asarray(queries).ndim == 2 else 1
    return lid_from_distances(euclidean_distances(queries, archive), k, dim, clip)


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
    if common.dtype.kind == "i":  # RAM bytes: exact integer sums
        return float(np.sqrt(np.sum(common * common) + np.sum(tail * tail)))
    squares = portable.fixed_sum((common * common).ravel()) + portable.fixed_sum(
        (tail * tail).ravel()
    )
    return float(_finite(np.sqrt(squares)))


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
    clip: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """KNN and LID novelty of variable-length BC sequences; exclude[i] drops one archive entry."""
    check_k(k)
    dist = sequence_distance_matrix(queries, archive)
    for row, index in enumerate(exclude or ()):
        if 0 <= index < dist.shape[1]:
            dist[row, index] = np.inf
    return sequence_novelty_from_distances(queries, dist, k, clip)


def sequence_novelty_from_distances(
    queries: Sequence[np.ndarray], dist: np.ndarray, k: int, clip: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """KNN and LID from the query × archive distances (+inf: excluded or out of the k)."""
    # Each query's own size bounds its LID, so a BC's novelty does not depend on the batch.
    lid = np.array(
        [
            lid_from_distances(dist[i : i + 1], k, as_sequence(q).size, clip)[0]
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
