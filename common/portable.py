"""Arithmetic whose result is the same on every CPU: x86-64 or ARM64, any SIMD width.

An episode's result must be a function of its task alone (docs/architecture.md, "The
determinism contract"), but a matrix product or a sum over an axis is rounded in an order
that depends on the kernel: torch's, MKL's and OpenBLAS's differ with AVX2, AVX-512 or NEON,
and so do numpy's reductions and libm's transcendental functions. IEEE 754 rounds each
single +, −, ×, ÷ and √ correctly, so a computation made only of elementwise operations in a
fixed order comes out the same everywhere. Everything here is built that way:

- ``fixed_sum``: a sum along an axis as a fixed tree of elementwise additions.
- ``dot``: a small matrix product as elementwise products and a ``fixed_sum``.
- ``exact_matmul``: a large matrix product made exact. Each operand is split into slices of
  integers on a per-row (per-column) power-of-two grid, small enough that every partial sum
  of a slice product is an integer below 2⁵³. Such a product is exact whatever order the BLAS
  adds in, so BLAS does the work at its own speed; the slice products are then scaled and
  added in a fixed order (the Ozaki scheme: Ozaki, Ogita, Oishi & Rump 2012).
- ``tanh``, from a range-reduced Taylor series of exp − 1, and ``log``, from an atanh
  series after splitting off the exponent: no libm call.
- ``mean``, ``std`` and ``norm`` on ``fixed_sum``; ``power`` by repeated squaring.
- ``same``: the equality such results are held to, arrays bit for bit in their dtype.

They are float64 throughout and accurate to a few units in the last place, which is far
below what a policy needs; what they guarantee is that the rounding is the same on every CPU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Sliced",
    "dot",
    "exact_matmul",
    "expm1",
    "fixed_sum",
    "log",
    "mean",
    "norm",
    "power",
    "same",
    "slice_columns",
    "split",
    "std",
    "tanh",
    "tanh_scalar",
]

MANTISSA_BITS = 53
"""Bits of a float64 significand: integers up to 2⁵³ are exact."""

SLICES = 2
"""Slices per operand of ``exact_matmul``: 2 × ≥ 20 bits, far beyond float32's 24 bits."""

LN2_HI = 6.93147180369123816490e-01
"""ln 2 to 32 bits (trailing zeros): k·LN2_HI is exact for |k| < 2²⁰ (fdlibm's split)."""
LN2_LO = 1.90821492927058770002e-10
"""ln 2 − LN2_HI."""

TAYLOR_TERMS = 14
"""Terms of exp − 1's series on |r| ≤ ln 2 / 2: the first one left out is below 2⁻⁵⁷·|r|."""

INVERSE_FACTORIALS = tuple(1.0 / math.factorial(n) for n in range(1, TAYLOR_TERMS + 1))
"""1/n! for n = 1 … TAYLOR_TERMS, each one correctly rounded division."""

INV_LN2 = 1.0 / math.log(2.0)
"""1 / ln 2 (the quotient of two constants, the same everywhere)."""

LOG_TERMS = 11
"""Terms of log's series in s² ≤ 0.0295: the first one left out is below 2⁻⁶⁰."""

ATANH_RECIPROCALS = tuple(1.0 / (2 * n + 1) for n in range(LOG_TERMS + 1))
"""1/(2n + 1), the series of atanh(s)/s in s²."""

SQRT_HALF = math.sqrt(0.5)
"""√½ (correctly rounded, as every √)."""

TANH_ONE = 19.1
"""tanh(x) rounds to ±1 in float64 for |x| above this."""


def fixed_sum(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Σ along axis as a fixed binary tree of elementwise float64 additions.

    The axis is zero-padded to a power of two (x + 0 = x exactly), then halved: the first
    half plus the second, until one entry is left. The halving adds in place in one padded
    copy of x, so the sum takes one copy's memory, not two.
    """
    a = np.moveaxis(np.asarray(x, dtype=np.float64), axis, -1)
    n = a.shape[-1]
    width = 1 << max(0, (n - 1).bit_length())
    padded = np.zeros((*a.shape[:-1], width))
    padded[..., :n] = a
    while width > 1:
        width //= 2
        padded[..., :width] += padded[..., width : 2 * width]
    return padded[..., 0].copy()


def dot(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """x @ w.T for x (n, k) and w (m, k): elementwise products, then a ``fixed_sum``."""
    x64, w64 = np.asarray(x, np.float64), np.asarray(w, np.float64)
    return fixed_sum(x64[:, None, :] * w64[None, :, :], axis=-1)


Slices = list[tuple[np.ndarray, np.ndarray]]
"""A matrix as Σ_s q_s · 2^(−shift_s): integer-valued float64 q_s, one power of two per row."""


SPLIT_ELEMENTS = 2**16
"""Entries ``split`` works on at a time (whole rows, at least one): its temporaries stay
near 2 MB for a matrix of any size."""


def split(m: np.ndarray, bits: int, count: int = SLICES) -> Slices:
    """m (rows, k) as slices whose entries are integers below 2^bits on a per-row grid.

    Each q_s holds the next ``bits`` bits of every row below its largest entry; the scale
    of a row is a power of two, so every step is exact. What falls below the last slice is
    dropped, the same way on every CPU. Each row is split on its own, a block of rows of
    about SPLIT_ELEMENTS entries at a time, into the slices' arrays.
    """
    m = np.asarray(m, dtype=np.float64)
    out = [(np.empty_like(m), np.empty((m.shape[0], 1))) for _ in range(count)]
    block = max(1, SPLIT_ELEMENTS // max(1, m.shape[1]))
    for start in range(0, m.shape[0], block):
        rows = slice(start, start + block)
        for (q, down), (q_rows, down_rows) in zip(out, _split_rows(m[rows], bits, count),
                                                  strict=True):  # fmt: skip
            q[rows], down[rows] = q_rows, down_rows
    return out


def _split_rows(m: np.ndarray, bits: int, count: int) -> Slices:
    """``split`` of a few rows at once."""
    rest = m
    _, top = np.frexp(np.abs(rest).max(axis=1, initial=0.0))  # |row| < 2**top
    out = []
    for s in range(1, count + 1):
        up = np.ldexp(1.0, bits * s - top)[:, None]  # 2**shift, exact
        q = np.trunc(rest * up)
        down = 1.0 / up  # a power of two: exact
        out.append((q, down))
        rest = rest - q * down
    return out


@dataclass(frozen=True)
class Sliced:
    """The right operand b (k × m) of ``exact_matmul``, split by columns once."""

    k: int
    m: int
    bits: int
    slices: Slices


def slice_columns(b: np.ndarray) -> Sliced:
    """b split for ``exact_matmul``: worth keeping when b is used more than once."""
    k = b.shape[0]
    bits = _bits(k)
    return Sliced(k, b.shape[1], bits, split(np.asarray(b, np.float64).T, bits))


def _bits(k: int) -> int:
    """Bits per slice for an inner size k: 2·bits + ⌈log2 k⌉ ≤ 53 keeps sums exact."""
    return (MANTISSA_BITS - max(1, math.ceil(math.log2(max(k, 2))))) // 2


def exact_matmul(a: np.ndarray, b: np.ndarray | Sliced, integer_a: bool = False) -> np.ndarray:
    """a @ b (a: n × k, b: k × m) with a rounding that is the same on every CPU.

    Each slice product is a sum of k integer products, each below 2^(2·bits), so it is an
    exact integer for any order of summation: BLAS computes it at its own speed and gets it
    exactly. Pairs of slices whose product lies below the last slice are dropped, as in the
    Ozaki scheme, and the rest are scaled and added in a fixed order. ``integer_a`` says a
    holds non-negative integers below 2^bits already (pixels), which need no split.
    """
    cols = b if isinstance(b, Sliced) else slice_columns(b)
    if a.shape[1] != cols.k:
        raise ValueError(f"inner sizes differ: {a.shape[1]} and {cols.k}")
    if integer_a:
        if a.size and not (a.min() >= 0 and a.max() < 2**cols.bits):
            raise ValueError(f"integer_a needs integers in [0, 2**{cols.bits})")
        rows = [(np.asarray(a, np.float64), np.ones((a.shape[0], 1)))]
    else:
        rows = split(a, cols.bits)
    total = np.zeros((a.shape[0], cols.m))
    for i, (qa, da) in enumerate(rows):
        for j, (qb, db) in enumerate(cols.slices):
            if i + j < SLICES:
                total += (qa @ qb.T) * da * db.T
    return total


def _series(r: np.ndarray) -> np.ndarray:
    """exp(r) − 1 for |r| ≤ ln 2 / 2 by Horner's rule on its Taylor series."""
    acc = np.full_like(r, INVERSE_FACTORIALS[-1])
    for c in INVERSE_FACTORIALS[-2::-1]:
        acc *= r
        acc += c
    return acc * r


def expm1(x: np.ndarray) -> np.ndarray:
    """exp(x) − 1 in float64: x = k·ln 2 + r with |r| ≤ ln 2 / 2, then ``_series`` (|x| ≤ 700)."""
    x = np.asarray(x, dtype=np.float64)
    k = np.rint(x * INV_LN2)
    r = (x - k * LN2_HI) - k * LN2_LO
    em1 = _series(r)
    if not k.any():
        return em1
    return np.where(k == 0.0, em1, np.ldexp(em1 + 1.0, k.astype(np.int64)) - 1.0)


SCALAR_TANH = 16
"""At most this many values go through ``tanh_scalar``, which is faster on a few (numpy's
per-call cost dominates there) and rounds exactly as the array path does."""


def tanh(x: np.ndarray) -> np.ndarray:
    """tanh in float64 as (e^(2|x|) − 1) / (e^(2|x|) + 1) with the sign of x."""
    x = np.asarray(x, dtype=np.float64)
    if x.size <= SCALAR_TANH:
        return np.array([tanh_scalar(v) for v in x.reshape(-1).tolist()]).reshape(x.shape)
    a = np.minimum(np.abs(x), TANH_ONE)
    e = expm1(2.0 * a)
    t = np.where(a >= TANH_ONE, 1.0, e / (e + 2.0))
    return np.copysign(t, x)


def tanh_scalar(v: float) -> float:
    """``tanh`` of one Python float, by the same operations in the same order."""
    a = min(abs(v), TANH_ONE)
    y = 2.0 * a
    k = float(round(y * INV_LN2))  # round half to even, as np.rint
    r = (y - k * LN2_HI) - k * LN2_LO
    acc = INVERSE_FACTORIALS[-1]
    for c in INVERSE_FACTORIALS[-2::-1]:
        acc = acc * r
        acc = acc + c
    em1 = acc * r
    e = em1 if k == 0.0 else math.ldexp(em1 + 1.0, int(k)) - 1.0
    t = 1.0 if a >= TANH_ONE else e / (e + 2.0)
    return math.copysign(t, v)


def log(x: np.ndarray) -> np.ndarray:
    """Natural log of positive float64 values: x = m·2^e with m in [√½, √2), then
    log m = 2·atanh((m − 1)/(m + 1)) by its series, plus e·ln 2."""
    m, e = np.frexp(np.asarray(x, dtype=np.float64))
    low = m < SQRT_HALF
    m = np.where(low, m * 2.0, m)
    e = np.where(low, e - 1, e).astype(np.float64)
    s = (m - 1.0) / (m + 1.0)
    s2 = s * s
    acc = np.full_like(s, ATANH_RECIPROCALS[-1])
    for c in ATANH_RECIPROCALS[-2::-1]:
        acc *= s2
        acc += c
    return e * LN2_HI + (e * LN2_LO + 2.0 * s * acc)


def mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """The mean along axis, from a ``fixed_sum``."""
    a = np.asarray(x, dtype=np.float64)
    return fixed_sum(a, axis) / a.shape[axis]


def std(x: np.ndarray) -> float:
    """The population standard deviation of a 1-D array, from fixed sums."""
    a = np.asarray(x, dtype=np.float64)
    centred = a - mean(a)
    return float(np.sqrt(mean(centred * centred)))


def norm(x: np.ndarray) -> float:
    """‖x‖₂ of a 1-D array: the root of a ``fixed_sum`` of squares."""
    a = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(fixed_sum(a * a)))


def power(base: float, exponent: int) -> float:
    """base ** exponent for an integer exponent ≥ 0, by repeated squaring (no libm pow)."""
    if exponent < 0:
        raise ValueError(f"power needs an exponent >= 0, got {exponent}")
    result, square = 1.0, float(base)
    while exponent:
        if exponent & 1:
            result *= square
        square *= square
        exponent >>= 1
    return result


def same(a: Any, b: Any) -> bool:
    """a == b, arrays compared by dtype, shape and bits (a NaN equals itself, -0.0 is not
    0.0) and tuples item by item: "the same result", as a resumed run or a decoded message
    must give it."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(map(same, a, b))
    return bool(a == b)
