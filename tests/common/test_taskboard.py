"""Task bookkeeping: leases, holders, caps, departures, expiry, backups and verification."""

from __future__ import annotations

import random
import threading

from common.protocols.taskboard import ARBITER, TaskBoard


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
    assert board.claim("c", 2, 1) == []  # another job's claim gets nothing


def test_a_worker_holds_at_most_its_batch_and_its_share() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=10)
    assert board.claim("a", 0, 3) == [0, 1, 2]
    assert board.claim("a", 0, 3) == []  # still holds three: nothing more
    assert board.submit(0, 0, "a", "r0") == "accepted"
    assert board.claim("a", 0, 3) == [3]  # back to three unfinished
    alive = {"a", "b", "c", "d", "e"}  # ten tasks among five: two each
    assert board.claim("b", 0, 1000, alive) == [4]  # six left among five: one a grant
    assert board.claim("b", 0, 1000, alive) == [5]
    assert board.claim("b", 0, 1000, alive) == []


def test_a_grant_is_its_part_of_what_is_left_and_single_tasks_at_the_end() -> None:
    """Guided grants: a claim for many gets the untouched tasks left over twice the alive
    workers, so the job's tail goes out one task at a time; every task goes out once."""
    clock = FakeClock()
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=100, clock=clock)
    alive = ["a", "b", "c", "d", "e"]
    sizes, granted = [], []
    while len(granted) < 100:
        for worker in alive:
            tasks = board.claim(worker, 0, 64, alive)
            sizes.append(len(tasks))
            granted += tasks
            for task in tasks:
                board.submit(0, task, worker, f"r{task}")
        clock.now += 1.0
    assert sorted(granted) == list(range(100))
    assert sizes[:3] == [10, 9, 9]  # ceil(100 / 10), ceil(90 / 10), ceil(81 / 10)
    grants = [size for size in sizes if size]
    assert grants[-5:] == [1, 1, 1, 1, 1]
    assert len(grants) < 40  # far fewer claims than tasks
    assert board.pending_s() == clock.now - 1.0  # the last untouched task went in the last round
    assert board.claim("a", 0, 64, None) == []


def test_pending_time_ends_with_the_last_untouched_grant_and_resumes_on_a_return() -> None:
    clock = FakeClock()
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=2, clock=clock)
    clock.now = 2.0
    assert board.claim("a", 0, 2) == [0, 1]
    clock.now = 5.0
    assert board.pending_s() == 2.0
    assert board.release_worker("a") == 2  # both back among the untouched
    clock.now = 7.0
    assert board.pending_s() == 7.0
    assert board.claim("b", 0, 2) == [0, 1]
    clock.now = 9.0
    assert board.pending_s() == 7.0


def test_only_the_worker_holding_the_lease_is_believed() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=3)
    assert board.claim("honest", 0, 1) == [0]
    assert board.submit(0, 0, "forger", "1e9") == "not-leased"  # holds nothing
    assert board.submit(0, 1, "honest", "r1") == "not-leased"  # holds 0, not 1
    assert board.submit(0, 2, "forger", "1e9") == "not-leased"  # nobody holds 2
    assert board.submit(0, 0, "honest", "r0") == "accepted"
    assert board.results == {0: "r0"}
    assert dict(board.dropped) == {"not-leased": 3}


def test_departed_worker_tasks_go_to_another_and_every_task_counts_once() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=4)
    assert board.claim("dead", 0, 3) == [0, 1, 2]
    assert board.submit(0, 0, "dead", "dead-0") == "accepted"
    assert board.release_worker("dead") == 2
    assert board.submit(0, 1, "dead", "late") == "not-leased"  # its lease went with it
    assert board.claim("alive", 0, 10) == [1, 2, 3]
    for task in (1, 2, 3):
        assert board.submit(0, task, "alive", f"alive-{task}") == "accepted"
    assert board.done()
    assert board.ordered_results() == ["dead-0", "alive-1", "alive-2", "alive-3"]
    assert board.reassigned == 2


def test_late_duplicate_stale_and_unknown_results_are_dropped_and_counted() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=5, num_tasks=2)
    board.claim("a", 5, 2)
    assert board.submit(5, 0, "a", "first") == "accepted"
    assert board.submit(5, 0, "a", "again") == "duplicate"
    assert board.submit(4, 1, "a", "old") == "old-job"
    assert board.submit(6, 1, "a", "future") == "unknown-job"
    assert board.submit(5, 7, "a", "nope") == "unknown-task"
    assert dict(board.dropped) == {
        "duplicate": 1,
        "old-job": 1,
        "unknown-job": 1,
        "unknown-task": 1,
    }
    assert board.results == {0: "first"}


def test_expired_lease_goes_to_another_worker_not_back_to_its_holder() -> None:
    clock = FakeClock()
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=1, lease_s=10.0, clock=clock)
    assert board.claim("slow", 0, 1) == [0]
    clock.now = 5.0
    assert board.claim("fast", 0, 1) == []
    clock.now = 11.0
    assert board.claim("slow", 0, 1, {"slow", "fast"}) == []  # it let its lease run out
    assert board.claim("fast", 0, 1, {"slow", "fast"}) == [0]
    assert board.submit(0, 0, "slow", "slow") == "not-leased"  # the straggler's lease is gone
    assert board.submit(0, 0, "fast", "fast") == "accepted"
    assert board.ordered_results() == ["fast"]
    assert board.reassigned == 1


def test_a_revoked_task_goes_to_another_worker_first() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=1)
    assert board.claim("bad", 0, 1) == [0]
    assert board.revoke(0, "other") is False
    assert board.revoke(0, "bad") is True
    assert board.claim("bad", 0, 1, {"bad", "good"}) == []
    assert board.claim("good", 0, 1, {"bad", "good"}) == [0]
    assert board.reassigned == 1


def test_a_lone_worker_gets_back_the_task_whose_lease_it_let_expire() -> None:
    clock = FakeClock()
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=1, lease_s=10.0, clock=clock)
    assert board.claim("only", 0, 1, {"only"}) == [0]
    clock.now = 11.0
    assert board.claim("only", 0, 1, {"only"}) == [0]


def test_an_idle_worker_gets_a_backup_of_a_task_held_too_long() -> None:
    clock = FakeClock()
    board: TaskBoard[str] = TaskBoard(
        job_id=0, num_tasks=2, lease_s=600.0, clock=clock, backup_after_s=10.0
    )
    assert board.claim("ghost", 0, 1) == [0]
    assert board.claim("honest", 0, 1) == [1]
    assert board.submit(0, 1, "honest", "r1") == "accepted"
    clock.now = 5.0
    assert board.claim("honest", 0, 1) == []  # held for 5 s: not yet
    clock.now = 10.0
    assert board.claim("honest", 0, 1) == [0]
    assert board.claim("third", 0, 1) == []  # one backup at a time
    assert board.submit(0, 0, "honest", "r0") == "accepted"
    assert board.submit(0, 0, "ghost", "forged") == "duplicate"
    assert board.ordered_results() == ["r0", "r1"]


def test_a_verified_task_needs_two_agreeing_workers() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=2, verify=frozenset({0}))
    assert board.claim("a", 0, 5) == [0, 1]
    assert board.claim("a", 0, 5) == []  # never the check of its own task
    assert board.claim("b", 0, 5) == [0]
    assert board.submit(0, 0, "a", "x") == "accepted"
    assert board.submit(0, 1, "a", "y") == "accepted"
    assert not board.done()
    assert board.submit(0, 0, "b", "x") == "accepted"
    assert board.done() and board.ordered_results() == ["x", "y"]
    assert board.take_conflicts() == {}


def test_disagreeing_results_are_a_conflict_settled_by_the_caller() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=3, verify=frozenset({0}))
    assert board.claim("liar", 0, 2) == [0, 1]
    assert board.claim("honest", 0, 2) == [2, 0]
    for task, value in ((0, "lie"), (1, "lie-1")):
        assert board.submit(0, task, "liar", value) == "accepted"
    assert board.submit(0, 2, "honest", "r2") == "accepted"
    assert board.submit(0, 0, "honest", "r0") == "accepted"
    assert not board.done()
    assert board.take_conflicts() == {0: {"liar": "lie", "honest": "r0"}}
    board.settle(0, "r0")  # the caller's own replay
    assert board.discard_worker("liar") == 2
    assert board.outcome_of(0) == {"honest": "r0", ARBITER: "r0"}
    assert not board.done()  # task 1 was the liar's: it is open again
    assert board.claim("honest", 0, 5) == [1]
    assert board.submit(0, 1, "honest", "r1") == "accepted"
    assert board.ordered_results() == ["r0", "r1", "r2"]


def test_a_check_no_other_worker_can_take_is_an_orphan() -> None:
    clock = FakeClock()
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=2, verify=frozenset({0, 1}), clock=clock)
    assert board.claim("only", 0, 5) == [0, 1]
    board.submit(0, 0, "only", "r0")
    assert board.orphans({"only"}, after_s=5.0) == []  # another worker may yet come
    clock.now = 5.0
    assert board.orphans({"only"}, after_s=5.0) == [0]
    assert board.orphans({"only"}) == [0]  # task 1 is still held
    assert board.orphans({"only", "other"}) == []
    board.settle(0, "r0")
    assert board.orphans({"only"}) == []


def test_wait_returns_when_the_last_result_arrives() -> None:
    board: TaskBoard[int] = TaskBoard(job_id=0, num_tasks=2)
    board.claim("a", 0, 2)
    board.submit(0, 0, "a", 10)
    assert not board.wait(0.01)
    thread = threading.Thread(target=board.submit, args=(0, 1, "a", 11))
    thread.start()
    assert board.wait(30.0)
    thread.join()
    assert board.progress() == (2, 0, 0)


def test_accepted_results_are_a_copy_taken_under_the_lock() -> None:
    board: TaskBoard[str] = TaskBoard(job_id=0, num_tasks=3)
    board.claim("a", 0, 3)
    board.submit(0, 2, "a", "r2")
    board.submit(0, 0, "a", "r0")
    seen = board.accepted()
    assert seen == ["r2", "r0"]  # in the order they came
    board.submit(0, 1, "a", "r1")
    assert seen == ["r2", "r0"] and board.accepted() == ["r2", "r0", "r1"]
    got: list[list[str]] = []
    reader = threading.Thread(target=lambda: got.append(board.accepted()))
    with board._lock:  # as while a submit is under way
        reader.start()
        reader.join(0.2)
        assert reader.is_alive() and not got  # the reader waits for the lock
    reader.join(30.0)
    assert got == [["r2", "r0", "r1"]]


def test_held_counts_and_expiry_match_a_scan_of_every_lease_through_random_traffic() -> None:
    """The per-worker counts, the deadline heap and the oldest grant (which decides whether
    any backup is due) agree with scanning every lease."""
    rng = random.Random(7)
    now = [0.0]
    board: TaskBoard[int] = TaskBoard(
        job_id=1, num_tasks=60, lease_s=5.0, clock=lambda: now[0], verify=frozenset({3, 9})
    )
    workers = [f"w{i}" for i in range(6)]
    for _ in range(3000):
        worker, op = rng.choice(workers), rng.random()
        if op < 0.45:
            board.claim(worker, 1, rng.randint(1, 4), alive=workers)
        elif op < 0.8:
            held = [t for t in range(60) if worker in board.holders(t)]
            if held:
                board.submit(1, rng.choice(held), worker, 0)
        elif op < 0.85:
            board.release_worker(worker)
        elif op < 0.9 and (held := [t for t in range(60) if worker in board.holders(t)]):
            board.revoke(rng.choice(held), worker)
        else:
            now[0] += rng.uniform(0.0, 3.0)
        board.claim("probe", 2, 0)  # a claim for another job: it only expires leases
        for w in [*workers, "probe"]:
            scanned = sum(w in holders for holders in board.leases.values())
            assert board._held[w] == scanned, w
        assert all(
            lease.deadline > now[0]
            for holders in board.leases.values()
            for lease in holders.values()
        )
        grants = [lease.granted for holders in board.leases.values() for lease in holders.values()]
        assert board._oldest_grant(now[0]) == min(grants, default=now[0])
