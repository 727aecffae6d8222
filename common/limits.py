"""Every bound nsres puts on a run's values, stated once.

The config refuses at load what the wire would refuse in flight, so both import these: a
config whose ``novelty.k`` or ``env.timestep_limit`` no message could carry fails when it
is read, naming its field, instead of stalling a run later.
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "BC_DTYPES",
    "ID_PATTERN",
    "MAX_BC_DIM",
    "MAX_BC_STEPS",
    "MAX_INT",
    "MAX_K",
    "MAX_NOISE_TABLE",
    "MAX_REF_BATCH",
    "MAX_TASKS",
    "MAX_THETA",
    "RUN_ID_PATTERN",
]

RUN_ID_PATTERN: Final = r"[A-Za-z0-9_-]{1,64}"
"""Run ids: one key-expression chunk, no wildcards, no dots."""

ID_PATTERN: Final = r"[A-Za-z0-9_.-]{1,128}"
"""Worker ids and liveliness ids (dots allowed, for host names)."""

MAX_INT: Final = 2**63 - 1
"""Largest integer on the wire: ids, counters and seeds fit an int64."""

MAX_K: Final = 10_000
"""Largest k for k-nearest-neighbour novelty (eqs. 5–6)."""

MAX_BC_STEPS: Final = 100_000
"""Most rows (time steps) of a 2-D BC, or entries of a 1-D BC; so also the largest
``env.timestep_limit``, since a RAM-sequence BC has one row per step."""

MAX_BC_DIM: Final = 1024
"""Most columns of a 2-D BC (Atari RAM has 128)."""

MAX_TASKS: Final = 100_000
"""Most tasks in one Job: the largest population and number of evaluation episodes."""

MAX_THETA: Final = 50_000_000
"""Largest parameter vector θ (float32 entries) a Job may carry."""

MAX_REF_BATCH: Final = 2048
"""Most frames in the VBN reference batch: 2,048 Atari observations (84×84×4 bytes each) are
55 MiB, inside the 64 MiB a message's arrays may take unpacked."""

MAX_NOISE_TABLE: Final = 2**31
"""Most floats in the shared noise table (8 GiB): every process of a run builds it."""

BC_DTYPES: Final = frozenset({"uint8", "float32", "float64"})
"""Dtypes a BC may have, on the wire and in the archive file."""
