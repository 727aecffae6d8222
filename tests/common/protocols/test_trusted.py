"""The master's own replays (run.verify_trusted): a trusted task is complete only once the
caller has played it, and colluding workers who agree on a lie are caught by it."""

from __future__ import annotations

import random

from common.protocols.arbiter import Arbiter
from common.protocols.taskboard import ARBITER


def test_colluders_that_agree_on_a_lie_pass_a_second_worker_but_not_the_master() -> None:
    # Every task checked by a second worker, and every task replayed by the master: the
    # two liars check each other and agree, so only the master's replay can tell.
    arbiter: Arbiter[str] = Arbiter(fraction=1.0, rng=random.Random(0), trusted=1.0)
    for worker in ("liar-1", "liar-2", "honest"):
        arbiter.joined(worker)
    board = arbiter.board(1, 2, lease_s=60.0, backup_after_s=60.0)
    assert board.claim("liar-1", 1, 2) == [0, 1] and board.claim("liar-2", 1, 2) == [0, 1]
    for task in (0, 1):
        assert board.submit(1, task, "liar-1", "lie") == "accepted"
        assert board.submit(1, task, "liar-2", "lie") == "accepted"
    assert not board.take_conflicts()  # they agree: no conflict for a second worker to see
    assert not board.done()  # but the master has not played them yet
    replays = list(arbiter.replays(board, after_s=0.0))
    assert [r.task for r in replays] == [0, 1]
    verdict = arbiter.settle(board, 0, replays[0].results, "truth")
    assert set(verdict.liars) == {"liar-1", "liar-2"}
    assert arbiter.eligible() == {"honest"} and arbiter.mismatches == 2


def test_a_trusted_task_that_agrees_completes_on_the_masters_replay() -> None:
    arbiter: Arbiter[str] = Arbiter(rng=random.Random(1), trusted=1.0)
    arbiter.joined("w")
    board = arbiter.board(3, 1, lease_s=60.0, backup_after_s=60.0)
    assert board.claim("w", 3, 1) == [0]
    assert board.submit(3, 0, "w", "r") == "accepted"
    assert not board.done() and list(board.unreplayed()) == [0]
    (replay,) = arbiter.replays(board, after_s=0.0)
    verdict = arbiter.settle(board, replay.task, replay.results, "r")
    assert verdict.liars == () and board.done()
    assert board.outcome_of(0) == {"w": "r", ARBITER: "r"} and not board.unreplayed()


def test_no_task_is_trusted_by_default() -> None:
    board = Arbiter[str]().board(1, 50, lease_s=60.0, backup_after_s=60.0)
    assert board.trusted == frozenset()


def test_a_lie_that_arrives_while_the_master_replays_is_judged_too() -> None:
    # The replay was asked for with liar-1's result alone; liar-2's copy of the same lie came
    # while the master played the task. Judging only the results the replay was asked for
    # banned liar-1 and left liar-2's lie standing as the task's result.
    arbiter: Arbiter[str] = Arbiter(fraction=1.0, rng=random.Random(0), trusted=1.0)
    for worker in ("liar-1", "liar-2", "honest"):
        arbiter.joined(worker)
    board = arbiter.board(1, 1, lease_s=60.0, backup_after_s=60.0)
    assert board.claim("liar-1", 1, 1) == [0] and board.claim("liar-2", 1, 1) == [0]
    assert board.submit(1, 0, "liar-1", "lie") == "accepted"
    (replay,) = arbiter.replays(board, after_s=0.0)
    assert replay.results == {"liar-1": "lie"}
    assert board.submit(1, 0, "liar-2", "lie") == "accepted"  # during the replay
    verdict = arbiter.settle(board, replay.task, replay.results, "truth")
    assert verdict.liars == ("liar-1", "liar-2") and arbiter.mismatches == 2
    assert board.done() and board.ordered_results() == ["truth"]
    assert arbiter.eligible() == {"honest"}
