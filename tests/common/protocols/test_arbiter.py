"""The verification arbiter: which tasks are checked, whom to replay, whom to distrust."""

from __future__ import annotations

import random

import pytest

from common.protocols.arbiter import Arbiter, pick_verified
from common.protocols.taskboard import ARBITER, TaskBoard


def test_nothing_is_checked_at_fraction_zero_or_in_an_empty_job() -> None:
    assert pick_verified(10, 0.0) == frozenset()
    assert pick_verified(10, -1.0) == frozenset()
    assert pick_verified(0, 1.0) == frozenset()


def test_every_task_is_checked_at_fraction_one_or_more() -> None:
    assert pick_verified(4, 1.0) == frozenset(range(4))
    assert pick_verified(3, 2.5) == frozenset(range(3))


def test_a_fraction_checks_its_share_on_average_and_never_a_task_twice() -> None:
    rng = random.Random(7)
    sizes = [len(pick_verified(10, 0.25, rng)) for _ in range(4000)]
    assert set(sizes) == {2, 3}  # 2.5 expected: two or three, never more
    assert sum(sizes) / len(sizes) == pytest.approx(2.5, abs=0.05)
    assert all(t in range(10) for t in pick_verified(10, 0.25, rng))


def test_the_pick_is_the_same_for_the_same_rng_draws() -> None:
    assert pick_verified(50, 0.3, random.Random(1)) == pick_verified(50, 0.3, random.Random(1))


def test_only_live_undistrusted_workers_are_eligible() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    arbiter.joined("a")
    arbiter.joined("b")
    assert arbiter.eligible() == {"a", "b"}
    board = two_results(arbiter, task=0, a="r", b="lie")
    arbiter.settle(board, 0, board.outcome_of(0), "r")
    assert arbiter.eligible() == {"a"} and arbiter.banned() == {"b"}
    assert arbiter.alive() == {"a", "b"}  # distrusted, but still alive
    arbiter.left("a")
    assert arbiter.eligible() == frozenset() and arbiter.alive() == {"b"}


def test_a_board_checks_the_arbiters_fraction_and_compares_with_its_agree() -> None:
    arbiter: Arbiter[float] = Arbiter(lambda x, y: abs(x - y) < 0.5, fraction=1.0)
    board = arbiter.board(job_id=3, num_tasks=2, lease_s=60.0, backup_after_s=10.0)
    assert (board.job_id, board.num_tasks, board.verify) == (3, 2, frozenset({0, 1}))
    assert board.lease_s == 60.0 and board.backup_after_s == 10.0
    assert board.agree(1.0, 1.2) and not board.agree(1.0, 2.0)
    assert Arbiter[str]().board(0, 5, 1.0, 1.0).verify == frozenset()  # fraction 0


def two_results(arbiter: Arbiter[str], task: int, a: str, b: str) -> TaskBoard[str]:
    """A one-task checked job whose task workers a and b both played."""
    board = arbiter.board(job_id=0, num_tasks=task + 1, lease_s=60.0, backup_after_s=60.0)
    assert task in board.claim("a", 0, task + 1) and task in board.claim("b", 0, task + 1)
    assert board.submit(0, task, "a", a) == "accepted"
    assert board.submit(0, task, "b", b) == "accepted"
    return board


def test_agreeing_results_need_no_replay() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    for worker in "ab":
        arbiter.joined(worker)
    board = two_results(arbiter, task=0, a="r", b="r")
    assert list(arbiter.replays(board, 0.0)) == []
    assert board.done() and arbiter.mismatches == 0


def test_a_conflict_is_replayed_and_the_worker_the_replay_refutes_is_distrusted() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    for worker in "ab":
        arbiter.joined(worker)
    board = two_results(arbiter, task=0, a="right", b="wrong")
    (replay,) = arbiter.replays(board, 0.0)
    assert (replay.task, replay.results, replay.first_orphan) == (
        0, {"a": "right", "b": "wrong"}, False,
    )  # fmt: skip
    verdict = arbiter.settle(board, replay.task, replay.results, "right")
    assert verdict.disputed and verdict.workers == ["a", "b"]
    assert verdict.liars == ("b",) and verdict.honest == ["a"]
    assert verdict.dropped == {"b": 1} and verdict.truth == "right"
    assert arbiter.mismatches == 1 and arbiter.banned() == {"b"}
    assert board.done() and board.ordered_results() == ["right"]
    assert list(arbiter.replays(board, 0.0)) == []  # settled once


def test_a_replay_that_agrees_with_neither_distrusts_both() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    board = two_results(arbiter, task=0, a="one", b="two")
    (replay,) = arbiter.replays(board, 0.0)
    verdict = arbiter.settle(board, 0, replay.results, "three")
    assert verdict.liars == ("a", "b") and verdict.honest == []
    assert arbiter.mismatches == 2 and arbiter.banned() == {"a", "b"}
    assert board.ordered_results() == ["three"]


def test_a_distrusted_worker_loses_its_other_results_of_the_job() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    for worker in "abc":
        arbiter.joined(worker)
    board = arbiter.board(job_id=0, num_tasks=2, lease_s=60.0, backup_after_s=60.0)
    assert board.claim("b", 0, 4) == [0, 1]
    assert board.claim("a", 0, 4) == [0, 1]
    for task in (0, 1):
        assert board.submit(0, task, "b", f"lie{task}") == "accepted"
    assert board.submit(0, 0, "a", "r0") == "accepted"
    (replay,) = arbiter.replays(board, 0.0)
    verdict = arbiter.settle(board, 0, replay.results, "r0")
    assert verdict.dropped == {"b": 2}  # task 1's result went too
    assert board.outcome_of(1) == {}
    assert not board.done()


def test_a_check_no_other_worker_can_take_is_an_orphan_noted_once() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    arbiter.joined("a")
    board = arbiter.board(job_id=0, num_tasks=2, lease_s=60.0, backup_after_s=60.0)
    assert board.claim("a", 0, 2) == [0, 1]
    assert board.submit(0, 0, "a", "r0") == "accepted"
    assert board.submit(0, 1, "a", "r1") == "accepted"
    assert list(arbiter.replays(board, after_s=3600.0)) == []  # not lonely for long enough
    replays = list(arbiter.replays(board, after_s=0.0))
    assert [(r.task, r.results, r.first_orphan) for r in replays] == [
        (0, {"a": "r0"}, True), (1, {"a": "r1"}, False),
    ]  # fmt: skip
    verdict = arbiter.settle(board, 0, {"a": "r0"}, "r0")
    assert not verdict.disputed and verdict.liars == () and verdict.workers == ["a"]
    arbiter.settle(board, 1, {"a": "r1"}, "r1")
    assert board.done() and board.ordered_results() == ["r0", "r1"]


def test_the_first_orphan_of_a_later_job_is_not_noted_again() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    arbiter.joined("a")
    for job in (0, 1):
        board = arbiter.board(job_id=job, num_tasks=1, lease_s=60.0, backup_after_s=60.0)
        assert board.claim("a", job, 1) == [0]
        assert board.submit(job, 0, "a", "r") == "accepted"
        (replay,) = arbiter.replays(board, 0.0)
        assert replay.first_orphan is (job == 0)


def test_orphans_are_looked_for_only_once_the_conflicts_are_settled() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    for worker in "ab":
        arbiter.joined(worker)
    board = arbiter.board(job_id=0, num_tasks=2, lease_s=60.0, backup_after_s=60.0)
    assert board.claim("a", 0, 1) == [0]
    assert board.claim("b", 0, 2) == [1, 0]
    assert board.submit(0, 0, "a", "lie") == "accepted"
    assert board.submit(0, 0, "b", "r0") == "accepted"
    assert board.submit(0, 1, "b", "r1") == "accepted"  # a may still check it
    replays = arbiter.replays(board, 0.0)
    conflict = next(replays)
    assert conflict.task == 0
    assert arbiter.settle(board, 0, conflict.results, "r0").liars == ("a",)
    orphan = next(replays)  # with a distrusted, nobody else can check task 1
    assert (orphan.task, orphan.results, orphan.first_orphan) == (1, {"b": "r1"}, True)
    assert next(replays, None) is None


def test_the_callers_own_earlier_result_is_not_judged() -> None:
    arbiter: Arbiter[str] = Arbiter(fraction=1.0)
    board = two_results(arbiter, task=0, a="r", b="r")
    verdict = arbiter.settle(board, 0, {ARBITER: "old", "b": "r", "a": "r"}, "r")
    assert verdict.workers == ["a", "b"] and verdict.liars == ()
