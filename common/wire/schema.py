"""The wire's schema version, its bounds and its error, which every other wire module
checks against."""

from __future__ import annotations

from typing import Final

from common.limits import (
    MAX_TASKS,
)

SCHEMA_VERSION: Final = 2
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


class WireError(ValueError):
    """A payload, key or message value that does not follow the nsres wire format."""


class VersionError(WireError):
    """A message of another schema version: its sender runs another nsres version."""
