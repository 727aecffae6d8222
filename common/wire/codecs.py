"""Field codecs: how each message field is checked, packed and unpacked, and the annotated
field types (``PositiveInt``, ``PackedBc``, ``Theta``, …) the messages are declared with."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np

from common.algorithm.tasks import Phase, Task
from common.limits import (
    MAX_INT,
    MAX_THETA,
)
from common.protocols.chain import DIGEST_BYTES
from common.wire.arrays import (
    _DTYPES,
    _array_header,
    _charge,
    _check_bc,
    _check_bc_form,
    _dtype_name,
    _pack,
    _pack_bc,
    _PackedArray,
    _unpack,
    packed_bound,
)
from common.wire.keys import check_id, check_run
from common.wire.schema import MAX_CONFIG_DEPTH, MAX_QUERY_BCS, MAX_TEXT, WireError


class _Codec:
    """How one field is checked (Python side) and converted from/to its wire value."""

    def check(self, value: Any, where: str) -> Any:
        """Validate a Python value and return it normalised (e.g. numpy int -> int)."""
        return value

    def decode(self, raw: Any, where: str) -> Any:
        """Turn a raw msgpack value into the Python value (structure only)."""
        return raw

    def encode(self, value: Any) -> Any:
        """Turn a checked Python value into a msgpack-able value."""
        return value


@dataclass(frozen=True)
class _Int(_Codec):
    lo: int = 0
    hi: int = MAX_INT

    def check(self, value: Any, where: str) -> int:
        if type(value) is int and self.lo <= value <= self.hi:  # the common case, fast
            return value
        if not isinstance(value, numbers.Integral) or isinstance(value, bool | np.bool_):
            raise WireError(f"{where}: expected an int, got {type(value).__name__} {value!r:.40}")
        if not self.lo <= int(value) <= self.hi:
            raise WireError(f"{where}: {value} is outside [{self.lo}, {self.hi}]")
        return int(value)


@dataclass(frozen=True)
class _Float(_Codec):
    lo: float = -math.inf
    strict: bool = False  # exclude lo itself

    def check(self, value: Any, where: str) -> float:
        if type(value) is float and math.isfinite(value) and value > self.lo:  # fast
            return value
        if not isinstance(value, numbers.Real) or isinstance(value, bool | np.bool_):
            raise WireError(f"{where}: expected a number, got {type(value).__name__} {value!r:.40}")
        value = float(value)
        if not math.isfinite(value):
            raise WireError(f"{where}: {value} is not a finite number")
        if value < self.lo or (self.strict and value == self.lo):
            raise WireError(f"{where}: {value} must be {'>' if self.strict else '>='} {self.lo}")
        return value


class _Bool(_Codec):
    def check(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise WireError(f"{where}: expected a bool, got {type(value).__name__} {value!r:.40}")
        return bool(value)


@dataclass(frozen=True)
class _Text(_Codec):
    kind: str = "text"  # "text", "run" or "id"

    def check(self, value: Any, where: str) -> str:
        if self.kind == "run":
            return check_run(value, where)
        if self.kind == "id":
            return check_id(value, where)
        if not isinstance(value, str) or len(value) > MAX_TEXT:
            raise WireError(
                f"{where}: expected a string of at most {MAX_TEXT} characters, "
                f"got {type(value).__name__} {value!r:.40}"
            )
        return value


@dataclass(frozen=True)
class _Digest(_Codec):
    """Exactly ``length`` bytes: a hash chain value (``common.protocols.chain``)."""

    length: int = DIGEST_BYTES

    def check(self, value: Any, where: str) -> bytes:
        if not isinstance(value, bytes) or len(value) != self.length:
            got = f"{len(value)} bytes" if isinstance(value, bytes) else type(value).__name__
            raise WireError(f"{where}: expected {self.length} bytes, got {got}")
        return value


class _PhaseCodec(_Codec):
    def check(self, value: Any, where: str) -> Phase:
        try:
            return Phase(value)
        except ValueError:
            raise WireError(
                f"{where}: {value!r:.40} is not one of {', '.join(p.value for p in Phase)}"
            ) from None

    def encode(self, value: Phase) -> str:
        return value.value


def _check_floats(arr: np.ndarray, lo: float, where: str) -> None:
    if not np.isfinite(arr).all():
        raise WireError(f"{where}: contains NaN or inf")
    if lo > -math.inf and arr.size and arr.min() < lo:
        raise WireError(f"{where}: has entries < {lo}")


@dataclass(frozen=True)
class _Array(_Codec):
    """An ndarray field; a single-dtype field converts array-likes to its dtype."""

    dtypes: frozenset[str]
    ndim: int | None = None  # None: any up to MAX_NDIM
    max_len: int = MAX_INT  # cap on the first dimension
    lo: float = -math.inf  # lower bound of float entries
    compress: bool = False

    def _coerce(self, value: Any, where: str) -> np.ndarray:
        if len(self.dtypes) == 1 and isinstance(value, list | tuple | np.ndarray):
            arr = np.asarray(value)
            if arr.dtype.kind in "iuf" and arr.dtype != _DTYPES[next(iter(self.dtypes))]:
                return arr.astype(_DTYPES[next(iter(self.dtypes))])
            value = arr
        if not isinstance(value, np.ndarray):
            raise WireError(f"{where}: expected a numpy array, got {type(value).__name__}")
        return value

    def check(self, value: Any, where: str) -> np.ndarray:
        arr = self._coerce(value, where)
        if _dtype_name(arr.dtype, where) not in self.dtypes:
            raise WireError(
                f"{where}: dtype {arr.dtype} not allowed here "
                f"(expected {' or '.join(sorted(self.dtypes))})"
            )
        if self.ndim is not None and arr.ndim != self.ndim:
            raise WireError(f"{where}: expected {self.ndim}-D, got shape {list(arr.shape)}")
        if arr.ndim and arr.shape[0] > self.max_len:
            raise WireError(f"{where}: {arr.shape[0]} entries > cap {self.max_len}")
        if arr.dtype.kind == "f":
            _check_floats(arr, self.lo, where)
        return arr

    def check_form(self, name: str, shape: tuple[int, ...], where: str) -> None:
        """Refuse a wire dtype or shape this field does not take, before inflating."""
        if name not in self.dtypes:
            raise WireError(
                f"{where}: dtype {name} not allowed here "
                f"(expected {' or '.join(sorted(self.dtypes))})"
            )
        if shape and shape[0] > self.max_len:
            raise WireError(f"{where}: {shape[0]} entries > cap {self.max_len}")

    def decode(self, raw: Any, where: str) -> np.ndarray:
        name, shape, _ = _array_header(raw, where)
        self.check_form(name, shape, where)
        return _unpack(raw, where)

    def encode(self, value: np.ndarray) -> dict[str, Any]:
        return _pack(value, "array", self.compress, view=True)


@dataclass(frozen=True)
class _Packed(_Codec):
    """A field holding an array in packed wire form; an ndarray given is packed.

    keep: a decoded message keeps the array its check unpacked (see :func:`unpack_bc`).
    Without it a uint8 array is checked from its header and its data's size, and only the
    packed form is kept: nothing is inflated, so whoever unpacks it later
    (:func:`unpack_bc`, bounded by the header's size) learns whether it inflates to its
    shape. A Result's BC is such a field: the master uses a train result's BC only to
    compare two copies of it.
    """

    check_form: Callable[[str, tuple[int, ...], str], None]  # wire dtype and shape
    validate: Callable[[Any, str], np.ndarray]  # unpacked array -> checked array
    pack: Callable[[np.ndarray, str], dict[str, Any]]
    keep: bool = True

    def check(self, value: Any, where: str) -> dict[str, Any]:
        if isinstance(value, np.ndarray):
            return self.pack(self.validate(value, where), where)
        if isinstance(value, _PackedArray):
            return value  # checked when it was decoded
        name, shape, nbytes = _array_header(value, where)
        self.check_form(name, shape, where)
        _charge(nbytes, where)
        if not self.keep and name == "uint8":  # every byte is valid: only the length counts
            _check_packed(value, nbytes, where)
            return value
        array = self.validate(_unpack(value, where), where)  # checks length and values
        return _PackedArray(value, array) if self.keep else value


def _check_packed(obj: dict[str, Any], nbytes: int, where: str) -> None:
    """The checks of :func:`_unpack` that need no inflating (uint8 arrays): compressed data
    within zlib's bound of the shape's bytes, raw data of exactly those bytes."""
    data, compressed = obj["data"], obj.get("z", False)
    if not isinstance(data, bytes):
        raise WireError(f"{where}: data must be bytes, got {type(data).__name__}")
    if not isinstance(compressed, bool):
        raise WireError(f"{where}: z must be a bool, got {compressed!r:.40}")
    if compressed and len(data) > packed_bound(nbytes):
        raise WireError(f"{where}: {len(data)} bytes of zlib data cannot inflate to {nbytes}")
    if not compressed and len(data) != nbytes:
        raise WireError(f"{where}: data has {len(data)} bytes but the shape needs {nbytes}")
    delta = obj.get("delta")
    if delta is not None and (delta != "sub" or not obj["shape"]):
        raise WireError(f"{where}: delta {delta!r:.40} is only defined as 'sub' on uint8 arrays")


def _pack_compressed(arr: np.ndarray, where: str) -> dict[str, Any]:
    return _pack(arr, where, compress=True)


_REF_BATCH = _Array(frozenset({"uint8", "float32"}))


@dataclass(frozen=True)
class _Optional(_Codec):
    inner: _Codec

    def check(self, value: Any, where: str) -> Any:
        return None if value is None else self.inner.check(value, where)

    def decode(self, raw: Any, where: str) -> Any:
        return None if raw is None else self.inner.decode(raw, where)

    def encode(self, value: Any) -> Any:
        return None if value is None else self.inner.encode(value)


@dataclass(frozen=True)
class _Seq(_Codec):
    item: _Codec
    max_len: int
    min_len: int = 0

    def check(self, value: Any, where: str) -> tuple[Any, ...]:
        if isinstance(value, str | bytes | dict) or not isinstance(value, Iterable):
            raise WireError(f"{where}: expected a list, got {type(value).__name__}")
        items = tuple(value)
        if not self.min_len <= len(items) <= self.max_len:
            raise WireError(f"{where}: {len(items)} items, expected {self.min_len}..{self.max_len}")
        return tuple(self.item.check(x, f"{where}[{i}]") for i, x in enumerate(items))

    def decode(self, raw: Any, where: str) -> list[Any]:
        if not isinstance(raw, list):
            raise WireError(f"{where}: expected a list, got {type(raw).__name__}")
        if len(raw) > self.max_len:
            raise WireError(f"{where}: {len(raw)} items > cap {self.max_len}")
        return [self.item.decode(x, f"{where}[{i}]") for i, x in enumerate(raw)]

    def encode(self, value: tuple[Any, ...]) -> list[Any]:
        return [self.item.encode(x) for x in value]


class _ConfigCodec(_Codec):
    def check(self, value: Any, where: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise WireError(f"{where}: expected a map, got {type(value).__name__}")
        _check_plain(value, where, 0)
        return value


def _check_plain(value: Any, where: str, depth: int) -> None:
    if depth > MAX_CONFIG_DEPTH:
        raise WireError(f"{where}: nested deeper than MAX_CONFIG_DEPTH={MAX_CONFIG_DEPTH}")
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise WireError(f"{where}: map key {key!r:.40} is not a string")
            _check_plain(item, f"{where}.{key}", depth + 1)
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]", depth + 1)
    elif value is not None and not isinstance(value, str | int | float | bool):
        raise WireError(f"{where}: {type(value).__name__} is not a plain config value")


# Field types: what a type checker sees, plus how the wire checks it.
NonNegInt = Annotated[int, _Int(0)]
PositiveInt = Annotated[int, _Int(1)]
Finite = Annotated[float, _Float()]
NonNegFinite = Annotated[float, _Float(0.0)]
PositiveFinite = Annotated[float, _Float(0.0, strict=True)]
RunId = Annotated[str, _Text("run")]
Ident = Annotated[str, _Text("id")]
Text = Annotated[str, _Text()]
Digest = Annotated[bytes, _Digest()]
PhaseField = Annotated[Phase, _PhaseCodec()]
_PACKED_BC = _Packed(_check_bc_form, _check_bc, _pack_bc)
_LEAN_BC = _Packed(_check_bc_form, _check_bc, _pack_bc, keep=False)
PackedBc = Annotated[dict[str, Any], _PACKED_BC]
PackedRefBatch = Annotated[
    dict[str, Any] | None,
    _Optional(_Packed(_REF_BATCH.check_form, _REF_BATCH.check, _pack_compressed)),
]
Theta = Annotated[np.ndarray, _Array(frozenset({"float32"}), ndim=1, max_len=MAX_THETA)]
NoveltyArray = Annotated[
    np.ndarray, _Array(frozenset({"float64"}), ndim=1, max_len=MAX_QUERY_BCS, lo=0.0)
]


def _wire_ints(task_id: Any, noise_index: Any, sign: Any, episode_seed: Any) -> bool:
    """Whether a task's fields are plain ints in the wire's ranges (the common case, fast)."""
    return (
        type(task_id) is type(noise_index) is type(sign) is type(episode_seed) is int
        and min(task_id, noise_index, episode_seed) >= 0
        and max(task_id, noise_index, episode_seed) <= MAX_INT
        and -1 <= sign <= 1
    )


def _wire_task(task_id: Any, noise_index: Any, sign: Any, episode_seed: Any, where: str) -> Task:
    """A Task of wire ints (ids and seed in [0, MAX_INT], sign in -1..1), else WireError."""
    if _wire_ints(task_id, noise_index, sign, episode_seed):
        return Task(task_id, noise_index, sign, episode_seed)
    ids = {"task_id": task_id, "noise_index": noise_index, "episode_seed": episode_seed}
    checked = {name: _Int(0).check(v, f"{where}Task.{name}") for name, v in ids.items()}
    return Task(sign=_Int(-1, 1).check(sign, f"{where}Task.sign"), **checked)


class _TaskCodec(_Codec):
    """A ``common.tasks.Task`` as ``[task_id, noise_index, sign, episode_seed]``."""

    def check(self, value: Any, where: str) -> Task:
        if not isinstance(value, Task):
            raise WireError(f"{where}: expected a Task, got {type(value).__name__}")
        fields = value.task_id, value.noise_index, value.sign, value.episode_seed
        return value if _wire_ints(*fields) else _wire_task(*fields, f"{where}: ")

    def decode(self, raw: Any, where: str) -> Task:
        if not isinstance(raw, list) or len(raw) != 4:
            raise WireError(
                f"{where}: expected [task_id, noise_index, sign, episode_seed], got {raw!r:.80}"
            )
        task_id, noise_index, sign, episode_seed = raw
        return _wire_task(task_id, noise_index, sign, episode_seed, f"{where}: ")

    def encode(self, value: Task) -> list[int]:
        return [value.task_id, value.noise_index, value.sign, value.episode_seed]
