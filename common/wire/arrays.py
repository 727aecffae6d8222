"""numpy arrays on the wire: dtype allow-list, little-endian C order, zlib and delta coding,
BCs in their packed form, and the inflate budget that bounds decoding."""

from __future__ import annotations

import hashlib
import math
import re
import threading
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from common.limits import (
    BC_DTYPES,
    MAX_BC_DIM,
    MAX_BC_STEPS,
)
from common.wire.schema import MAX_INFLATE, MAX_NDIM, MAX_PAYLOAD, WireError

# Wire dtype names and the exact (little-endian) numpy dtype each one means.
_DTYPES: Final[dict[str, np.dtype]] = {
    "uint8": np.dtype("|u1"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
}
_ARRAY_KEYS: Final = frozenset({"dtype", "shape", "data", "z", "delta"})


def _dtype_name(dtype: np.dtype, where: str) -> str:
    for name, wire_dtype in _DTYPES.items():
        if dtype.kind == wire_dtype.kind and dtype.itemsize == wire_dtype.itemsize:
            return name
    raise WireError(f"{where}: dtype {dtype} is not allowed (allowed: {', '.join(_DTYPES)})")


def _pack(
    arr: np.ndarray, where: str, compress: bool, delta: bool = False, view: bool = False
) -> dict[str, Any]:
    """Pack an array; ``view`` keeps raw data as a memoryview (for immediate encoding)."""
    name = _dtype_name(arr.dtype, where)
    if arr.ndim > MAX_NDIM:
        raise WireError(f"{where}: {arr.ndim} dimensions > MAX_NDIM={MAX_NDIM}")
    flat = np.ascontiguousarray(arr, dtype=_DTYPES[name])
    if delta:
        flat = flat.copy()
        flat[1:] -= arr[:-1]  # uint8 arithmetic wraps: a_t - a_{t-1} mod 256
    data: bytes | memoryview = flat.reshape(-1).view(np.uint8).data
    obj: dict[str, Any] = {"dtype": name, "shape": list(arr.shape)}
    if compress:
        data = zlib.compress(data, 1)
        obj["z"] = True
    if delta:
        obj["delta"] = "sub"
    obj["data"] = bytes(data) if isinstance(data, memoryview) and not view else data
    return obj


def pack_array(a: np.ndarray, compress: bool = False) -> dict[str, Any]:
    """Encode an array as a wire map ``{dtype, shape, data[, z]}`` (zlib level 1 if asked)."""
    return _pack(np.asarray(a), "array", compress)


def _check_shape(shape: object, where: str) -> tuple[int, ...]:
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise WireError(
            f"{where}: shape must be a list of at most {MAX_NDIM} ints, got {shape!r:.80}"
        )
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise WireError(f"{where}: shape must hold non-negative ints, got {shape!r:.80}")
    return tuple(shape)


_BUDGET = threading.local()  # .left: bytes the packed arrays of the message being decoded may use


@contextmanager
def _inflate_budget() -> Iterator[None]:
    """While decoding one message: its packed arrays share :data:`MAX_INFLATE` bytes."""
    _BUDGET.left = MAX_INFLATE
    try:
        yield
    finally:
        _BUDGET.left = None


def _charge(nbytes: int, where: str) -> None:
    """Count a packed array against the message's budget (only while decoding)."""
    left = getattr(_BUDGET, "left", None)
    if left is None:
        return
    if nbytes > left:
        raise WireError(
            f"{where}: the packed arrays of this message need more than "
            f"MAX_INFLATE={MAX_INFLATE} bytes unpacked"
        )
    _BUDGET.left = left - nbytes


def packed_bound(nbytes: int) -> int:
    """Most bytes zlib data of an array of nbytes may take (zlib grows data a little)."""
    return nbytes + nbytes // 1000 + 64


def _inflate(data: bytes, nbytes: int, where: str) -> bytes:
    inflater = zlib.decompressobj()
    try:
        out = inflater.decompress(data, nbytes + 1)  # bounded output: no zip bombs
    except zlib.error as exc:
        raise WireError(f"{where}: corrupt zlib data ({exc})") from None
    if len(out) != nbytes or not inflater.eof or inflater.unused_data:
        raise WireError(f"{where}: compressed data does not inflate to exactly {nbytes} bytes")
    return out


def _array_header(obj: object, where: str) -> tuple[str, tuple[int, ...], int]:
    if not isinstance(obj, dict):
        raise WireError(f"{where}: expected an array map, got {type(obj).__name__}")
    extra = sorted(map(str, set(obj) - _ARRAY_KEYS))
    missing = sorted({"dtype", "shape", "data"} - set(obj))
    if extra or missing:
        raise WireError(f"{where}: array map has unexpected keys {extra} / missing {missing}")
    name = obj["dtype"]
    if name not in _DTYPES:
        raise WireError(
            f"{where}: dtype {name!r:.40} is not allowed (allowed: {', '.join(_DTYPES)})"
        )
    shape = _check_shape(obj["shape"], where)
    nbytes = math.prod(shape) * _DTYPES[name].itemsize
    if nbytes > MAX_PAYLOAD:
        raise WireError(f"{where}: shape {list(shape)} needs {nbytes} bytes > MAX_PAYLOAD")
    return name, shape, nbytes


def _unpack(obj: object, where: str) -> np.ndarray:
    name, shape, nbytes = _array_header(obj, where)
    assert isinstance(obj, dict)  # checked by _array_header; narrows the type
    data = obj["data"]
    if not isinstance(data, bytes):
        raise WireError(f"{where}: data must be bytes, got {type(data).__name__}")
    compressed = obj.get("z", False)
    if not isinstance(compressed, bool):
        raise WireError(f"{where}: z must be a bool, got {compressed!r:.40}")
    if compressed:  # a fresh buffer anyway: make the array writable
        data = bytearray(_inflate(data, nbytes, where))
    if len(data) != nbytes:
        raise WireError(
            f"{where}: data has {len(data)} bytes but {name} shape {list(shape)} needs {nbytes}"
        )
    arr = np.frombuffer(data, dtype=_DTYPES[name]).reshape(shape)  # raw data: zero-copy
    return _undelta(arr, obj.get("delta"), where)


def _undelta(arr: np.ndarray, delta: object, where: str) -> np.ndarray:
    if delta is None:
        return arr
    if delta != "sub" or arr.dtype != np.uint8 or arr.ndim == 0:
        raise WireError(f"{where}: delta {delta!r:.40} is only defined as 'sub' on uint8 arrays")
    return np.cumsum(arr, axis=0, dtype=np.uint8)


def unpack_array(obj: object) -> np.ndarray:
    """Decode a wire array map: raw data zero-copy (read-only), compressed data writable."""
    if isinstance(obj, _PackedArray):
        return obj.array
    return _unpack(obj, "array")


class _PackedArray(dict):
    """A packed array of a decoded message, with the array its validation unpacked."""

    __slots__ = ("array",)

    def __init__(self, packed: dict[str, Any], array: np.ndarray) -> None:
        super().__init__(packed)
        self.array = array


def _check_bc_form(name: str, shape: tuple[int, ...], where: str) -> None:
    if name not in BC_DTYPES or len(shape) not in (1, 2):
        raise WireError(
            f"{where}: a BC is a 1-D or 2-D uint8/float32/float64 array, got {name}{list(shape)}"
        )
    if shape[0] > MAX_BC_STEPS or (len(shape) == 2 and shape[1] > MAX_BC_DIM):
        raise WireError(
            f"{where}: BC shape {list(shape)} exceeds MAX_BC_STEPS="
            f"{MAX_BC_STEPS} rows or MAX_BC_DIM={MAX_BC_DIM} columns"
        )


def _check_bc(arr: object, where: str) -> np.ndarray:
    if not isinstance(arr, np.ndarray):
        raise WireError(f"{where}: expected a numpy array, got {type(arr).__name__}")
    _check_bc_form(_dtype_name(arr.dtype, where), arr.shape, where)
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise WireError(f"{where}: BC contains NaN or inf")
    return arr


def _pack_bc(bc: object, where: str) -> dict[str, Any]:
    arr = _check_bc(bc, where)
    if arr.dtype.kind == "u":
        return _pack(arr, where, compress=True, delta=arr.ndim == 2)
    return _pack(arr, where, compress=False)


def pack_bc(bc: np.ndarray) -> dict[str, Any]:
    """Encode a BC: uint8 (T, D) RAM sequences delta-coded in time + zlib, floats raw."""
    return _pack_bc(np.asarray(bc), "bc")


def unpack_bc(obj: object) -> np.ndarray:
    """Decode and validate a BC packed by :func:`pack_bc` (a decoded message's is kept)."""
    if isinstance(obj, _PackedArray):
        return obj.array
    name, shape, _ = _array_header(obj, "bc")
    _check_bc_form(name, shape, "bc")  # before inflating anything
    return _check_bc(_unpack(obj, "bc"), "bc")


_FORM_RE = re.compile(r"(?P<dtype>[a-z0-9]+)\[(?:1\.\.(?P<rows>\d{1,9}), )?(?P<width>\d{1,9})\]")


@dataclass(frozen=True)
class BcForm:
    """What every BC of one run looks like; a packed BC is checked from its header alone.

    dtype: the wire dtype. width: entries of a 1-D BC, or columns of a 2-D one (128 for
    Atari RAM). max_rows: None for a 1-D BC, else the most rows of a (rows, width) one.
    """

    dtype: str
    width: int
    max_rows: int | None = None

    @classmethod
    def of(cls, bc: np.ndarray, max_rows: int) -> BcForm:
        """The form of BCs shaped like ``bc``; a 2-D one may have 1..max_rows rows."""
        name = _dtype_name(bc.dtype, "bc")
        _check_bc_form(name, bc.shape, "bc")
        return cls(name, int(bc.shape[-1]), max_rows if bc.ndim == 2 else None)

    @classmethod
    def parse(cls, text: str) -> BcForm:
        """The form ``describe`` wrote as text; WireError if text is not one."""
        match = _FORM_RE.fullmatch(text)
        if match is None:
            raise WireError(f"BC form {text!r:.80} is not dtype[width] or dtype[1..rows, width]")
        rows = None if match["rows"] is None else int(match["rows"])
        form = cls(match["dtype"], int(match["width"]), rows)
        shape = (form.width,) if rows is None else (rows, form.width)
        _check_bc_form(form.dtype, shape, f"BC form {text!r}")
        return form

    def describe(self) -> str:
        """E.g. ``uint8[1..60, 128]`` or ``float32[4]``."""
        if self.max_rows is None:
            return f"{self.dtype}[{self.width}]"
        return f"{self.dtype}[1..{self.max_rows}, {self.width}]"

    def check(self, packed: object, where: str = "bc") -> None:
        """Raise WireError unless ``packed`` is a packed BC of this form (nothing inflated)."""
        if packed is None:
            raise WireError(f"{where}: no BC, expected {self.describe()}")
        name, shape, _ = _array_header(packed, where)
        if self.max_rows is None:
            fits = shape == (self.width,)
        else:
            fits = len(shape) == 2 and 1 <= shape[0] <= self.max_rows and shape[1] == self.width
        if name != self.dtype or not fits:
            raise WireError(f"{where}: {name}{list(shape)} is not {self.describe()}")

    def max_packed_bytes(self) -> int:
        """Most bytes a packed BC of this form can take (zlib may grow data a little)."""
        return packed_bound(self.width * (self.max_rows or 1) * _DTYPES[self.dtype].itemsize)


def digest(arr: np.ndarray) -> str:
    """Short blake2b digest (8 hex digits) of an array's dtype, shape and bytes."""
    arr = np.ascontiguousarray(arr)
    h = hashlib.blake2b(f"{arr.dtype.str}{arr.shape}".encode(), digest_size=4)
    h.update(arr.reshape(-1).view(np.uint8).data)
    return h.hexdigest()
