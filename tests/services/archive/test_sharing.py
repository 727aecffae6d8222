"""Archive replicas share the novelty queries: a client spreads them over the live
replicas' own keys, and falls back to the shared key when its pick does not answer
(replicas in this process on a real router; ``common.bus``'s novelty client)."""

from __future__ import annotations

import numpy as np
import pytest

from common import bus, wire
from services.archive import service as archive_service
from tests.support.archives import LiveReplica, ram_bcs
from tests.support.bus import client_session
from tests.support.messages import archive_head
from tests.support.waiting import wait_for

RUN = "sharing-unit"


def query(bcs: list[np.ndarray], version: int) -> wire.NoveltyQuery:
    """A novelty query of one BC against snapshot version."""
    return wire.NoveltyQuery(run=RUN, version=version, k=2, bcs=[wire.pack_bc(bcs[0])],
                             exclude=None, lid_clip=True)  # fmt: skip


@pytest.fixture(autouse=True)
def short_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    """A behind replica waits 0.2 s for adds (2 s in service) before it fetches."""
    monkeypatch.setattr(archive_service, "CATCH_UP_WAIT_S", 0.2)


@pytest.fixture
def replicas(router_endpoint: str):
    """Two started replicas holding the same four BCs, and a worker's bus."""
    bcs = ram_bcs(4)
    made = [LiveReplica(router_endpoint, RUN, bcs, lambda: archive_head(RUN, bcs)) for _ in "ab"]
    session = client_session(router_endpoint)
    worker = bus.WorkerBus(session, RUN, "w1")
    try:
        for replica in made:
            replica.start()
        wait_for(lambda: len(worker.novelty_replicas()) == 2, 10, "both replicas' own keys")
        yield made, worker
    finally:
        worker.close()
        session.close()
        for replica in made:
            replica.close()


def test_each_of_two_replicas_answers_close_to_half_the_queries(replicas) -> None:
    made, worker = replicas
    probes = ram_bcs(40, seed=3)
    replies = [worker.query_novelty(query([probe], 4), 10.0) for probe in probes]
    assert all(isinstance(r, wire.NoveltyReply) for r in replies)
    shares = [r.service.answered / len(probes) for r in made]
    assert sum(r.service.answered for r in made) == len(probes)  # each answered once
    assert all(0.4 <= share <= 0.6 for share in shares), shares


def test_many_clients_spread_evenly_and_get_the_same_answers(replicas, router_endpoint) -> None:
    made, worker = replicas
    session = client_session(router_endpoint)
    others = [bus.WorkerBus(session, RUN, f"w{i}") for i in range(2, 6)]
    try:
        probe = ram_bcs(1, seed=8)
        first = worker.query_novelty(query(probe, 4), 10.0)
        assert isinstance(first, wire.NoveltyReply)
        for other in others:
            wait_for(lambda other=other: len(other.novelty_replicas()) == 2, 10, "own keys")
            for _ in range(5):
                reply = other.query_novelty(query(probe, 4), 10.0)
                assert isinstance(reply, wire.NoveltyReply)
                np.testing.assert_array_equal(reply.knn, first.knn)  # any replica: the same
        counts = [r.service.answered for r in made]
        assert sum(counts) == 21 and min(counts) >= 8, counts
    finally:
        for other in others:
            other.close()
        session.close()


def test_a_replica_that_leaves_loses_no_query(replicas) -> None:
    made, worker = replicas
    probes = ram_bcs(10, seed=5)
    made[0].close()
    for probe in probes:  # its token and queryables go: every query reaches the other one
        assert isinstance(worker.query_novelty(query([probe], 4), 10.0), wire.NoveltyReply)
    assert made[1].service.answered == len(probes)
    assert worker.novelty_replicas() == [made[1].bus.ident]


def test_a_refusal_from_the_pick_falls_back_to_the_shared_key(replicas) -> None:
    made, worker = replicas
    too_new = query(ram_bcs(1, seed=2), 9)  # no replica holds version 9: refused by each
    reply = worker.query_novelty(too_new, 10.0)
    assert isinstance(reply, wire.Error) and "version 9 does not exist" in reply.reason
    assert sum(r.service.answered for r in made) == 0
