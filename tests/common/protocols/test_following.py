"""When a worker's run ends, and which run it serves next: the events, without a bus."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import pytest

from common.protocols.following import UNANSWERED_LIMIT, Itinerary, RunEnd, RunWatch


def watch(follow: bool = True) -> tuple[RunWatch, threading.Event]:
    """A watch and the event that tells its worker to stop."""
    stopping = threading.Event()
    return RunWatch(follow, stopping.is_set), stopping


@pytest.mark.parametrize("follow", [True, False])
def test_a_done_status_is_believed_only_once_the_master_confirms_it(follow: bool) -> None:
    run, _ = watch(follow)
    run.status_done()
    assert run.end() is None and run.done_unchecked()  # a forged one must not end the run
    assert run.done_checked(None) is False  # no answer: asked again
    assert run.done_unchecked() and run.end() is None
    assert run.done_checked(True) is False
    assert run.end() == RunEnd.DONE and not run.done_unchecked()


def test_a_done_status_the_master_denies_is_bad_input_and_the_run_goes_on() -> None:
    run, _ = watch()
    run.status_done()
    assert run.done_checked(False) is True  # the status lied: the caller counts it
    assert not run.done_unchecked() and run.end() is None
    run.status_done()  # a later, true one is checked again
    assert run.done_checked(True) is False and run.end() == RunEnd.DONE


def test_a_claim_does_not_wait_while_a_done_status_waits_for_its_check() -> None:
    run, stopping = watch()
    assert not run.cancels() and not run.cancels(claim=True)
    run.status_done()
    assert run.cancels(claim=True)  # the check comes first
    assert not run.cancels()  # the check itself, or a novelty query, waits
    stopping.set()
    assert run.cancels()


def test_the_run_ends_for_a_follower_when_its_last_master_goes() -> None:
    run, _ = watch()
    assert run.master_seen("m1", True) is False
    assert run.master_seen("m2", True) is False  # a restarted master may come first
    assert run.master_seen("m1", False) is False
    assert run.end() is None
    assert run.master_seen("m2", False) is True  # the query in flight stops waiting
    assert run.end() == RunEnd.MASTER_LEFT and run.cancels()
    run.master_seen("m3", True)
    assert run.end() == RunEnd.MASTER_LEFT  # discovery, not this run, finds it again


def test_a_done_status_then_the_masters_leave_is_the_end_of_the_run() -> None:
    run, _ = watch()
    run.master_seen("m", True)
    run.status_done()  # the master's last word, never confirmed
    run.master_seen("m", False)
    assert run.end() == RunEnd.DONE


def test_a_stop_outweighs_everything() -> None:
    run, stopping = watch()
    run.status_done()
    run.done_checked(True)
    stopping.set()
    assert run.end() == RunEnd.STOPPED


def test_only_a_follower_checks_that_a_master_answers_before_fetching_the_job() -> None:
    follower, _ = watch(follow=True)
    pinned, _ = watch(follow=False)
    assert follower.fetching() and not pinned.fetching()
    follower.unreachable()  # joined in its master's last second
    assert follower.end() == RunEnd.MASTER_LEFT


@pytest.mark.parametrize(
    ("follow", "holds_job", "over", "end"),
    [
        (True, False, True, RunEnd.MASTER_LEFT),  # "run over" and nothing to play
        (True, True, True, None),  # it plays on; the done status ends the run
        (True, False, None, None),  # no answer
        (True, False, False, None),  # served
        (False, False, True, None),  # a pinned worker waits for the done status
    ],
)
def test_a_run_over_answer_ends_a_followers_run_only_when_it_holds_no_job(
    follow: bool, holds_job: bool, over: bool | None, end: RunEnd | None
) -> None:
    run, _ = watch(follow)
    run.fetched(holds_job, over)
    assert run.end() == end


def test_a_follower_takes_a_master_that_answers_no_claims_as_gone() -> None:
    run, _ = watch()
    for _ in range(UNANSWERED_LIMIT - 1):
        assert run.claim_unanswered() is True  # ask if the run is over
        run.master_checked(None)  # no verdict either
    assert run.end() is None
    run.claim_answered()  # an answer starts the count again
    for _ in range(UNANSWERED_LIMIT - 1):
        run.claim_unanswered()
        run.master_checked(None)
    assert run.end() is None
    run.claim_unanswered()
    run.master_checked(None)
    assert run.end() == RunEnd.MASTER_LEFT


@pytest.mark.parametrize(("over", "end"), [(True, RunEnd.MASTER_LEFT), (False, None)])
def test_one_unanswered_claim_and_the_masters_word_decide(over: bool, end: RunEnd | None) -> None:
    run, _ = watch()
    assert run.claim_unanswered()
    run.master_checked(over)
    assert run.end() == end


def test_a_pinned_worker_does_not_count_unanswered_claims() -> None:
    run, _ = watch(follow=False)
    for _ in range(UNANSWERED_LIMIT + 1):
        assert run.claim_unanswered() is False  # nothing to ask
    assert run.unanswered == 0 and run.end() is None


class Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def lone(grace_s: float = 10.0) -> tuple[RunWatch, Clock]:
    """The watch of a worker that does not follow, on a hand-moved clock."""
    clock = Clock()
    return RunWatch(False, grace_s=grace_s, clock=clock), clock


def test_a_lone_worker_waits_for_its_master_then_asks_and_leaves() -> None:
    """It claimed for ever once it had missed the done status and its master had gone."""
    run, clock = lone()
    run.master_seen("m", True)
    assert run.master_seen("m", False) is False  # no claim cut short: the master may be back
    clock.now = 9.0
    assert not run.overdue() and run.end() is None
    run.master_seen("m2", True)  # restarted with --resume within the grace: served on
    clock.now = 30.0
    assert not run.overdue()
    run.master_seen("m2", False)
    clock.now = 40.0
    assert run.overdue() and run.away_s() == 10.0
    assert run.away_checked(True) is True  # the run is over, or no master serves it
    assert run.end() == RunEnd.MASTER_LEFT and not run.overdue()


@pytest.mark.parametrize(
    ("token", "over", "end", "overdue_again_at"),
    [
        (False, None, RunEnd.MASTER_LEFT, None),  # gone, and nobody answers
        (True, None, None, 20.0),  # a token that says nothing: another grace
        (True, False, None, None),  # the master serves a job: it is back
    ],
)
def test_a_lone_worker_whose_claims_go_unanswered_asks_after_the_grace(
    token: bool, over: bool | None, end: RunEnd | None, overdue_again_at: float | None
) -> None:
    run, clock = lone()
    if token:
        run.master_seen("m", True)
    assert run.claim_unanswered() is False  # nothing to ask yet: the grace starts
    clock.now = 5.0
    run.claim_answered()  # an answer: the master is there
    run.claim_unanswered()
    clock.now = 14.0
    assert not run.overdue()
    clock.now = 15.0
    assert run.overdue()
    assert run.away_checked(over) is (end is not None) and run.end() == end
    clock.now = 25.0
    run.claim_unanswered()
    assert run.overdue() is (overdue_again_at is not None and clock.now >= overdue_again_at)


def test_a_follower_has_no_grace() -> None:
    run = RunWatch(True, grace_s=0.001, clock=Clock())
    run.master_seen("m", True)
    assert run.master_seen("m", False) is True and not run.overdue()


@dataclass(frozen=True)
class Offer:
    """A run on offer, as a spec names it."""

    run: str
    created: float


def test_the_newest_run_is_tried_first_and_a_finished_one_never_again() -> None:
    old, new, newest = Offer("a", 1.0), Offer("b", 2.0), Offer("c", 3.0)
    plan = Itinerary(follow=True)
    assert plan.candidates([old, newest, new]) == [newest, new, old]
    assert plan.ended(newest, RunEnd.DONE) is True  # on to the next run
    assert plan.candidates([old, newest, new]) == [new, old]
    assert plan.ended(new, RunEnd.MASTER_LEFT) is True
    assert plan.candidates([old, newest, new]) == [new, old]  # its master may come back
    resumed = Offer("c", 4.0)  # a master that resumes its run makes a new spec
    assert plan.candidates([resumed, newest]) == [resumed]


def test_a_stop_ends_the_itinerary_and_a_pinned_worker_serves_one_run() -> None:
    run = Offer("a", 1.0)
    assert Itinerary(follow=True).ended(run, RunEnd.STOPPED) is False
    for end in RunEnd:
        assert Itinerary(follow=False).ended(run, end) is False
