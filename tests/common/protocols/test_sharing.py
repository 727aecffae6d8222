"""A following worker's share of its time among runs: fair, work-conserving, not fooled by a
spec that says it is the newest, and no credit for idle time."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import pytest

from common.protocols.sharing import FairShare, ranked


@dataclass(frozen=True)
class Offer:
    """A run on offer, as a spec names it."""

    run: str
    created: float


def play(share: FairShare, seconds: dict[str, float], turns: int, now: float = 0.0) -> Counter:
    """turns turns on one clock, each run's turn taking its seconds; the turns each run got."""
    got: Counter[str] = Counter()
    for _ in range(turns):
        run = share.next(now)
        assert run is not None
        got[run] += 1
        now += seconds[run]
        share.turn(run, seconds[run], 0.0, now)
    return got


def test_runs_with_pending_tasks_take_turns_round_robin() -> None:
    share = FairShare()
    for run in ("a", "b", "c"):
        share.add(run, 0.0)
    order = []
    now = 0.0
    for _ in range(6):
        run = share.next(now)
        assert run is not None
        order.append(run)
        now += 1.0
        share.turn(run, 1.0, 0.0, now)
    assert order == ["a", "b", "c", "a", "b", "c"]


def test_each_run_gets_an_equal_share_of_the_time_whatever_its_episode_length() -> None:
    share = FairShare()
    share.add("long", 0.0)
    share.add("short", 0.0)
    got = play(share, {"long": 3.0, "short": 1.0}, 400)
    time_long, time_short = 3.0 * got["long"], 1.0 * got["short"]
    assert time_long == pytest.approx(time_short, rel=0.02)  # not 3:1 as turns alone would give
    assert got["short"] == pytest.approx(3 * got["long"], rel=0.03)


def test_a_run_with_nothing_pending_waits_and_its_time_goes_to_the_others() -> None:
    share = FairShare()
    share.add("busy", 0.0)
    share.add("idle", 0.0)
    assert share.next(0.0) == "busy"
    share.turn("busy", 1.0, 0.0, 1.0)
    assert share.next(1.0) == "idle"
    share.turn("idle", 0.01, 0.5, 1.01)  # its claim found nothing: due again at 1.51
    assert [share.next(t) for t in (1.01, 1.2)] == ["busy", "busy"]  # work-conserving
    assert share.wait_s(1.2) == 0.0
    share.turn("busy", 5.0, 0.0, 6.2)
    share.remove("busy")
    assert share.next(1.3) is None and share.wait_s(1.3) == pytest.approx(0.21)
    share.poke("idle", 1.3)  # its master published a job
    assert share.next(1.3) == "idle"


def test_a_run_back_from_waiting_gets_its_turn_but_no_burst() -> None:
    share = FairShare()
    share.add("a", 0.0)
    share.add("b", 0.0)
    share.turn("b", 0.0, 1000.0, 0.0)  # b has nothing for a long while
    assert play(share, {"a": 1.0}, 100) == Counter(a=100)
    share.poke("b", 100.0)
    got = play(share, {"a": 1.0, "b": 1.0}, 10, now=100.0)
    assert got == Counter(a=5, b=5)  # b did not bank the 100 s it had nothing to do


def test_a_run_that_joins_late_starts_level_with_the_others() -> None:
    """A new run (any spec, a rogue's too) starts at the tag of the last run served: it does
    not take every turn until it has had as much time as runs that started hours ago."""
    share = FairShare()
    share.add("old", 0.0)
    play(share, {"old": 1.0}, 3600)
    share.add("new", 3600.0)
    got = play(share, {"old": 1.0, "new": 1.0}, 20, now=3600.0)
    assert got == Counter(old=10, new=10)


def test_a_turn_of_a_run_removed_meanwhile_is_ignored_and_an_empty_share_waits() -> None:
    share = FairShare()
    assert share.next(0.0) is None and share.wait_s(0.0) is None
    share.add("a", 0.0)
    share.add("a", 5.0)  # joined twice: one run
    assert share.runs() == ["a"] and share.next(0.0) == "a"
    share.remove("a")
    share.turn("a", 1.0, 0.0, 1.0)
    share.poke("a", 1.0)
    assert share.runs() == [] and share.next(1.0) is None


def test_a_run_that_keeps_granting_gets_half_of_a_pool_not_all_of_it() -> None:
    """Two runs on a pool of 8 workers: an honest one with a job of 400 one-second tasks and
    a rogue whose master grants without end. The honest job takes twice as long as alone
    (50 s), not for ever: the rogue gets half the pool while the job lasts, not all of it."""
    clocks = {FairShare(): 0.0 for _ in range(8)}
    for share in clocks:
        share.add("rogue", 0.0)
        share.add("honest", 0.0)
    pending, finished, idle = 400, 0.0, 0.0
    while min(clocks.values()) < 300.0:
        share, now = min(clocks.items(), key=lambda item: item[1])
        run = share.next(now)
        if run is None:
            clocks[share] = now + (share.wait_s(now) or 0.0)
            continue
        has = run == "rogue" or pending > 0
        took = 1.0 if has else 0.01  # an empty claim: a round trip, then the pacing
        pending -= run == "honest" and pending > 0
        finished = finished or (now + took if pending == 0 else 0.0)
        idle += 0.0 if has else took
        share.turn(run, took, 0.0 if has else 0.5, now + took)
        clocks[share] = now + took
    assert 100.0 <= finished <= 102.0, finished
    assert idle < 0.05 * 8 * 300, idle  # work-conserving: the rest went to the rogue


def test_a_spec_that_claims_to_be_the_newest_is_ranked_like_any_other() -> None:
    offers = [Offer("sweep-s0", 100.0), Offer("sweep-s1", 101.0), Offer("rogue", 1e12)]
    firsts = Counter(ranked(offers, f"host-{i}")[0].run for i in range(300))
    assert set(firsts) == {"sweep-s0", "sweep-s1", "rogue"}
    assert max(firsts.values()) < 150, firsts  # about a third each, not all for the rogue
    assert ranked(offers, "w1") == ranked(list(reversed(offers)), "w1")  # an order per worker
    resumed = Offer("sweep-s0", 200.0)  # a resumed run is a new spec: ranked afresh
    assert {o.run for o in ranked([*offers, resumed], "w1")} == {"sweep-s0", "sweep-s1", "rogue"}
