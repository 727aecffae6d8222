"""The messages: a frozen dataclass per type, validated on construction, encoded as one
bounded msgpack map with the schema version, the type and the run id."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Annotated, Any, ClassVar, Final, Self, get_type_hints

import msgpack

from common.algorithm.tasks import Phase, Task
from common.limits import (
    MAX_K,
    MAX_TASKS,
    MAX_THETA,
)
from common.portable import same
from common.wire.arrays import BcForm, _inflate_budget
from common.wire.codecs import (
    _LEAN_BC,
    _PACKED_BC,
    Digest,
    Finite,
    Ident,
    NonNegFinite,
    NonNegInt,
    NoveltyArray,
    PackedBc,
    PackedRefBatch,
    PhaseField,
    PositiveFinite,
    PositiveInt,
    RunId,
    Text,
    Theta,
    _Bool,
    _Codec,
    _ConfigCodec,
    _Float,
    _Int,
    _Optional,
    _Seq,
    _TaskCodec,
)
from common.wire.schema import (
    MAX_CLAIM,
    MAX_CONTAINERS,
    MAX_FETCH_BCS,
    MAX_LAST_RETURNS,
    MAX_MAP_LEN,
    MAX_PAYLOAD,
    MAX_QUERY_BCS,
    MAX_TEXT,
    SCHEMA_VERSION,
    VersionError,
    WireError,
)

_REGISTRY: dict[str, type[Message]] = {}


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
        return all(same(getattr(self, n), getattr(other, n)) for n, _ in _codecs(type(self)))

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
        raise WireError(f"not valid msgpack: {str(exc) or type(exc).__name__}") from None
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
        raise VersionError(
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
    bc_form: what every BC of the run looks like, as :meth:`BcForm.describe` writes it
        (``uint8[1..5000, 128]``, ``float32[2]``), or empty if not stated; the archive
        checks each novelty query's BCs against it before it computes anything.
    """

    config: Annotated[dict[str, Any], _ConfigCodec()]
    num_params: Annotated[int, _Int(1, MAX_THETA)]
    ref_batch: PackedRefBatch
    created: NonNegFinite
    bc_form: Text = ""

    def _check(self) -> None:
        if self.bc_form:
            BcForm.parse(self.bc_form)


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


@dataclass(frozen=True, kw_only=True, eq=False)
class NoveltyQuery(Message):
    """Ask the archive how novel some BCs are (query payload on ``nsres/R/archive/novelty``).

    version: archive snapshot to measure against (≥ 0): only its first ``version``
        entries count, so every worker of a generation sees the same archive.
    k: number of nearest neighbours (1..MAX_K).
    bcs: the packed BCs to score (1..MAX_QUERY_BCS).
    exclude: None, or one archive index per BC to leave out (-1 = none), for the
        leave-one-out novelty of a parent already in the archive.
    lid_clip: clip each LID to [0, d] (the run's ``novelty.lid_clip``).
    """

    version: NonNegInt
    k: Annotated[int, _Int(1, MAX_K)]
    bcs: Annotated[tuple[dict[str, Any], ...], _Seq(_PACKED_BC, MAX_QUERY_BCS, min_len=1)]
    exclude: Annotated[tuple[int, ...] | None, _Optional(_Seq(_Int(-1), MAX_QUERY_BCS))]
    lid_clip: Annotated[bool, _Bool()]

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
    chain: the master's chain head h_index over the archive's first ``index`` BCs (32
        bytes, ``common.protocols.chain``): a replica takes the BC only if its own first
        ``index`` records have this head.
    """

    index: NonNegInt
    bc: PackedBc
    generation: NonNegInt
    parent: NonNegInt
    chain: Digest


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
    path: where the archive lives on disk (informational, ≤ MAX_TEXT).
    answered: novelty queries this replica has answered since it started.
    """

    size: NonNegInt
    path: Text
    answered: NonNegInt = 0


@dataclass(frozen=True, kw_only=True, eq=False)
class ArchiveHead(Message):
    """The master's chain head (reply on ``nsres/R/archive/head``): the archive it has built
    holds ``size`` BCs whose chain head is ``chain`` (``common.protocols.chain``).
    """

    size: NonNegInt
    chain: Digest


@dataclass(frozen=True, kw_only=True, eq=False)
class ArchiveFetch(Message):
    """A replica catching up asks its peers for records (query on ``nsres/R/archive/records``).

    start: the first archive index wanted (≥ 0): the asker's own size.
    stop: the index to stop before (what the master says exists), or None for no bound.
    """

    start: NonNegInt
    stop: Annotated[int | None, _Optional(_Int(0))] = None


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
    eligible: of those, the workers the master has not banned for lying.
    archive_size: BCs in the archive.
    last_returns: most recent episode returns (≤ MAX_LAST_RETURNS, finite).
    best_return: best episode return of the run so far, any phase (finite; 0 before any).
    """

    generation: NonNegInt
    phase: PhaseField
    done: NonNegInt
    total: NonNegInt
    workers: NonNegInt
    eligible: NonNegInt
    archive_size: NonNegInt
    last_returns: Annotated[tuple[float, ...], _Seq(_Float(), MAX_LAST_RETURNS)]
    best_return: Finite


@dataclass(frozen=True, kw_only=True, eq=False)
class Error(Message):
    """Answer to a query that could not be served.

    reason: one human-readable line saying why (≤ MAX_TEXT characters).
    """

    reason: Text


MESSAGE_TYPES: Final[Mapping[str, type[Message]]] = MappingProxyType(_REGISTRY)
"""Every message class by its ``type`` name."""
