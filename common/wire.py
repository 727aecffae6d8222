"""The nsres wire format: every key expression and message type, defined once.

NSR-ES (Conti et al. 2018, "Improving Exploration in Evolution Strategies for Deep
Reinforcement Learning via a Population of Novelty-Seeking Agents", NeurIPS) runs as a
master, an archive and many workers that talk over Eclipse Zenoh.  This module alone
defines what travels between them; it never imports zenoh.

Encoding.  A message is a frozen dataclass encoded as one msgpack map holding ``v`` (the
schema version, :data:`SCHEMA_VERSION`), ``type`` (the class name), ``run`` (the run id) and
one entry per field.  numpy arrays travel as ``{dtype, shape, data}`` maps: little-endian,
C order, dtype from an allow-list, optionally zlib-compressed (``z: true``) and, for uint8
RAM sequences, delta-coded along time (``delta: "sub"``).  Pickle is never used.

Arrays in messages.  ``Job.theta`` and the novelty arrays are numpy arrays.  BCs and the
reference batch stay in their packed wire form (a dict from :func:`pack_bc` /
:func:`pack_array`), so a master holding thousands of Results keeps them compressed; use
:func:`unpack_bc` / :func:`unpack_array` to get the array.  Passing an ndarray where a
packed form is expected packs it.

Validation.  Building a message validates it (``__post_init__``), so an invalid message
can neither be sent nor received.  :meth:`Message.from_bytes` checks the structure (size,
msgpack, version, type, field names, array maps) and then builds the dataclass.  Every
problem raises :class:`WireError` naming the message, the field and what is wrong.  The
field names must match exactly (none missing, none unknown), so adding or dropping a field
takes a new :data:`SCHEMA_VERSION`, which every peer of a run must then speak.

Bounded decoding.  msgpack runs with limits taken from the schema (string, binary, array
and map lengths, and :data:`MAX_CONTAINERS` arrays and maps in all), and the packed arrays
of one message may inflate to :data:`MAX_INFLATE` bytes in all, counted from their headers
before anything is inflated.  A packed array is inflated once: a message that is used at
once (NoveltyQuery, ArchiveAdd, Spec) keeps the array it validated, and :func:`unpack_bc`
hands it back; a Result, which the master holds by the thousand, is checked by streaming
through its data and keeps only the compressed form.

Key space (``R`` is a run id matching :data:`RUN_ID_PATTERN`)::

    nsres/R/spec                 master queryable -> Spec (also put once at start)
    nsres/R/job                  master publishes Job
    nsres/R/job/current          master queryable -> current Job (late joiners)
    nsres/R/claim/<worker>       master queryable: Claim -> Grant (also bare nsres/R/claim)
    nsres/R/result/<worker>      worker publishes Result
    nsres/R/archive/novelty      archive queryable: NoveltyQuery -> NoveltyReply
    nsres/R/archive/add          archive queryable: ArchiveAdd -> ArchiveAck
    nsres/R/archive/info         archive queryable -> ArchiveInfo
    nsres/R/archive/records      archive queryable: ArchiveFetch -> ArchiveRecords (replicas)
    nsres/R/status               master publishes Status
    nsres/R/alive/<role>/<id>    liveliness tokens (role: master, archive, worker)

A queryable that cannot serve a query answers with an :class:`Error` message.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import numbers
import re
import threading
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from types import MappingProxyType
from typing import Annotated, Any, ClassVar, Final, NamedTuple, Self, get_type_hints

import msgpack
import numpy as np

from common.algorithm.tasks import Phase, Task
from common.limits import (
    BC_DTYPES,
    ID_PATTERN,
    MAX_BC_DIM,
    MAX_BC_STEPS,
    MAX_INT,
    MAX_K,
    MAX_TASKS,
    MAX_THETA,
    RUN_ID_PATTERN,
)

SCHEMA_VERSION: Final = 1
"""Version written in every message as ``v``; a decoder accepts only this version."""

MAX_PAYLOAD: Final = 256 * 2**20
"""Largest encoded message in bytes (zenoh's default max_message_size is 1 GiB)."""

MAX_CLAIM: Final = 1024
"""Most tasks one Claim may ask for and one Grant may hand out."""

MAX_QUERY_BCS: Final = 16
"""Most BCs in one NoveltyQuery (and entries in its NoveltyReply): a worker sends one, the
master its parents, in chunks of at most this many."""

MAX_FETCH_BCS: Final = 64
"""Most BCs in one ArchiveRecords reply (a replica catching up asks again for the rest)."""

MAX_INFLATE: Final = 64 * 2**20
"""Most bytes the packed arrays (BCs, reference batch) of one message may take unpacked."""

MAX_CONTAINERS: Final = MAX_TASKS + 4096
"""Most msgpack arrays and maps in one message (a Job's tasks are one array each)."""

MAX_MAP_LEN: Final = 1024
"""Most entries of one msgpack map (a message, an array map, a config section)."""

BUSY: Final = "busy"
"""First word of an Error reason that means "try again later" (a full queue)."""

RUN_OVER: Final = "run over"
"""First words of the master's Error answer on job/current once the run has ended."""

MAX_LAST_RETURNS: Final = 64
"""Most recent returns one Status may list."""

MAX_TEXT: Final = 4096
"""Longest free-text field (error reasons, paths), in characters."""

MAX_NDIM: Final = 8
"""Most dimensions of any array on the wire."""

MAX_CONFIG_DEPTH: Final = 16
"""Deepest nesting allowed inside Spec.config."""

ROLES: Final = ("master", "archive", "worker")
"""Roles that declare liveliness tokens."""

PREFIX: Final = "nsres"
"""First chunk of every nsres key expression."""

_RUN_RE = re.compile(RUN_ID_PATTERN)
_ID_RE = re.compile(ID_PATTERN)

# Wire dtype names and the exact (little-endian) numpy dtype each one means.
_DTYPES: Final[dict[str, np.dtype]] = {
    "uint8": np.dtype("|u1"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
}
_ARRAY_KEYS: Final = frozenset({"dtype", "shape", "data", "z", "delta"})


class WireError(ValueError):
    """A payload, key or message value that does not follow the nsres wire format."""


# ---------------------------------------------------------------------------- ids and keys


def check_run(value: object, what: str = "run") -> str:
    """Return ``value`` if it is a valid run id (:data:`RUN_ID_PATTERN`), else raise."""
    if not isinstance(value, str) or not _RUN_RE.fullmatch(value):
        raise WireError(f"{what}: {value!r:.80} is not a valid run id ({RUN_ID_PATTERN})")
    return value


def check_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid worker/liveliness id (:data:`ID_PATTERN`)."""
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        raise WireError(f"{what}: {value!r:.80} is not a valid id ({ID_PATTERN})")
    return value


def safe_id(text: str) -> str:
    """Turn arbitrary text (e.g. ``my host:1234``) into a valid id."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-")[:128] or "x"


def _run_prefix(run: str) -> str:
    return f"{PREFIX}/{check_run(run)}"


def spec_key(run: str) -> str:
    """Key of the master's Spec queryable (and its one-off put)."""
    return f"{_run_prefix(run)}/spec"


def job_key(run: str) -> str:
    """Key the master publishes Jobs on."""
    return f"{_run_prefix(run)}/job"


def current_job_key(run: str) -> str:
    """Key of the master's queryable that returns the current Job."""
    return f"{_run_prefix(run)}/job/current"


def claim_key(run: str, worker: str | None = None) -> str:
    """Key a worker sends its Claims on (``claim/<worker>``); bare ``claim`` without one."""
    bare = f"{_run_prefix(run)}/claim"
    return bare if worker is None else f"{bare}/{check_id(worker, 'worker')}"


def claims_key(run: str) -> str:
    """Key expression of the master's claim queryable: the bare key and every worker's."""
    return f"{_run_prefix(run)}/claim/**"


def result_key(run: str, worker: str) -> str:
    """Key one worker publishes its Results on."""
    return f"{_run_prefix(run)}/result/{check_id(worker, 'worker')}"


def results_key(run: str) -> str:
    """Wildcard matching every worker's result key."""
    return f"{_run_prefix(run)}/result/*"


def novelty_key(run: str) -> str:
    """Key of the archive's queryable: NoveltyQuery -> NoveltyReply."""
    return f"{_run_prefix(run)}/archive/novelty"


def archive_add_key(run: str) -> str:
    """Key of the archive's queryable: ArchiveAdd -> ArchiveAck."""
    return f"{_run_prefix(run)}/archive/add"


def archive_info_key(run: str) -> str:
    """Key of the archive's queryable returning ArchiveInfo."""
    return f"{_run_prefix(run)}/archive/info"


def archive_records_key(run: str) -> str:
    """Key of every archive replica's queryable: ArchiveFetch -> ArchiveRecords (catch-up)."""
    return f"{_run_prefix(run)}/archive/records"


def status_key(run: str) -> str:
    """Key the master publishes Status on."""
    return f"{_run_prefix(run)}/status"


def _alive_prefix(run: str, role: str) -> str:
    if role not in ROLES:
        raise WireError(f"role: {role!r} is not one of {', '.join(ROLES)}")
    return f"{_run_prefix(run)}/alive/{role}"


def alive_key(run: str, role: str, ident: str) -> str:
    """Liveliness token key of one process."""
    return f"{_alive_prefix(run, role)}/{check_id(ident, 'alive id')}"


def alive_role_key(run: str, role: str) -> str:
    """Wildcard matching the liveliness tokens of every process of one role."""
    return f"{_alive_prefix(run, role)}/*"


def alive_keys(run: str | None = None) -> str:
    """Wildcard matching every liveliness token of one run (of every run if None)."""
    return f"{_run_prefix(run) if run is not None else PREFIX + '/*'}/alive/**"


def run_keys(run: str) -> str:
    """Wildcard matching every key of one run."""
    return f"{_run_prefix(run)}/**"


def all_specs_key() -> str:
    """Wildcard matching the Spec key of every run."""
    return f"{PREFIX}/*/spec"


def all_keys() -> str:
    """Wildcard matching every nsres key of every run."""
    return f"{PREFIX}/**"


class KeyParts(NamedTuple):
    """A parsed nsres key ``nsres/<run>/<kind>[/<rest>]``; e.g. rest ``worker/w1``."""

    run: str
    kind: str
    rest: str


def _rest_ok(kind: str, rest: str) -> bool:
    chunks = rest.split("/") if rest else []
    if kind in ("spec", "status"):
        return not chunks
    if kind == "claim":
        return not chunks or (len(chunks) == 1 and bool(_ID_RE.fullmatch(chunks[0])))
    if kind == "job":
        return chunks in ([], ["current"])
    if kind == "result":
        return len(chunks) == 1 and bool(_ID_RE.fullmatch(chunks[0]))
    if kind == "archive":
        return chunks in (["novelty"], ["add"], ["info"], ["records"])
    if kind == "alive":
        return len(chunks) == 2 and chunks[0] in ROLES and bool(_ID_RE.fullmatch(chunks[1]))
    return False


def parse_key(key: object) -> KeyParts:
    """Split a concrete nsres key into (run, kind, rest); raise WireError on foreign keys."""
    parts = str(key).split("/", 3)
    if len(parts) < 3 or parts[0] != PREFIX:
        raise WireError(f"key {key!s:.120} is not an nsres key ({PREFIX}/<run>/<kind>...)")
    run, kind = check_run(parts[1], f"key {key!s:.120}: run"), parts[2]
    rest = parts[3] if len(parts) == 4 else ""
    if not _rest_ok(kind, rest):
        raise WireError(f"key {key!s:.120}: unknown kind {kind!r} or bad suffix {rest!r}")
    return KeyParts(run, kind, rest)


# ---------------------------------------------------------------------------- arrays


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
_STREAM_CHUNK: Final = 2**20  # bytes inflated at a time when only the length is checked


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


def _stream_length(data: bytes, nbytes: int, where: str) -> None:
    """Check that zlib data inflates to exactly nbytes, holding one chunk at a time."""
    inflater, total, tail = zlib.decompressobj(), 0, data
    try:
        while not inflater.eof and total <= nbytes:
            out = inflater.decompress(tail, _STREAM_CHUNK)
            tail = inflater.unconsumed_tail
            if not out and not tail:
                break
            total += len(out)
    except zlib.error as exc:
        raise WireError(f"{where}: corrupt zlib data ({exc})") from None
    if total != nbytes or not inflater.eof or inflater.unused_data:
        raise WireError(f"{where}: compressed data does not inflate to exactly {nbytes} bytes")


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
        nbytes = self.width * (self.max_rows or 1) * _DTYPES[self.dtype].itemsize
        return nbytes + nbytes // 1000 + 64


def digest(arr: np.ndarray) -> str:
    """Short blake2b digest (8 hex digits) of an array's dtype, shape and bytes."""
    arr = np.ascontiguousarray(arr)
    h = hashlib.blake2b(f"{arr.dtype.str}{arr.shape}".encode(), digest_size=4)
    h.update(arr.reshape(-1).view(np.uint8).data)
    return h.hexdigest()


# ---------------------------------------------------------------------------- field codecs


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

    keep: a decoded message keeps the array its check unpacked (see :func:`unpack_bc`);
    without it a uint8 array is checked by streaming and only the packed form is kept.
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
            _check_length(value, nbytes, where)
            return value
        array = self.validate(_unpack(value, where), where)  # checks length and values
        return _PackedArray(value, array) if self.keep else value


def _check_length(obj: dict[str, Any], nbytes: int, where: str) -> None:
    """The checks of :func:`_unpack` that do not need the data kept (uint8 arrays)."""
    data, compressed = obj["data"], obj.get("z", False)
    if not isinstance(data, bytes):
        raise WireError(f"{where}: data must be bytes, got {type(data).__name__}")
    if not isinstance(compressed, bool):
        raise WireError(f"{where}: z must be a bool, got {compressed!r:.40}")
    if compressed:
        _stream_length(data, nbytes, where)
    elif len(data) != nbytes:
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


# ---------------------------------------------------------------------------- tasks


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


# ---------------------------------------------------------------------------- messages

_REGISTRY: dict[str, type[Message]] = {}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and np.array_equal(a, b)
        )
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(map(_same, a, b))
    return bool(a == b)


@dataclass(frozen=True, kw_only=True, eq=False)
class Message:
    """Base of every nsres message: a frozen, validated dataclass with a msgpack form.

    run: the run id (see :data:`RUN_ID_PATTERN`); a message for another run is foreign.
    """

    TYPE: ClassVar[str] = "Message"
    run: RunId

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.TYPE = cls.__name__
        _REGISTRY[cls.TYPE] = cls

    def __post_init__(self) -> None:
        for name, codec in _codecs(type(self)):
            where = f"{self.TYPE}.{name}"
            object.__setattr__(self, name, codec.check(getattr(self, name), where))
        self._check()

    def _check(self) -> None:
        """Cross-field checks; subclasses override."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, n), getattr(other, n)) for n, _ in _codecs(type(self)))

    def to_bytes(self) -> bytes:
        """Encode as one msgpack map; raise WireError above :data:`MAX_PAYLOAD`."""
        body: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self.TYPE}
        for name, codec in _codecs(type(self)):
            body[name] = codec.encode(getattr(self, name))
        data = msgpack.packb(body, use_bin_type=True)
        if len(data) > MAX_PAYLOAD:
            raise WireError(f"{self.TYPE}: encoded size {len(data)} bytes > MAX_PAYLOAD")
        return data

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Decode and validate; called on ``Message`` itself, dispatch on ``type``."""
        body = _unpack_body(payload)
        target = _message_class(body)
        if cls is not Message and target is not cls:
            raise WireError(f"expected a {cls.TYPE} message, got {target.TYPE}")
        with _inflate_budget():
            return target._from_body(body)  # type: ignore[return-value]

    @classmethod
    def _from_body(cls, body: dict[str, Any]) -> Self:
        codecs = _codecs(cls)
        names = {name for name, _ in codecs}
        missing = sorted(names - set(body))
        extra = sorted(map(str, set(body) - names - {"v", "type"}))
        problems = [f"missing field(s) {', '.join(missing)}"] if missing else []
        problems += [f"unexpected field(s) {', '.join(extra)}"] if extra else []
        if problems:
            raise WireError(f"{cls.TYPE}: {'; '.join(problems)}")
        values = {name: codec.decode(body[name], f"{cls.TYPE}.{name}") for name, codec in codecs}
        return cls(**values)


def _codecs(cls: type) -> tuple[tuple[str, _Codec], ...]:
    """Each field's name and codec, from its Annotated type hint (built once per class)."""
    codecs = _CODECS.get(cls)
    if codecs is None:
        codecs = _CODECS[cls] = _field_codecs(cls)
    return codecs


_CODECS: dict[type, tuple[tuple[str, _Codec], ...]] = {}


def _field_codecs(cls: type) -> tuple[tuple[str, _Codec], ...]:
    hints = get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        codecs = [m for m in getattr(hints[f.name], "__metadata__", ()) if isinstance(m, _Codec)]
        if not codecs:
            raise TypeError(f"{cls.__name__}.{f.name} has no wire codec")
        out.append((f.name, codecs[0]))
    return tuple(out)


def _unpack_body(payload: object) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise WireError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) == 0:
        raise WireError("payload is empty")
    if len(payload) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(payload)} bytes > MAX_PAYLOAD={MAX_PAYLOAD}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True, **_unpack_limits())
    except msgpack.ExtraData:
        raise WireError("not valid msgpack: trailing bytes after the message") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise WireError(f"not valid msgpack: {exc or type(exc).__name__}") from None
    if not isinstance(body, dict):
        raise WireError(f"expected a msgpack map, got {type(body).__name__}")
    return body


def _unpack_limits() -> dict[str, Any]:
    """msgpack limits from the schema, and hooks that count every array and map."""
    left = [MAX_CONTAINERS]

    def count(obj: Any) -> Any:
        left[0] -= 1
        if left[0] < 0:
            raise ValueError(f"more than MAX_CONTAINERS={MAX_CONTAINERS} arrays and maps")
        return obj

    return {
        "max_str_len": 4 * MAX_TEXT,  # UTF-8 takes at most 4 bytes a character
        "max_bin_len": MAX_PAYLOAD,
        "max_array_len": max(MAX_TASKS, MAX_CLAIM, MAX_QUERY_BCS),
        "max_map_len": MAX_MAP_LEN,
        "max_ext_len": 64,  # no field takes one: refused by the schema, naming the field
        "list_hook": count,
        "object_hook": count,
    }


def _message_class(body: dict[str, Any]) -> type[Message]:
    version = body.get("v")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise WireError(
            f"unsupported schema version {version!r:.40} (this build speaks v{SCHEMA_VERSION})"
        )
    kind = body.get("type")
    if not isinstance(kind, str) or kind not in _REGISTRY:
        raise WireError(f"unknown message type {kind!r:.80}")
    return _REGISTRY[kind]


def decode(payload: bytes | bytearray | memoryview) -> Message:
    """Decode any nsres message, dispatching on its ``type``."""
    return Message.from_bytes(payload)


@dataclass(frozen=True, kw_only=True, eq=False)
class Spec(Message):
    """The run's fixed description, served by the master at ``nsres/R/spec``.

    config: the resolved experiment config (map with str keys and plain values).
    num_params: length of θ (1..MAX_THETA); every Job's θ has this length.
    ref_batch: packed VBN reference batch (uint8 or float32, zlib), or None (non-Atari).
    created: unix time the run was created (seconds, ≥ 0).
    """

    config: Annotated[dict[str, Any], _ConfigCodec()]
    num_params: Annotated[int, _Int(1, MAX_THETA)]
    ref_batch: PackedRefBatch
    created: NonNegFinite


@dataclass(frozen=True, kw_only=True, eq=False)
class Job(Message):
    """A batch of episodes for one parent θ, published on ``nsres/R/job``.

    job_id: id of this job, monotonic per run (≥ 0).
    generation: ES generation the job belongs to (≥ 0).
    phase: init, train or eval (see :class:`Phase`; never done).
    parent: index of the meta-population member θ belongs to (≥ 0).
    theta: the parent's parameters, float32 1-D (≤ MAX_THETA); see :meth:`validate_against`.
    archive_version: archive snapshot size novelty must be computed against (≥ 0).
    tasks: the episodes to run (≤ MAX_TASKS, unique task ids).
    sigma: perturbation scale σ (finite, > 0).
    timestep_limit: most environment steps per episode (> 0).
    """

    job_id: NonNegInt
    generation: NonNegInt
    phase: PhaseField
    parent: NonNegInt
    theta: Theta
    archive_version: NonNegInt
    tasks: Annotated[tuple[Task, ...], _Seq(_TaskCodec(), MAX_TASKS)]
    sigma: PositiveFinite
    timestep_limit: PositiveInt

    def _check(self) -> None:
        if self.phase is Phase.DONE:
            raise WireError("Job.phase: 'done' is a Status phase, not a job's")
        ids = [t.task_id for t in self.tasks]
        if len(set(ids)) != len(ids):
            raise WireError("Job.tasks: task ids are not unique")

    def validate_against(self, spec: Spec) -> None:
        """Raise WireError unless this job is for ``spec``'s run and θ has its length."""
        if self.run != spec.run:
            raise WireError(f"Job.run: {self.run!r} but the spec is for run {spec.run!r}")
        if self.theta.size != spec.num_params:
            raise WireError(
                f"Job.theta: {self.theta.size} parameters but the spec says {spec.num_params}"
            )


@dataclass(frozen=True, kw_only=True, eq=False)
class Claim(Message):
    """A worker asking the master for tasks (query payload on ``nsres/R/claim``).

    worker: the worker's id.
    job_id: the job the worker holds.
    max_tasks: most tasks the worker wants now (1..MAX_CLAIM).
    """

    worker: Ident
    job_id: NonNegInt
    max_tasks: Annotated[int, _Int(1, MAX_CLAIM)]


@dataclass(frozen=True, kw_only=True, eq=False)
class Grant(Message):
    """The master's answer to a Claim.

    job_id: the job the tasks belong to.
    task_ids: granted task ids (≤ MAX_CLAIM, unique); empty means nothing to do now.
    lease_s: seconds after which unfinished tasks may go to another worker (> 0).
    """

    job_id: NonNegInt
    task_ids: Annotated[tuple[int, ...], _Seq(_Int(0), MAX_CLAIM)]
    lease_s: PositiveFinite

    def _check(self) -> None:
        if len(set(self.task_ids)) != len(self.task_ids):
            raise WireError("Grant.task_ids: task ids are not unique")


@dataclass(frozen=True, kw_only=True, eq=False)
class Result(Message):
    """One finished episode, published on ``nsres/R/result/<worker>``.

    worker: the worker's id (the master checks it matches the key).
    job_id, generation, task_id: which task this is (each ≥ 0).
    episode_return: the episode's total reward F (finite).
    length: environment steps taken (≥ 0).
    bc: the behaviour characterisation, packed by :func:`pack_bc`, or None.
    knn: kNN novelty N(θ, A) of the BC: mean distance to its k nearest archive BCs (≥ 0).
    lid: local-intrinsic-dimensionality novelty of the BC (finite, ≥ 0).
    steps_per_s: environment throughput of this episode (finite, ≥ 0); informational, nsres
        reads it nowhere (kept: a v1 decoder needs every field, see :meth:`Message._from_body`).
    """

    worker: Ident
    job_id: NonNegInt
    generation: NonNegInt
    task_id: NonNegInt
    episode_return: Finite
    length: NonNegInt
    bc: Annotated[dict[str, Any] | None, _Optional(_LEAN_BC)]
    knn: NonNegFinite
    lid: NonNegFinite
    steps_per_s: NonNegFinite


@dataclass(frozen=True, kw_only=True, eq=False)
class NoveltyQuery(Message):
    """Ask the archive how novel some BCs are (query payload on ``nsres/R/archive/novelty``).

    version: archive snapshot to measure against (≥ 0): only its first ``version``
        entries count, so every worker of a generation sees the same archive.
    k: number of nearest neighbours (1..MAX_K).
    bcs: the packed BCs to score (1..MAX_QUERY_BCS).
    exclude: None, or one archive index per BC to leave out (-1 = none), for the
        leave-one-out novelty of a parent already in the archive.
    """

    version: NonNegInt
    k: Annotated[int, _Int(1, MAX_K)]
    bcs: Annotated[tuple[dict[str, Any], ...], _Seq(_PACKED_BC, MAX_QUERY_BCS, min_len=1)]
    exclude: Annotated[tuple[int, ...] | None, _Optional(_Seq(_Int(-1), MAX_QUERY_BCS))]

    def _check(self) -> None:
        if self.exclude is not None and len(self.exclude) != len(self.bcs):
            raise WireError(
                f"NoveltyQuery.exclude: {len(self.exclude)} entries for {len(self.bcs)} BCs"
            )


@dataclass(frozen=True, kw_only=True, eq=False)
class NoveltyReply(Message):
    """The archive's answer to a NoveltyQuery: one entry per queried BC.

    version: the archive snapshot size actually used.
    knn: kNN novelty per BC (float64 1-D, finite, ≥ 0).
    lid: LID novelty per BC (float64 1-D, finite, ≥ 0, same length as knn).
    """

    version: NonNegInt
    knn: NoveltyArray
    lid: NoveltyArray

    def _check(self) -> None:
        if self.knn.shape != self.lid.shape:
            raise WireError(f"NoveltyReply: knn has {self.knn.size} entries, lid {self.lid.size}")


@dataclass(frozen=True, kw_only=True, eq=False)
class ArchiveAdd(Message):
    """Store a BC at a given index (query payload on ``nsres/R/archive/add``).

    index: the archive index this BC must get (≥ 0); makes adds idempotent.
    bc: the packed BC to store.
    generation: generation that produced it (≥ 0).
    parent: meta-population member that produced it (≥ 0).
    """

    index: NonNegInt
    bc: PackedBc
    generation: NonNegInt
    parent: NonNegInt


@dataclass(frozen=True, kw_only=True, eq=False)
class ArchiveAck(Message):
    """The archive's answer to ArchiveAdd, sent once the BC is durably written.

    index: the index added.
    size: archive size after the add.
    duplicate: True if this index already held this very BC (nothing was written).
    """

    index: NonNegInt
    size: NonNegInt
    duplicate: Annotated[bool, _Bool()]


@dataclass(frozen=True, kw_only=True, eq=False)
class ArchiveInfo(Message):
    """The archive's description (reply on ``nsres/R/archive/info``).

    size: number of BCs stored.
    k: default k used for novelty, or 0 if none; the archive has none (each NoveltyQuery
        names its k), so it is always 0, kept only because a v1 decoder needs every field.
    path: where the archive lives on disk (informational, ≤ MAX_TEXT).
    """

    size: NonNegInt
    k: NonNegInt
    path: Text


@dataclass(frozen=True, kw_only=True, eq=False)
class ArchiveFetch(Message):
    """A replica catching up asks its peers for records (query on ``nsres/R/archive/records``).

    start: the first archive index wanted (≥ 0): the asker's own size.
    """

    start: NonNegInt


@dataclass(frozen=True, kw_only=True, eq=False)
class ArchiveRecords(Message):
    """A replica's answer to ArchiveFetch: the BCs it holds from ``start`` on, in index order.

    start: index of the first BC in ``bcs`` (the fetch's start).
    size: how many BCs the answering replica holds (≥ start + len(bcs) when bcs is not
        empty; below start when it holds fewer than the asker).
    bcs: the packed BCs of indices start, start + 1, … (≤ MAX_FETCH_BCS; may be empty).
    """

    start: NonNegInt
    size: NonNegInt
    bcs: Annotated[tuple[dict[str, Any], ...], _Seq(_PACKED_BC, MAX_FETCH_BCS)]

    def _check(self) -> None:
        if self.bcs and self.start + len(self.bcs) > self.size:
            raise WireError(
                f"ArchiveRecords: {len(self.bcs)} BCs from {self.start} exceed size {self.size}"
            )


@dataclass(frozen=True, kw_only=True, eq=False)
class Status(Message):
    """Progress of the run, published by the master on ``nsres/R/status``.

    generation: current generation.
    phase: current phase; done once the run is over.
    done: tasks finished in the current job.
    total: tasks in the current job.
    workers: workers currently alive.
    archive_size: BCs in the archive.
    last_returns: most recent episode returns (≤ MAX_LAST_RETURNS, finite).
    best_return: best episode return of the run so far, any phase (finite; 0 before any).
    elapsed_s: seconds since the run started (finite, ≥ 0); informational, nsres reads it
        nowhere (kept: a v1 decoder needs every field).
    """

    generation: NonNegInt
    phase: PhaseField
    done: NonNegInt
    total: NonNegInt
    workers: NonNegInt
    archive_size: NonNegInt
    last_returns: Annotated[tuple[float, ...], _Seq(_Float(), MAX_LAST_RETURNS)]
    best_return: Finite
    elapsed_s: NonNegFinite


@dataclass(frozen=True, kw_only=True, eq=False)
class Error(Message):
    """Answer to a query that could not be served.

    reason: one human-readable line saying why (≤ MAX_TEXT characters).
    """

    reason: Text


MESSAGE_TYPES: Final[Mapping[str, type[Message]]] = MappingProxyType(_REGISTRY)
"""Every message class by its ``type`` name."""


# ---------------------------------------------------------------------------- describing


def _is_packed(value: object) -> bool:
    return isinstance(value, dict) and {"dtype", "shape", "data"} <= set(value)


def _summary(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype}{list(value.shape)}#{digest(value)}"
    if _is_packed(value):
        arr, size = _unpack(value, "array"), len(value["data"])
        return f"{arr.dtype}{list(arr.shape)}#{digest(arr)}({size}B)"
    if isinstance(value, Task):
        return f"({value.task_id},{value.noise_index},{value.sign:+d},{value.episode_seed})"
    if isinstance(value, tuple):
        if len(value) > 4:
            return f"[{len(value)} items: {_summary(value[0])}, ...]"
        return "[" + ", ".join(map(_summary, value)) + "]"
    if isinstance(value, Mapping):
        blob = msgpack.packb(value, use_bin_type=True)
        return f"{{{len(value)} keys}}#{hashlib.blake2b(blob, digest_size=4).hexdigest()}"
    if isinstance(value, float):
        return f"{value:.10g}"
    if isinstance(value, str) and not _ID_RE.fullmatch(value):
        return repr(value)
    return str(value)


def describe(msg: Message) -> str:
    """One readable line: type and fields, arrays as dtype[shape]#digest."""
    fields = " ".join(f"{name}={_summary(getattr(msg, name))}" for name, _ in _codecs(type(msg)))
    return f"{msg.TYPE} {fields}"


def describe_payload(payload: bytes) -> str:
    """Like :func:`describe` on raw bytes, but never raises: a bad payload says why."""
    try:
        return describe(decode(payload))
    except WireError as exc:
        return f"<rejected: {exc}>"


def zenoh_cli_decoder(key: object, value: bytes) -> str:
    """Decoder for zenoh-cli (entry point group ``zenoh_cli.codecs.decoders``).

    zenoh-cli 0.7.0 calls ``decoder(sample.key_expr, sample.payload.to_bytes())``: the key is
    a ``zenoh.KeyExpr``, not a str, and is not used.  A bad payload prints ``<rejected: ...>``.
    """
    return describe_payload(value)
