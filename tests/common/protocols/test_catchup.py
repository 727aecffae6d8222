"""The replica catch-up protocol without a bus: fake peers that answer in chunks, answer
nothing, fail, are behind, forge records or never stop, and a fake master that states its
chain head (``common.protocols.catchup``)."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import pytest

from common.protocols.catchup import CatchUp, ChainMismatch, records_end
from common.protocols.chain import Chain, Head
from common.storage.archive import Archive, ArchiveError
from tests.support.archives import ram_bcs, same

RUN = "catch-up"


def holding(bcs: list[np.ndarray]) -> Archive:
    """An in-memory archive that holds bcs."""
    archive = Archive()
    for index, bc in enumerate(bcs):
        archive.add(index, bc)
    return archive


def master_of(bcs: list[np.ndarray]) -> Head:
    """The head the master states for an archive of bcs."""
    return Chain(RUN, bcs).head


def prior(bcs: list[np.ndarray], index: int) -> bytes:
    """The head an add of index states: that of bcs[:index]."""
    return master_of(bcs[:index]).value


class Peer:
    """A fake peer replica holding bcs that answers at most ``chunk`` of them per fetch."""

    def __init__(self, bcs: list[np.ndarray], chunk: int = 64, name: str = "peer") -> None:
        self.bcs, self.chunk, self.name = bcs, chunk, name
        self.asked: list[int] = []

    def answer(self, start: int, stop: int) -> list[np.ndarray]:
        """What this peer sends for a fetch from start (nothing if it is behind)."""
        self.asked.append(start)
        return self.bcs[start : min(stop, start + self.chunk)]

    def fetch(self, start: int, stop: int) -> dict[str, list[np.ndarray]]:
        """This peer as the only one asked."""
        return {self.name: self.answer(start, stop)}


def everyone(*peers: Peer):
    """A fetch that asks every peer, answers in the order given."""
    return lambda start, stop: {p.name: p.answer(start, stop) for p in peers}


def nobody(_start: int, _stop: int) -> dict[str, Sequence[np.ndarray]]:
    """No peer answers."""
    return {}


def replica(archive: Archive, fetch, master: Head | None, wait_s: float = 0.0) -> CatchUp:
    """A catch-up of archive whose master states ``master`` (None: no master answers)."""
    return CatchUp(archive, fetch, wait_s, RUN, lambda: master)


def test_catch_up_fetches_in_chunks_up_to_the_masters_head() -> None:
    bcs = ram_bcs(10)
    peer = Peer(bcs, chunk=3)
    archive = holding(bcs[:3])
    catch_up = replica(archive, peer.fetch, master_of(bcs))
    assert catch_up.catch_up() == 7
    assert peer.asked == [3, 6, 9]  # it never asks past what the master says exists
    assert same(archive.bcs, bcs) and catch_up.verified == 10
    assert catch_up.catch_up() == 0  # already level: nothing asked, nothing written
    assert peer.asked == [3, 6, 9]


def test_catch_up_without_peers_or_master_writes_nothing() -> None:
    bcs = ram_bcs(4)
    archive = holding(bcs[:2])
    assert replica(archive, nobody, master_of(bcs)).catch_up() == 0
    assert replica(archive, Peer(bcs).fetch, None).catch_up() is None  # no master: not asked
    assert len(archive) == 2


def test_the_longest_answer_is_taken_and_a_peer_behind_is_ignored() -> None:
    bcs = ram_bcs(9)
    behind, short, full = Peer(bcs[:2], name="a"), Peer(bcs[:6], name="b"), Peer(bcs, name="c")
    archive = holding(bcs[:4])
    catch_up = replica(archive, everyone(behind, short, full), master_of(bcs))
    assert catch_up.catch_up() == 5
    assert same(archive.bcs, bcs)
    assert full.asked == [4]  # all five at once, from the fullest peer


def test_a_failing_fetch_propagates_and_leaves_the_replica_usable() -> None:
    bcs = ram_bcs(3)

    def broken(_start: int, _stop: int) -> dict[str, Sequence[np.ndarray]]:
        raise OSError("the bus is gone")

    archive = holding(bcs[:1])
    catch_up = replica(archive, broken, master_of(bcs))
    with pytest.raises(OSError, match="the bus is gone"):
        catch_up.catch_up()
    adding = threading.Thread(target=catch_up.add, args=(1, bcs[1], prior(bcs, 1)))
    adding.start()
    adding.join(5.0)
    assert not adding.is_alive()  # the lock was released
    assert len(archive) == 2


def test_an_add_that_skips_ahead_fetches_the_gap_first() -> None:
    bcs = ram_bcs(8)
    peer = Peer(bcs[:7], chunk=2)
    archive = holding(bcs[:2])
    catch_up = replica(archive, peer.fetch, None)
    assert catch_up.add(7, bcs[7], prior(bcs, 7)) == (True, 8)
    assert peer.asked == [2, 4, 6]  # it stops asking once the gap is filled
    assert same(archive.bcs, bcs)
    assert catch_up.add(7, bcs[7], prior(bcs, 7)) == (False, 8)  # a retry is a duplicate


def test_an_add_past_a_gap_no_peer_holds_is_refused_and_writes_nothing() -> None:
    bcs = ram_bcs(6)
    peer = Peer(bcs[:3])  # holds only part of the gap
    archive = holding(bcs[:1])
    catch_up = replica(archive, peer.fetch, None)
    with pytest.raises(ArchiveError, match="skips ahead"):
        catch_up.add(5, bcs[5], prior(bcs, 5))
    assert same(archive.bcs, bcs[:1])  # what the peer had does not reach the add's head


def test_reach_answers_at_once_for_a_version_proven() -> None:
    bcs = ram_bcs(3)
    catch_up = replica(holding(bcs), Peer([]).fetch, master_of(bcs), wait_s=60.0)
    assert catch_up.catch_up() == 0 and catch_up.verified == 3
    assert catch_up.reach(3) and catch_up.reach(0)


def test_reach_waits_for_the_masters_adds_before_asking_peers() -> None:
    bcs = ram_bcs(5)
    peer = Peer(bcs)
    archive = holding(bcs[:3])
    catch_up = replica(archive, peer.fetch, master_of(bcs), wait_s=60.0)
    adding = threading.Thread(
        target=lambda: [catch_up.add(i, bcs[i], prior(bcs, i)) for i in (3, 4)]
    )
    adding.start()
    assert catch_up.reach(5)
    adding.join()
    assert peer.asked == []


def test_reach_fetches_from_peers_once_the_wait_is_over() -> None:
    bcs = ram_bcs(6)
    peer = Peer(bcs, chunk=4)
    archive = holding(bcs[:1])
    catch_up = replica(archive, peer.fetch, master_of(bcs))
    assert catch_up.reach(6)
    assert peer.asked == [1, 5]
    assert same(archive.bcs, bcs)


def test_reach_refuses_a_version_no_peer_holds() -> None:
    bcs = ram_bcs(5)
    peer = Peer(bcs[:4])  # a peer behind the query, but ahead of the replica
    archive = holding(bcs[:2])
    assert not replica(archive, peer.fetch, master_of(bcs)).reach(5)
    assert len(archive) == 2  # nothing it could not prove is kept
    assert not replica(holding(bcs[:2]), nobody, master_of(bcs)).reach(3)


def test_reach_never_answers_from_records_the_master_has_not_vouched_for() -> None:
    bcs = ram_bcs(4)
    unproven = replica(holding(bcs), nobody, None)  # records loaded, no master to ask
    assert not unproven.reach(2) and unproven.verified == 0
    assert replica(holding(bcs), nobody, master_of(bcs[:2])).reach(2)


# -- forged, endless, stale and altered records ----------------------------------------------


def test_forged_records_are_never_stored_and_the_honest_peer_is_followed() -> None:
    bcs = ram_bcs(8)
    forged = ram_bcs(8, seed=9)
    liar, honest = Peer(bcs[:3] + forged[3:], name="liar"), Peer(bcs, chunk=2, name="honest")
    archive = holding(bcs[:3])
    catch_up = replica(archive, everyone(liar, honest), master_of(bcs))
    assert catch_up.catch_up() == 5
    assert same(archive.bcs, bcs)  # the liar's longer answer was tried first, and refused


def test_an_endless_peer_cannot_trap_a_replica() -> None:
    bcs = ram_bcs(4)
    endless = ram_bcs(64, seed=3)

    class Endless(Peer):
        def answer(self, start: int, stop: int) -> list[np.ndarray]:
            self.asked.append(start)
            return endless  # always more, whatever is asked

    peer = Endless(bcs)
    archive = holding(bcs[:1])
    catch_up = replica(archive, peer.fetch, master_of(bcs))
    assert catch_up.catch_up() == 0
    assert peer.asked == [1] and same(archive.bcs, bcs[:1])  # one question, nothing stored


def test_a_stale_folder_is_refused_against_the_masters_head() -> None:
    bcs, stale = ram_bcs(6), ram_bcs(4, seed=5)
    catch_up = replica(holding(stale), nobody, master_of(bcs[:3]))
    with pytest.raises(ChainMismatch, match="first 3 records"):
        catch_up.catch_up(from_scratch=True)
    assert catch_up.verified == 0


def test_a_stale_folder_behind_the_master_is_refused_once_a_peer_proves_the_chain() -> None:
    bcs, stale = ram_bcs(6), ram_bcs(2, seed=5)
    catch_up = replica(holding(stale), Peer(bcs).fetch, master_of(bcs))
    assert catch_up.catch_up() == 0  # its records do not extend to the head: nothing kept
    with pytest.raises(ChainMismatch, match="a peer's records reach the master's head"):
        catch_up.catch_up(from_scratch=True)


def test_an_altered_record_is_refused_by_the_next_add() -> None:
    bcs = ram_bcs(4)
    altered = [bc.copy() for bc in bcs]
    altered[1][0, 0] ^= 1
    catch_up = replica(holding(altered[:3]), nobody, None)
    with pytest.raises(ChainMismatch, match="first 3 records"):
        catch_up.add(3, bcs[3], prior(bcs, 3))
    with pytest.raises(ChainMismatch, match="record 1 is not the one"):  # a duplicate add
        replica(holding(altered[:3]), nobody, None).add(1, bcs[1], prior(bcs, 1))


def test_an_add_proves_the_records_before_it() -> None:
    bcs = ram_bcs(5)
    catch_up = replica(holding(bcs[:4]), nobody, None)
    assert catch_up.verified == 0
    assert catch_up.add(4, bcs[4], prior(bcs, 4)) == (True, 5)
    assert catch_up.verified == 5 and catch_up.chain.head == master_of(bcs)


def test_records_end_keeps_to_the_byte_budget() -> None:
    bcs = [np.zeros(10, np.uint8) for _ in range(5)]
    assert records_end(bcs, 0, 5, 30) == 3  # exactly three fit
    assert records_end(bcs, 0, 5, 29) == 2
    assert records_end(bcs, 1, 3, 10**6) == 3  # never past stop
    assert records_end(bcs, 2, 5, 0) == 3  # one BC even over budget
    assert records_end(bcs, 5, 5, 100) == 5  # nothing past the end
    assert records_end(bcs, 7, 5, 100) == 7  # a start beyond what is held
