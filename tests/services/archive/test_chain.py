"""The archive's history is verifiable from what the master sent (the hash chain of
``common.protocols.chain``), against replicas in this process on a real router: a stale or
altered folder is refused naming it, forged catch-up records are never stored, a replica
that refuses adds is dropped and the adds go on, and an add does not wait for a replica
that has left."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common import bus, wire
from common.storage.archive import Archive
from services.archive import service as archive_service
from services.archive.service import ArchiveService
from tests.support.archives import LiveReplica, ram_bcs, same
from tests.support.bus import client_session
from tests.support.messages import archive_add, archive_head
from tests.support.rogue import Rogue
from tests.support.waiting import wait_for

RUN = "chain-unit"


@pytest.fixture(autouse=True)
def short_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    """A behind replica waits 0.5 s for adds (2 s in service) before it fetches."""
    monkeypatch.setattr(archive_service, "CATCH_UP_WAIT_S", 0.5)


def on_disk(folder: Path, bcs: list[np.ndarray]) -> Archive:
    """A file-backed archive in folder holding bcs."""
    archive = Archive(folder)
    for index, bc in enumerate(bcs):
        archive.add(index, bc)
    return archive


def started(archive: Archive, master: list[np.ndarray]) -> int | None:
    """What a replica's start gives (None: it refused), its master stating ``master``'s head."""
    service = ArchiveService(RUN, archive, readers=1, master=lambda: archive_head(RUN, master))
    return archive_service.start(service, threading.Event())


def test_a_stale_folder_is_refused_at_start_in_one_line_naming_it(tmp_path, caplog) -> None:
    bcs, stale = ram_bcs(5), ram_bcs(3, seed=4)  # the same run id, another run's records
    archive = on_disk(tmp_path / "archive-b", stale)
    with caplog.at_level(logging.ERROR, "nsres.archive"):
        assert started(archive, bcs[:2]) is None
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(lines) == 1 and str(tmp_path / "archive-b") in lines[0], lines
    assert "does not hold run chain-unit's archive" in lines[0]
    assert same(archive.bcs, stale)  # left as it was
    archive.close()


def test_an_altered_record_is_refused_at_start(tmp_path) -> None:
    bcs = ram_bcs(4)
    altered = [bc.copy() for bc in bcs]
    altered[2][1, 5] ^= 0x40  # a valid record (its CRC is right) that the master never added
    archive = on_disk(tmp_path / "archive", altered)
    assert started(archive, bcs) is None
    archive.close()
    assert started(on_disk(tmp_path / "good", bcs), bcs) == 0  # the same folder, unaltered


def test_a_folder_waits_for_the_master_then_is_checked(tmp_path) -> None:
    bcs = ram_bcs(3)
    archive, stated = on_disk(tmp_path / "archive", bcs), []
    service = ArchiveService(RUN, archive, master=lambda: stated[0] if stated else None)
    threading.Timer(0.3, lambda: stated.append(archive_head(RUN, bcs))).start()
    start = time.monotonic()
    assert archive_service.start(service, threading.Event()) == 0
    assert time.monotonic() - start >= 0.3 and service.replica.verified == 3
    archive.close()


def test_forged_catch_up_records_are_never_stored(router_endpoint: str) -> None:
    bcs = ram_bcs(9)
    session = client_session(router_endpoint)
    rogue = Rogue(session, RUN, "forge", bcs[0])
    honest = LiveReplica(router_endpoint, RUN, bcs, lambda: archive_head(RUN, bcs))
    late = LiveReplica(router_endpoint, RUN, bcs[:2], lambda: archive_head(RUN, bcs))
    try:
        wait_for(lambda: len(honest.bus.fetch_records(0, 1, 2.0)) == 2, 10, "both peers")
        assert late.start() == 7
        assert same(late.service.archive.bcs, bcs)  # the honest peer's, verified
        assert rogue.asked and max(rogue.asked) < len(bcs)  # asked, never past the head
    finally:
        for replica in (late, honest):
            replica.close()
        rogue.close()
        session.close()


def test_a_replica_that_refuses_adds_is_dropped_and_the_adds_go_on(router_endpoint: str) -> None:
    bcs = ram_bcs(3)
    rogue_session, master_session = client_session(router_endpoint), client_session(router_endpoint)
    master = bus.MasterBus(master_session, RUN)
    honest = LiveReplica(router_endpoint, RUN, [], lambda: archive_head(RUN, []))
    rogue = Rogue(rogue_session, RUN, "refuse", bcs[0])
    try:
        honest.start()
        wait_for(lambda: len(master.archive_replicas(2.0)) == 2, 10, "two archive tokens")
        for index in range(3):
            ack = master.add_to_archive(archive_add(RUN, bcs, index), 5.0)
            assert isinstance(ack, wire.ArchiveAck) and ack.size == index + 1, ack
        assert set(master.refusing_replicas) == {rogue.archive.ident}
        assert rogue.refused == [0, 1, 2] and same(honest.service.archive.bcs, bcs)
    finally:
        honest.close()
        rogue.close()
        for session in (rogue_session, master_session):
            session.close()


def test_every_replica_refusing_is_still_a_refusal(router_endpoint: str) -> None:
    bcs = ram_bcs(1)
    rogue_session, master_session = client_session(router_endpoint), client_session(router_endpoint)
    master = bus.MasterBus(master_session, RUN)
    rogue = Rogue(rogue_session, RUN, "refuse", bcs[0])
    try:
        wait_for(lambda: master.archive_replicas(2.0), 10, "the archive token")
        refusal = master.add_to_archive(archive_add(RUN, bcs, 0), 5.0)
        assert isinstance(refusal, wire.Error) and "refused" in refusal.reason
    finally:
        rogue.close()
        rogue_session.close()
        master_session.close()


def test_an_add_does_not_wait_for_a_replica_that_left(router_endpoint: str) -> None:
    bcs = ram_bcs(4)
    master_session = client_session(router_endpoint)
    master = bus.MasterBus(master_session, RUN)
    stays, goes = (LiveReplica(router_endpoint, RUN, [], lambda: None) for _ in range(2))
    try:
        for replica in (stays, goes):
            replica.start(novelty=False)
        wait_for(lambda: len(master.archive_replicas(2.0)) == 2, 10, "two archive tokens")
        assert isinstance(master.add_to_archive(archive_add(RUN, bcs, 0), 5.0), wire.ArchiveAck)
        goes.bus.close()  # undeclared, then its session closes: zenoh may keep routing to it
        goes.session.close()
        wait_for(lambda: len(master.archive_replicas(2.0)) == 1, 10, "one archive token")
        for index in (1, 2, 3):
            begun = time.monotonic()
            assert isinstance(master.add_to_archive(archive_add(RUN, bcs, index), 5.0),
                              wire.ArchiveAck)  # fmt: skip
            assert time.monotonic() - begun < 2.5  # not the 5 s timeout
    finally:
        stays.close()
        master.close()
        master_session.close()
