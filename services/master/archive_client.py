"""The master's side of the archive service: novelty queries in chunks the archive accepts,
and archive adds, each retried until the archive answers; and the archive's hash chain
(``common.protocols.chain``), whose head this master keeps, states on every add and
answers on ``archive/head``, so that replicas can check their records against it."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from functools import partial
from typing import TypeVar

import numpy as np

from common import wire
from common.bus import MasterBus
from common.config import NoveltyConfig
from common.protocols.chain import Head, genesis, link
from services.master.reporter import Stopwatch
from services.master.settings import RunFailure

__all__ = ["ARCHIVE_REFUSALS", "ArchiveClient", "chunked"]

log = logging.getLogger("nsres.master")

T = TypeVar("T")

ARCHIVE_REFUSALS = 5
"""Refusals in a row (other than busy) after which an archive query is a fatal error."""


def chunked(items: list[T], nbytes: list[int]) -> Iterator[slice]:
    """Slices of items, each at most MAX_QUERY_BCS long and MAX_INFLATE bytes in all."""
    start, size = 0, 0
    for i, n in enumerate(nbytes):
        if i > start and (i - start >= wire.MAX_QUERY_BCS or size + n > wire.MAX_INFLATE):
            yield slice(start, i)
            start, size = i, 0
        size += n
    if start < len(items):
        yield slice(start, len(items))


class ArchiveClient:
    """Novelty queries and archive adds of one run; their seconds go to clock["archive"]."""

    def __init__(
        self, bus: MasterBus, novelty: NoveltyConfig, retry_s: float, clock: Stopwatch
    ) -> None:
        self.bus, self.retry_s, self.clock = bus, retry_s, clock
        self.k, self.lid_clip = novelty.k, novelty.lid_clip
        self.head: Head | None = None
        """The archive chain's head over every BC added so far; None until :meth:`begin`."""

    def begin(self, head: Head | None) -> None:
        """Start the chain at a resumed head, or (None) at the fresh run's h_0, and answer
        ``archive/head`` with it from now on."""
        self.head = head if head is not None else Head(0, genesis(self.bus.run))
        self.bus.serve_archive_head(self.stated_head)

    def stated_head(self) -> wire.ArchiveHead | None:
        """The chain's head as the master states it to the replicas."""
        head = self.head
        if head is None:
            return None
        return wire.ArchiveHead(run=self.bus.run, size=head.size, chain=head.value)

    def novelty(
        self, bcs: list[np.ndarray], version: int, exclude: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ask the archive service in queries of at most MAX_QUERY_BCS, retrying each."""
        knn: list[np.ndarray] = []
        lid: list[np.ndarray] = []
        with self.clock.timing("archive"):
            for part in chunked(bcs, [np.asarray(b).nbytes for b in bcs]):
                query = wire.NoveltyQuery(
                    run=self.bus.run,
                    version=version,
                    k=self.k,
                    bcs=tuple(wire.pack_bc(b) for b in bcs[part]),
                    exclude=tuple(exclude[part]),
                    lid_clip=self.lid_clip,
                )
                reply = self._retry(
                    "novelty query", partial(self.bus.query_novelty, query, self.retry_s)
                )
                knn.append(np.asarray(reply.knn))
                lid.append(np.asarray(reply.lid))
        return np.concatenate(knn), np.concatenate(lid)

    def add(self, index: int, bc: np.ndarray, generation: int, parent: int) -> None:
        """Promote a BC; returns once every live archive replica (that has not refused adds)
        has written it durably. It states the chain's head before it, then extends it."""
        head = self.head
        if head is None or index != head.size:
            raise RunFailure(f"archive add {index}: the master's archive chain is at {head}")
        packed = wire.pack_bc(bc)
        add = wire.ArchiveAdd(
            run=self.bus.run, index=index, bc=packed, generation=generation, parent=parent,
            chain=head.value,
        )  # fmt: skip
        with self.clock.timing("archive"):
            self._retry("archive add", lambda: self.bus.add_to_archive(add, self.retry_s))
        self.head = Head(index + 1, link(head.value, index, wire.unpack_bc(packed)))

    def _retry(self, what: str, call: Callable[[], T | wire.Error | None]) -> T:
        """Call until it returns a reply, backing off while the archive is away or busy.

        A refusal other than busy is retried too (one message cannot end the run), but
        ARCHIVE_REFUSALS of them in a row mean the archive cannot serve this run.
        """
        refusals, attempt = 0, 0
        while True:
            reply = call()
            if reply is not None and not isinstance(reply, wire.Error):
                return reply
            attempt += 1
            if reply is None:
                log.warning(
                    "%s: no answer from the archive of run %s (from every live replica, for"
                    " an add); retrying", what, self.bus.run,
                )  # fmt: skip
            elif reply.reason.startswith(wire.BUSY):
                log.info("%s: the archive is busy; retrying", what)
            else:
                refusals += 1
                if refusals >= ARCHIVE_REFUSALS:
                    raise RunFailure(f"archive refused {what} {refusals} times: {reply.reason}")
                log.warning("archive refused %s (%s); retrying", what, reply.reason)
            time.sleep(min(0.05 * 2**attempt, 2.0))
