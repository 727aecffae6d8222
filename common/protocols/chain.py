"""The archive's hash chain: what makes a replica's history verifiable from what the master
sent (docs/deploy.md, "Archive replicas"; docs/security.md).

The chain of a run starts at a value bound to its run id, and each add extends it:

    h_0     = H("nsres archive chain v1", run id)
    h_(i+1) = H(h_i, i, the dtype, shape and bytes of BC i)

with H BLAKE2b of 32 bytes, every field framed by its length. ``h_n`` is the **head** of an
archive of n BCs; by the hash's collision resistance, two archives with the same head hold
the same BCs in the same order. The master keeps its head and states it: each ArchiveAdd
of index i carries h_i, and the master answers ``archive/head`` with its (n, h_n). A replica
takes a record only if it extends that chain (:class:`common.protocols.catchup.CatchUp`).
"""

from __future__ import annotations

import hashlib
import struct
from typing import NamedTuple

import numpy as np

__all__ = ["DIGEST_BYTES", "Chain", "Head", "genesis", "link"]

DIGEST_BYTES = 32
"""Length of every chain value."""

_DOMAIN = b"nsres archive chain v1"


class Head(NamedTuple):
    """A statement about the chain: the archive's first ``size`` BCs have head ``value``."""

    size: int
    value: bytes


def _framed(*parts: bytes) -> bytes:
    """The parts, each preceded by its length (so no two inputs hash the same bytes)."""
    return b"".join(struct.pack("<Q", len(p)) + p for p in parts)


def genesis(run: str) -> bytes:
    """h_0 of run: the head of its empty archive."""
    return hashlib.blake2b(_framed(_DOMAIN, run.encode()), digest_size=DIGEST_BYTES).digest()


def link(head: bytes, index: int, bc: np.ndarray) -> bytes:
    """h_(index+1) from h_index and BC index: its dtype, shape and bytes."""
    bc = np.ascontiguousarray(bc)
    shape = struct.pack(f"<{bc.ndim}Q", *bc.shape)
    hasher = hashlib.blake2b(digest_size=DIGEST_BYTES)
    hasher.update(_framed(head, struct.pack("<Q", index), bc.dtype.str.encode(), shape))
    hasher.update(struct.pack("<Q", bc.nbytes))
    hasher.update(bc.reshape(-1).view(np.uint8).data)
    return hasher.digest()


class Chain:
    """Every head h_0 ... h_n of one archive of n BCs, extended one BC at a time."""

    def __init__(self, run: str, bcs: list[np.ndarray] | tuple[np.ndarray, ...] = ()) -> None:
        self.heads = [genesis(run)]
        for bc in bcs:
            self.extend(bc)

    def __len__(self) -> int:
        """How many BCs the chain covers."""
        return len(self.heads) - 1

    @property
    def head(self) -> Head:
        """The head of the whole chain."""
        return Head(len(self), self.heads[-1])

    def extend(self, bc: np.ndarray) -> bytes:
        """Append BC len(self); its new head."""
        self.heads.append(link(self.heads[-1], len(self), bc))
        return self.heads[-1]

    def holds(self, head: Head) -> bool:
        """Whether the chain's first head.size BCs have that head."""
        return head.size <= len(self) and self.heads[head.size] == head.value

    def after(self, start: int, bcs: list[np.ndarray]) -> bytes:
        """The head that bcs, appended from index start (≤ len), would give; nothing kept."""
        value = self.heads[start]
        for offset, bc in enumerate(bcs):
            value = link(value, start + offset, bc)
        return value
