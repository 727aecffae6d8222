"""Archive replicas that misbehave, for the replica tests: a session of the test process that
serves a run's archive keys as a hostile or broken replica would.

- ``forge``: answers every records fetch with BCs of the run's form that no master added, and
  a size far beyond them, so that an asker that takes what it is sent never stops;
- ``refuse``: holds an archive token (so the master waits for it) and refuses every add.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import zenoh

from common import bus, wire

FORGED_SIZE = 10**9
"""The size a forger claims to hold."""


def forged_bcs(start: int, like: np.ndarray, count: int = wire.MAX_FETCH_BCS) -> list[np.ndarray]:
    """count BCs shaped like ``like``, none of which any master added."""
    rng = np.random.default_rng(start)
    if like.dtype == np.uint8:
        return [rng.integers(0, 256, like.shape, dtype=np.uint8) for _ in range(count)]
    return [rng.standard_normal(like.shape).astype(like.dtype) for _ in range(count)]


class Rogue:
    """One misbehaving replica of ``run`` on ``session`` (see the module docstring)."""

    def __init__(self, session: zenoh.Session, run: str, kind: str, like: np.ndarray) -> None:
        self.archive = bus.ArchiveBus(session, run)
        self.like = like
        self.asked: list[int] = []
        """The starts of the records fetches it answered."""
        self.refused: list[int] = []
        """The indices of the adds it refused."""
        handlers: dict[str, Callable[[], None]] = {"forge": self._forge, "refuse": self._refuse}
        handlers[kind]()

    def _forge(self) -> None:
        def records(fetch: wire.ArchiveFetch) -> wire.ArchiveRecords:
            self.asked.append(fetch.start)
            bcs = [wire.pack_bc(bc) for bc in forged_bcs(fetch.start, self.like)]
            return wire.ArchiveRecords(run=self.archive.run, start=fetch.start,
                                       size=FORGED_SIZE, bcs=bcs)  # fmt: skip

        self.archive.serve_records(records)

    def _refuse(self) -> None:
        def refuse(add: wire.ArchiveAdd) -> wire.Error:
            self.refused.append(add.index)
            return wire.Error(run=self.archive.run, reason=f"add {add.index}: refused")

        self.archive.serve_add(refuse)
        self.archive.declare_alive()

    def close(self) -> None:
        """Undeclare everything (the session stays open)."""
        self.archive.close()
