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
    nsres/R/archive/novelty/<id> one replica's own novelty queryable (<id>: its zenoh id)
    nsres/R/archive/add          archive queryable: ArchiveAdd -> ArchiveAck
    nsres/R/archive/info         archive queryable -> ArchiveInfo
    nsres/R/archive/records      archive queryable: ArchiveFetch -> ArchiveRecords (replicas)
    nsres/R/archive/head         master queryable -> ArchiveHead (its archive chain's head)
    nsres/R/status               master publishes Status
    nsres/R/alive/<role>/<id>    liveliness tokens (role: master, archive, worker)

A queryable that cannot serve a query answers with an :class:`Error` message.
"""

from __future__ import annotations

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
from common.wire import arrays, codecs, describing, keys, messages, schema
from common.wire.arrays import BcForm, digest, pack_array, pack_bc, unpack_array, unpack_bc
from common.wire.codecs import (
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
)
from common.wire.describing import describe, describe_payload, foreign_note, zenoh_cli_decoder
from common.wire.keys import (
    PREFIX,
    ROLES,
    KeyParts,
    alive_key,
    alive_keys,
    alive_role_key,
    all_keys,
    all_specs_key,
    archive_add_key,
    archive_head_key,
    archive_info_key,
    archive_records_key,
    check_id,
    check_run,
    claim_key,
    claims_key,
    current_job_key,
    job_key,
    novelty_key,
    parse_key,
    replica_novelty_key,
    result_key,
    results_key,
    run_keys,
    safe_id,
    spec_key,
    status_key,
)
from common.wire.messages import (
    MESSAGE_TYPES,
    ArchiveAck,
    ArchiveAdd,
    ArchiveFetch,
    ArchiveHead,
    ArchiveInfo,
    ArchiveRecords,
    Claim,
    Error,
    Grant,
    Job,
    Message,
    NoveltyQuery,
    NoveltyReply,
    Result,
    Spec,
    Status,
    decode,
)
from common.wire.schema import (
    BUSY,
    MAX_CLAIM,
    MAX_CONFIG_DEPTH,
    MAX_CONTAINERS,
    MAX_FETCH_BCS,
    MAX_INFLATE,
    MAX_LAST_RETURNS,
    MAX_MAP_LEN,
    MAX_NDIM,
    MAX_PAYLOAD,
    MAX_QUERY_BCS,
    MAX_TEXT,
    RUN_OVER,
    SCHEMA_VERSION,
    VersionError,
    WireError,
)

__all__ = [
    "BC_DTYPES",
    "BUSY",
    "ID_PATTERN",
    "MAX_BC_DIM",
    "MAX_BC_STEPS",
    "MAX_CLAIM",
    "MAX_CONFIG_DEPTH",
    "MAX_CONTAINERS",
    "MAX_FETCH_BCS",
    "MAX_INFLATE",
    "MAX_INT",
    "MAX_K",
    "MAX_LAST_RETURNS",
    "MAX_MAP_LEN",
    "MAX_NDIM",
    "MAX_PAYLOAD",
    "MAX_QUERY_BCS",
    "MAX_TASKS",
    "MAX_TEXT",
    "MAX_THETA",
    "MESSAGE_TYPES",
    "PREFIX",
    "ROLES",
    "RUN_ID_PATTERN",
    "RUN_OVER",
    "SCHEMA_VERSION",
    "ArchiveAck",
    "ArchiveAdd",
    "ArchiveFetch",
    "ArchiveHead",
    "ArchiveInfo",
    "ArchiveRecords",
    "BcForm",
    "Claim",
    "Digest",
    "Error",
    "Finite",
    "Grant",
    "Ident",
    "Job",
    "KeyParts",
    "Message",
    "NonNegFinite",
    "NonNegInt",
    "NoveltyArray",
    "NoveltyQuery",
    "NoveltyReply",
    "PackedBc",
    "PackedRefBatch",
    "Phase",
    "PhaseField",
    "PositiveFinite",
    "PositiveInt",
    "Result",
    "RunId",
    "Spec",
    "Status",
    "Task",
    "Text",
    "Theta",
    "VersionError",
    "WireError",
    "alive_key",
    "alive_keys",
    "alive_role_key",
    "all_keys",
    "all_specs_key",
    "archive_add_key",
    "archive_head_key",
    "archive_info_key",
    "archive_records_key",
    "arrays",
    "check_id",
    "check_run",
    "claim_key",
    "claims_key",
    "codecs",
    "current_job_key",
    "decode",
    "describe",
    "describe_payload",
    "describing",
    "digest",
    "foreign_note",
    "job_key",
    "keys",
    "messages",
    "novelty_key",
    "pack_array",
    "pack_bc",
    "parse_key",
    "replica_novelty_key",
    "result_key",
    "results_key",
    "run_keys",
    "safe_id",
    "schema",
    "spec_key",
    "status_key",
    "unpack_array",
    "unpack_bc",
    "zenoh_cli_decoder",
]
