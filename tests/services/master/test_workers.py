"""The master's watch on its workers: a loud line when none, or no honest one, can take
tasks, and a clear end once every live worker has been banned for too long (no bus)."""

from __future__ import annotations

import logging

import pytest

from common.protocols.arbiter import Arbiter
from services.master import workers
from services.master.settings import RunFailure
from services.master.workers import WorkerWatch


def banned_all(arbiter: Arbiter[int], *names: str) -> None:
    """Every named worker joins, then is caught lying on one task."""
    for name in names:
        arbiter.joined(name)
    board = arbiter.board(0, 1, 10.0, 10.0)
    arbiter.settle(board, 0, dict.fromkeys(names, 1), truth=2)


def test_no_worker_is_noted_and_nothing_ends(caplog) -> None:
    watch = WorkerWatch("r", Arbiter(), no_eligible_s=0.0, verifying=False)
    with caplog.at_level(logging.INFO, "nsres.master"):
        watch.note()
    assert "waiting for workers (none alive) on run r" in caplog.text
    assert watch.banned_since is None


def test_every_worker_banned_says_so_then_ends_the_run(caplog) -> None:
    arbiter: Arbiter[int] = Arbiter()
    banned_all(arbiter, "w1", "w2")
    assert arbiter.eligible() == frozenset() and arbiter.alive() == {"w1", "w2"}
    watch = WorkerWatch("r", arbiter, no_eligible_s=3600.0, verifying=True)
    with caplog.at_level(logging.ERROR, "nsres.master"):
        watch.note()
    assert "every live worker (w1, w2) was banned for lying" in caplog.text
    assert watch.banned_since is not None
    watch.no_eligible_s = 0.0
    with pytest.raises(RunFailure, match=r"no eligible worker for 0 s.*--resume"):
        watch.note()


def test_an_honest_worker_joining_resets_the_clock(caplog) -> None:
    arbiter: Arbiter[int] = Arbiter()
    banned_all(arbiter, "w1", "w2")
    watch = WorkerWatch("r", arbiter, no_eligible_s=3600.0, verifying=True)
    watch.note()
    arbiter.joined("w3")
    with caplog.at_level(logging.WARNING, "nsres.master"):
        watch.note()
    assert watch.banned_since is None
    assert "one eligible worker left (2 banned for lying)" in caplog.text


def test_tick_notes_only_every_waiting_note_s(monkeypatch) -> None:
    now = [100.0]
    monkeypatch.setattr(workers.time, "monotonic", lambda: now[0])
    notes: list[int] = []
    watch = WorkerWatch("r", Arbiter(), no_eligible_s=1.0, verifying=False)
    monkeypatch.setattr(watch, "note", lambda *_: notes.append(1))
    watch.job_starts()
    watch.tick()
    now[0] += workers.WAITING_NOTE_S + 0.1
    watch.tick()
    watch.tick()
    assert notes == [1]


def test_the_banned_wait_is_kept_to_the_tick_not_to_the_note(monkeypatch, caplog) -> None:
    # --banned-wait 3 ended the run 10-20 s after the last ban: the deadline was checked only
    # when the workers were noted (every WAITING_NOTE_S). It is checked at every tick.
    now = [100.0]
    monkeypatch.setattr(workers.time, "monotonic", lambda: now[0])
    arbiter: Arbiter[int] = Arbiter()
    banned_all(arbiter, "w1", "w2")
    watch = WorkerWatch("r", arbiter, no_eligible_s=1.0, verifying=True)
    watch.job_starts()
    with caplog.at_level(logging.ERROR, "nsres.master"):
        watch.tick()  # every worker banned: said at once, and the clock starts
    assert "every live worker (w1, w2) was banned for lying" in caplog.text
    now[0] += 0.5
    watch.tick()
    now[0] += 0.6
    with pytest.raises(RunFailure):
        watch.tick()  # 1.1 s after the ban, long before the next note is due
