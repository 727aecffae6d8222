"""Abandoned queries cannot hold up an honest one: a sender's queries that state a long
deadline wait behind every shorter one, a queryable keeps none past its cap, and one sender
has at most PER_SENDER queries waiting."""

from __future__ import annotations

import time

import numpy as np
import zenoh

from common import bus, wire

WORK_S = 0.2
"""What each novelty query costs the slow archive below."""


def query(run: str) -> wire.NoveltyQuery:
    """A tiny valid novelty query."""
    return wire.NoveltyQuery(run=run, version=0, k=1, bcs=[np.zeros(2, np.float32)],
                             exclude=None, lid_clip=True)  # fmt: skip


def test_an_honest_query_overtakes_a_flood_of_abandoned_long_ones(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    archive = bus.ArchiveBus(sessions[0], run)
    served: list[float] = []

    def slow(q: wire.NoveltyQuery) -> wire.NoveltyReply:
        time.sleep(WORK_S)
        served.append(time.monotonic())
        return wire.NoveltyReply(run=run, version=0, knn=[0.0], lid=[0.0])

    archive.serve_novelty(slow, workers=1)
    honest = bus.WorkerBus(sessions[1], run, "honest")
    assert isinstance(honest.query_novelty(query(run), timeout=10.0), wire.NoveltyReply)
    payload = query(run).to_bytes()
    flood = 200
    for _ in range(flood):  # 300 s each, never waited for: the caller walks away
        sessions[1].get(wire.novelty_key(run), payload=payload, attachment=b"300;attacker",
                        handler=lambda _reply: None, timeout=300.0)  # fmt: skip
    time.sleep(0.5)  # the flood is queued (up to PER_SENDER of it) before the probe
    start = time.monotonic()
    reply = honest.query_novelty(query(run), timeout=10.0)
    waited = time.monotonic() - start
    assert isinstance(reply, wire.NoveltyReply)
    # FIFO would have it wait for every queued flood query: PER_SENDER × WORK_S = 6.4 s.
    assert waited < bus.PER_SENDER * WORK_S / 2, waited
    # The rest were refused at once; a few were served while the flood came in.
    assert archive.busy["novelty"] >= flood - bus.PER_SENDER - 10


def test_no_query_is_kept_past_the_queryables_cap(run: str) -> None:
    class FakeQuery:
        attachment = zenoh.ZBytes(b"300;someone")

    deadline, sender = bus.query_deadline(FakeQuery(), 0.0, bus.NOVELTY_DEADLINE)  # type: ignore[arg-type]
    assert deadline == bus.NOVELTY_DEADLINE and sender == "someone"
