"""One archive replica's service in this process: the version check, catch-up from peers,
adds that skip ahead, the master's chain, and the master's rule that an add is done only
once every live replica that has not refused it has it (real zenoh sessions on an
in-process loopback router)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common import bus, wire
from common.storage.archive import Archive
from services.archive import service as archive_service
from services.archive.service import ArchiveService, no_peers
from tests.support.archives import ram_bcs
from tests.support.bus import client_session
from tests.support.messages import archive_add, archive_head

RUN = "replica-unit"
K = 3


def query(bcs: list[np.ndarray], version: int, lid_clip: bool = True) -> wire.NoveltyQuery:
    """A novelty query of bcs against snapshot version."""
    return wire.NoveltyQuery(
        run=RUN,
        version=version,
        k=K,
        bcs=[wire.pack_bc(b) for b in bcs],
        exclude=None,
        lid_clip=lid_clip,
    )


def add(bcs: list[np.ndarray], index: int) -> wire.ArchiveAdd:
    """The master's add of bcs[index] (stating the chain head of the BCs before it)."""
    return archive_add(RUN, bcs, index)


class Master:
    """A master that states the chain head of the BCs it has added (``bcs``)."""

    def __init__(self, bcs: list[np.ndarray]) -> None:
        self.bcs = bcs

    def head(self) -> wire.ArchiveHead:
        return archive_head(RUN, self.bcs)


def holding(
    bcs: list[np.ndarray], fetch: archive_service.Fetch = no_peers, master: Master | None = None
) -> ArchiveService:
    """A started service whose in-memory archive holds bcs, its master stating them (or
    ``master``'s)."""
    archive = Archive()
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    master = master or Master(bcs)
    service = ArchiveService(RUN, archive, readers=2, fetch=fetch, master=master.head)
    service.set_form(None)  # no spec: queries are not checked against a BC form
    service.start(threading.Event())
    return service


def peer_fetch(peer: ArchiveService, asked: list[int] | None = None) -> archive_service.Fetch:
    """A fetch that asks one peer service (and notes where each fetch starts)."""

    def fetch(start: int, stop: int) -> list[tuple[str, wire.ArchiveRecords]]:
        if asked is not None:
            asked.append(start)
        return [("peer", peer.on_records(wire.ArchiveFetch(run=RUN, start=start, stop=stop)))]

    return fetch


@pytest.fixture(autouse=True)
def short_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    """A behind replica waits 0.5 s for adds (2 s in service) before it fetches."""
    monkeypatch.setattr(archive_service, "CATCH_UP_WAIT_S", 0.5)


def expected(bcs: list[np.ndarray], probes: list[np.ndarray], version: int) -> np.ndarray:
    """KNN of the probes against the first version BCs, from a plain archive."""
    full = Archive()
    for i, bc in enumerate(bcs):
        full.add(i, bc)
    return full.novelty(probes, K, version)[0]


def test_the_query_says_whether_lid_is_clipped_and_the_archive_honours_it() -> None:
    # Distances 1, 1.001 and 1.002 from the origin: eq. 6's LID is about 1500, far above d = 2.
    bcs = [np.array(p, np.float32) for p in ([1.0, 0.0], [0.0, 1.001], [-1.002, 0.0])]
    service = holding(bcs)
    origin = [np.zeros(2, np.float32)]
    clipped, raw = (service.on_novelty(query(origin, 3, clip)) for clip in (True, False))
    assert isinstance(clipped, wire.NoveltyReply) and isinstance(raw, wire.NoveltyReply)
    assert clipped.lid[0] == 2.0 and raw.lid[0] > 1000.0
    assert clipped.knn[0] == raw.knn[0]


def test_a_replica_behind_the_query_never_answers_from_its_older_snapshot() -> None:
    bcs, probes = ram_bcs(8), ram_bcs(2, seed=1)
    service = holding(bcs[:5])
    start = time.monotonic()
    reply = service.on_novelty(query(probes, 7))
    assert isinstance(reply, wire.Error), reply
    assert "archive version 7 does not exist (size 5" in reply.reason
    assert time.monotonic() - start >= 0.5  # it waited for the adds first
    assert service.answered == 0
    reply = service.on_novelty(query(probes, 5))  # the version it holds: answered
    assert isinstance(reply, wire.NoveltyReply) and reply.version == 5
    np.testing.assert_array_equal(reply.knn, expected(bcs, probes, 5))


def test_a_behind_replica_answers_once_the_adds_arrive() -> None:
    bcs, probes = ram_bcs(8), ram_bcs(2, seed=1)
    service = holding(bcs[:5])

    def master() -> None:
        time.sleep(0.1)
        for i in (5, 6):
            assert isinstance(service.on_add(add(bcs, i)), wire.ArchiveAck)

    adding = threading.Thread(target=master)
    adding.start()
    reply = service.on_novelty(query(probes, 7))
    adding.join()
    assert isinstance(reply, wire.NoveltyReply) and reply.version == 7
    np.testing.assert_array_equal(reply.knn, expected(bcs, probes, 7))
    assert not np.array_equal(reply.knn, expected(bcs, probes, 5))  # the check can fail


def test_a_behind_replica_fetches_from_a_peer_then_answers() -> None:
    bcs, probes = ram_bcs(9), ram_bcs(2, seed=1)
    peer = holding(bcs)
    asked: list[int] = []
    master = Master(bcs[:4])
    service = holding(bcs[:4], peer_fetch(peer, asked), master)
    master.bcs = bcs  # the master has added five more; this replica missed them
    reply = service.on_novelty(query(probes, 9))
    assert isinstance(reply, wire.NoveltyReply)
    np.testing.assert_array_equal(reply.knn, expected(bcs, probes, 9))
    assert asked == [4]  # all five in one answer, and no question past the master's head
    assert all(np.array_equal(a, b) for a, b in zip(service.archive.bcs, bcs, strict=True))


def test_an_add_that_skips_ahead_fetches_the_gap_first() -> None:
    bcs = ram_bcs(7)
    peer = holding(bcs[:6])
    service = holding(bcs[:2], peer_fetch(peer))
    ack = service.on_add(add(bcs, 6))
    assert isinstance(ack, wire.ArchiveAck) and ack.size == 7 and not ack.duplicate
    assert all(np.array_equal(a, b) for a, b in zip(service.archive.bcs, bcs, strict=True))
    lonely = holding(bcs[:2])  # no peer holds the gap: refused, nothing written
    refusal = lonely.on_add(add(bcs, 6))
    assert isinstance(refusal, wire.Error) and "skips ahead" in refusal.reason
    assert len(lonely.archive) == 2


def test_records_answers_stay_within_their_bounds() -> None:
    bcs = ram_bcs(wire.MAX_FETCH_BCS + 5)
    peer = holding(bcs)
    first = peer.on_records(wire.ArchiveFetch(run=RUN, start=0))
    assert first.size == len(bcs) and len(first.bcs) == wire.MAX_FETCH_BCS
    rest = peer.on_records(wire.ArchiveFetch(run=RUN, start=wire.MAX_FETCH_BCS))
    assert [wire.unpack_bc(b).tobytes() for b in rest.bcs] == [b.tobytes() for b in bcs[-5:]]
    beyond = peer.on_records(wire.ArchiveFetch(run=RUN, start=len(bcs) + 3))
    assert beyond.bcs == () and beyond.size == len(bcs)
    bounded = peer.on_records(wire.ArchiveFetch(run=RUN, start=2, stop=5))
    assert len(bounded.bcs) == 3  # never past what the asker says the master has


# -- an add is done once every live replica has it -----------------------------------------


class Replica:
    """An archive replica in this process: its service, its session and its bus."""

    def __init__(self, endpoint: str, answer: bool = True) -> None:
        self.session = client_session(endpoint)
        self.service = holding([])
        self.answer = threading.Event()
        if answer:
            self.answer.set()
        self.bus = bus.ArchiveBus(self.session, RUN)
        self.bus.serve_add(self.on_add)
        self.bus.declare_alive()

    def on_add(self, request: wire.ArchiveAdd) -> wire.ArchiveAck | wire.Error | None:
        """Acknowledge only while told to; busy otherwise."""
        if not self.answer.is_set():
            return wire.Error(run=RUN, reason=f"{wire.BUSY}: told to wait")
        return self.service.on_add(request)

    def close(self) -> None:
        self.bus.close()
        self.session.close()


def test_the_master_waits_for_every_live_replica(router_endpoint: str) -> None:
    endpoint = router_endpoint
    bcs = ram_bcs(3)
    master_session = client_session(endpoint)
    master = bus.MasterBus(master_session, RUN)
    fast, slow = Replica(endpoint), Replica(endpoint, answer=False)
    try:
        deadline = time.monotonic() + 10
        while len(master.archive_replicas(2.0)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert master.archive_replicas(2.0) == {fast.bus.ident, slow.bus.ident}
        busy = master.add_to_archive(add(bcs, 0), 5.0)
        assert isinstance(busy, wire.Error) and busy.reason.startswith(wire.BUSY)
        assert len(fast.service.archive) == 1 and len(slow.service.archive) == 0
        slow.answer.set()
        ack = master.add_to_archive(add(bcs, 0), 5.0)  # the retry: a duplicate for fast
        assert isinstance(ack, wire.ArchiveAck) and ack.size == 1
        assert len(slow.service.archive) == 1
        slow.close()  # gone: its token goes too, and the master no longer waits for it
        deadline = time.monotonic() + 10
        while len(master.archive_replicas(2.0)) > 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        # 2 s, not 5: a query to every replica waits its whole timeout once one has left
        assert isinstance(master.add_to_archive(add(bcs, 1), 2.0), wire.ArchiveAck)
        assert len(fast.service.archive) == 2
    finally:
        fast.close()
        slow.close()
        master.close()
        master_session.close()


def test_nsres_run_with_two_archives_starts_the_unnamed_replica_and_replica_2(
    tmp_path, cartpole_config, monkeypatch: pytest.MonkeyPatch
) -> None:
    from common.storage.runfiles import RunFiles
    from services import launcher

    started: dict[str, list[str]] = {}
    monkeypatch.setattr(launcher, "spawn", lambda argv, log: started.setdefault(log.name, argv))
    config = cartpole_config(**{"run.run_id": "two", "run.out_dir": str(tmp_path)})
    plan = launcher.RunPlan(config, RunFiles(tmp_path / "two"), 1, [], "plain", "info", archives=2)
    children = plan.children("tcp/127.0.0.1:7447")
    assert [c.name for c in children] == ["archive", "archive-2", "worker 0"]
    for child in children:
        child.launch()
    assert "--replica" not in started["archive.log"]
    assert started["archive-2.log"][-2:] == ["--replica", "2"]
    assert "--archives 2" in plan.resume_command()
    one = launcher.RunPlan(config, RunFiles(tmp_path / "two"), 1, [], "plain", "info")
    assert [c.name for c in one.children("tcp/127.0.0.1:7447")] == ["archive", "worker 0"]
