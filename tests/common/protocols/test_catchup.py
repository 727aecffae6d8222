"""The replica catch-up protocol without a bus: fake peers that answer in chunks, answer
nothing, fail, or are behind (``common.protocols.catchup``)."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import pytest

from common.protocols.catchup import CatchUp, records_end
from common.storage.archive import Archive, ArchiveError
from tests.support.archives import ram_bcs, same


def holding(bcs: list[np.ndarray]) -> Archive:
    """An in-memory archive that holds bcs."""
    archive = Archive()
    for index, bc in enumerate(bcs):
        archive.add(index, bc)
    return archive


class Peer:
    """A fake peer replica holding bcs that answers at most ``chunk`` of them per fetch."""

    def __init__(self, bcs: list[np.ndarray], chunk: int = 64) -> None:
        self.bcs, self.chunk = bcs, chunk
        self.asked: list[int] = []

    def answer(self, start: int) -> list[np.ndarray]:
        """What this peer sends for a fetch from start (nothing if it is behind)."""
        self.asked.append(start)
        return self.bcs[start : start + self.chunk]

    def fetch(self, start: int) -> list[list[np.ndarray]]:
        """This peer as the only one asked."""
        return [self.answer(start)]


def nobody(_start: int) -> list[Sequence[np.ndarray]]:
    """No peer answers."""
    return []


def test_catch_up_fetches_in_chunks_until_the_peer_has_no_more() -> None:
    bcs = ram_bcs(10)
    peer = Peer(bcs, chunk=3)
    archive = holding(bcs[:3])
    replica = CatchUp(archive, peer.fetch, wait_s=0.0)
    assert replica.catch_up() == 7
    assert peer.asked == [3, 6, 9, 10]
    assert same(archive.bcs, bcs)
    assert replica.catch_up() == 0  # already level: one question, nothing written


def test_catch_up_without_peers_writes_nothing() -> None:
    bcs = ram_bcs(4)
    archive = holding(bcs)
    replica = CatchUp(archive, nobody, wait_s=0.0)
    assert replica.catch_up() == 0
    assert len(archive) == 4


def test_the_longest_answer_is_taken_and_a_peer_behind_is_ignored() -> None:
    bcs = ram_bcs(9)
    behind, short, full = Peer(bcs[:2]), Peer(bcs[:6]), Peer(bcs)

    def everyone(start: int) -> list[list[np.ndarray]]:
        return [behind.answer(start), short.answer(start), full.answer(start)]

    archive = holding(bcs[:4])
    replica = CatchUp(archive, everyone, wait_s=0.0)
    assert replica.catch_up() == 5
    assert same(archive.bcs, bcs)
    assert full.asked == [4, 9]  # all five at once, from the fullest peer


def test_equal_answers_take_the_first_one() -> None:
    bcs, other = ram_bcs(3), ram_bcs(3, seed=7)

    def two(start: int) -> list[list[np.ndarray]]:
        return [bcs[start:], other[start:]]

    archive = Archive()
    replica = CatchUp(archive, two, wait_s=0.0)
    assert replica.catch_up() == 3
    assert same(archive.bcs, bcs)


def test_a_failing_fetch_propagates_and_leaves_the_replica_usable() -> None:
    bcs = ram_bcs(3)

    def broken(_start: int) -> list[Sequence[np.ndarray]]:
        raise OSError("the bus is gone")

    archive = holding(bcs[:1])
    replica = CatchUp(archive, broken, wait_s=0.0)
    with pytest.raises(OSError, match="the bus is gone"):
        replica.catch_up()
    adding = threading.Thread(target=replica.add, args=(1, bcs[1]))
    adding.start()
    adding.join(5.0)
    assert not adding.is_alive()  # the lock was released
    assert len(archive) == 2


def test_an_add_that_skips_ahead_fetches_the_gap_first() -> None:
    bcs = ram_bcs(8)
    peer = Peer(bcs[:7], chunk=2)
    archive = holding(bcs[:2])
    replica = CatchUp(archive, peer.fetch, wait_s=0.0)
    assert replica.add(7, bcs[7]) == (True, 8)
    assert peer.asked == [2, 4, 6]  # it stops asking once the gap is filled
    assert same(archive.bcs, bcs)
    assert replica.add(7, bcs[7]) == (False, 8)  # a retry is a duplicate, not a second copy


def test_an_add_past_a_gap_no_peer_holds_is_refused_and_writes_nothing() -> None:
    bcs = ram_bcs(6)
    peer = Peer(bcs[:3])  # holds only part of the gap
    archive = holding(bcs[:1])
    replica = CatchUp(archive, peer.fetch, wait_s=0.0)
    with pytest.raises(ArchiveError, match="skips ahead"):
        replica.add(5, bcs[5])
    assert same(archive.bcs, bcs[:3])


def test_reach_answers_at_once_for_a_version_held() -> None:
    replica = CatchUp(holding(ram_bcs(3)), Peer([]).fetch, wait_s=60.0)
    assert replica.reach(3) and replica.reach(0)


def test_reach_waits_for_the_masters_adds_before_asking_peers() -> None:
    bcs = ram_bcs(5)
    peer = Peer(bcs)
    archive = holding(bcs[:3])
    replica = CatchUp(archive, peer.fetch, wait_s=60.0)
    adding = threading.Thread(target=lambda: [replica.add(i, bcs[i]) for i in (3, 4)])
    adding.start()
    assert replica.reach(5)
    adding.join()
    assert peer.asked == []


def test_reach_fetches_from_peers_once_the_wait_is_over() -> None:
    bcs = ram_bcs(6)
    peer = Peer(bcs, chunk=4)
    archive = holding(bcs[:1])
    replica = CatchUp(archive, peer.fetch, wait_s=0.0)
    assert replica.reach(6)
    assert peer.asked == [1, 5, 6]
    assert same(archive.bcs, bcs)


def test_reach_refuses_a_version_no_peer_holds() -> None:
    bcs = ram_bcs(5)
    peer = Peer(bcs[:4])  # a peer behind the query, but ahead of the replica
    archive = holding(bcs[:2])
    replica = CatchUp(archive, peer.fetch, wait_s=0.0)
    assert not replica.reach(5)
    assert len(archive) == 4  # it kept what the peer had
    assert not CatchUp(holding(bcs[:2]), nobody, wait_s=0.0).reach(3)


def test_records_end_keeps_to_the_byte_budget() -> None:
    bcs = [np.zeros(10, np.uint8) for _ in range(5)]
    assert records_end(bcs, 0, 5, 30) == 3  # exactly three fit
    assert records_end(bcs, 0, 5, 29) == 2
    assert records_end(bcs, 1, 3, 10**6) == 3  # never past stop
    assert records_end(bcs, 2, 5, 0) == 3  # one BC even over budget
    assert records_end(bcs, 5, 5, 100) == 5  # nothing past the end
    assert records_end(bcs, 7, 5, 100) == 7  # a start beyond what is held
