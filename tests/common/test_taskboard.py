"""Exactly-once task bookkeeping: leases, departures, expiry, duplicates and stale jobs."""

from __future__ import annotations

import threading

from common.taskboard import TaskBoard


class FakeClock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_claims_hand_out_each_task_once_lowest_first() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=3, num_tasks=5)
    assert board.claim("a", 3, 2) == [0, 1]
    assert board.claim("b", 3, 2) == [2, 3]
    assert board.claim("a", 3, 10) == [4]
    assert board.claim("b", 3, 1) == []
    assert board.claim("a", 2, 1) == []  # another job's claim gets nothing


def test_departed_worker_tasks_go_to_another_and_every_task_counts_once() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=4)
    assert board.claim("dead", 0, 3) == [0, 1, 2]
    assert board.submit(0, 0, "dead-0") == "accepted"
    assert board.release_worker("dead") == 2
    assert board.claim("alive", 0, 10) == [1, 2, 3]
    for task in (1, 2, 3):
        assert board.submit(0, task, f"alive-{task}") == "accepted"
    assert board.done()
    assert board.ordered_results() == ["dead-0", "alive-1", "alive-2", "alive-3"]
    assert board.reassigned == 2


def test_late_duplicate_stale_and_unknown_results_are_dropped_and_counted() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=5, num_tasks=2)
    board.claim("a", 5, 2)
    assert board.submit(5, 0, "first") == "accepted"
    assert board.submit(5, 0, "again") == "duplicate"
    assert board.submit(4, 1, "old") == "old-job"
    assert board.submit(6, 1, "future") == "unknown-job"
    assert board.submit(5, 7, "nope") == "unknown-task"
    assert dict(board.dropped) == {"duplicate": 1, "old-job": 1, "unknown-job": 1,
                                   "unknown-task": 1}
    assert board.results == {0: "first"}


def test_expired_lease_is_reassigned_and_the_straggler_result_still_counts_once() -> None:
    clock = FakeClock()
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=1, lease_s=10.0, clock=clock)
    assert board.claim("slow", 0, 1) == [0]
    clock.now = 5.0
    assert board.claim("fast", 0, 1) == []
    clock.now = 11.0
    assert board.claim("fast", 0, 1) == [0]
    assert board.submit(0, 0, "slow") == "accepted"
    assert board.submit(0, 0, "fast") == "duplicate"
    assert board.ordered_results() == ["slow"]


def test_wait_returns_when_the_last_result_arrives() -> None:
    board: TaskBoard[int] = TaskBoard(job_id=0, num_tasks=2)
    board.claim("a", 0, 2)
    board.submit(0, 0, 10)
    assert not board.wait(0.01)
    thread = threading.Thread(target=board.submit, args=(0, 1, 11))
    thread.start()
    assert board.wait(30.0)
    thread.join()
    assert board.progress() == (2, 0, 0)
