"""Run ids, worker ids and every key expression of the nsres key space, built and parsed."""

from __future__ import annotations

import functools
import re
from typing import Final, NamedTuple

from common.limits import (
    ID_PATTERN,
    RUN_ID_PATTERN,
)
from common.wire.schema import WireError

ROLES: Final = ("master", "archive", "worker")
"""Roles that declare liveliness tokens."""

PREFIX: Final = "nsres"
"""First chunk of every nsres key expression."""

_RUN_RE = re.compile(RUN_ID_PATTERN)
_ID_RE = re.compile(ID_PATTERN)


@functools.lru_cache(maxsize=4096)
def _matches(pattern: re.Pattern[str], text: str) -> bool:
    """Whether text matches pattern whole (the ids of a run recur in every message)."""
    return pattern.fullmatch(text) is not None


def check_run(value: object, what: str = "run") -> str:
    """Return ``value`` if it is a valid run id (:data:`RUN_ID_PATTERN`), else raise."""
    if not isinstance(value, str) or not _matches(_RUN_RE, value):
        raise WireError(f"{what}: {value!r:.80} is not a valid run id ({RUN_ID_PATTERN})")
    return value


def check_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid worker/liveliness id (:data:`ID_PATTERN`)."""
    if not isinstance(value, str) or not _matches(_ID_RE, value):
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


def replica_novelty_key(run: str, replica: str) -> str:
    """Key of one replica's own novelty queryable (its zenoh id), where a client sends the
    queries it shares out to that replica."""
    return f"{novelty_key(run)}/{check_id(replica, 'replica')}"


def archive_head_key(run: str) -> str:
    """Key of the master's queryable returning its ArchiveHead (the archive's chain head)."""
    return f"{_run_prefix(run)}/archive/head"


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
        own_novelty = len(chunks) == 2 and chunks[0] == "novelty" and _ID_RE.fullmatch(chunks[1])
        return chunks in (["novelty"], ["add"], ["info"], ["records"], ["head"]) or bool(
            own_novelty
        )
    if kind == "alive":
        return len(chunks) == 2 and chunks[0] in ROLES and bool(_ID_RE.fullmatch(chunks[1]))
    return False


def parse_key(key: object) -> KeyParts:
    """Split a concrete nsres key into (run, kind, rest); raise WireError on foreign keys."""
    return _parse_key(str(key))


@functools.lru_cache(maxsize=4096)
def _parse_key(key: str) -> KeyParts:
    """:func:`parse_key` of a string, remembered: a run's few hundred keys recur."""
    if "*" in key:
        raise WireError(f"key {key!s:.120} is a wildcard expression, not a key")
    parts = str(key).split("/", 3)
    if len(parts) < 3 or parts[0] != PREFIX:
        raise WireError(f"key {key!s:.120} is not an nsres key ({PREFIX}/<run>/<kind>...)")
    run, kind = check_run(parts[1], f"key {key!s:.120}: run"), parts[2]
    rest = parts[3] if len(parts) == 4 else ""
    if not _rest_ok(kind, rest):
        raise WireError(f"key {key!s:.120}: unknown kind {kind!r} or bad suffix {rest!r}")
    return KeyParts(run, kind, rest)
