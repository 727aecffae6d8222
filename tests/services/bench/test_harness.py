"""The load rig's simulated workers follow the master as a real worker does: a grant that
names a newer job than the one their feed holds (its publication was missed while the
router was away) makes the feed ask the master for its current job, instead of claiming
the old one for ever (the scale bench hung on that)."""

from __future__ import annotations

import collections
import threading
from typing import Any

from common import wire
from services.bench.harness import FakeWorker, JobFeed
from tests.support.messages import job


class Master:
    """A stand-in for the worker's bus: the master is on ``current`` and answers claims
    for another job with an empty grant naming it, as ``services.master`` does."""

    def __init__(self, current: wire.Job) -> None:
        self.current, self.fetches = current, 0

    def claim(self, job_id: int, max_tasks: int) -> wire.Grant:
        tasks = (0,) if job_id == self.current.job_id else ()
        return wire.Grant(run="run", job_id=self.current.job_id, task_ids=tasks, lease_s=60.0)

    def fetch_current_job(self, timeout: float) -> wire.Job:
        self.fetches += 1
        return self.current


def feed_holding(held: wire.Job, master: Master) -> JobFeed:
    feed = JobFeed.__new__(JobFeed)
    feed.bus, feed.job, feed.done = master, held, threading.Event()  # type: ignore[assignment]
    feed._changed, feed._fetching, feed._listeners = threading.Condition(), threading.Lock(), []
    return feed


def fake_on(feed: JobFeed, master: Master) -> FakeWorker:
    fake: Any = FakeWorker.__new__(FakeWorker)
    fake.bus, fake.feed, fake.batch = master, feed, 1
    fake.counts = collections.Counter()
    return fake


def test_a_grant_for_a_newer_job_makes_the_feed_fetch_it_then_the_claim_gets_tasks() -> None:
    old, new = job(job_id=4), job(job_id=5)
    master = Master(new)
    feed = feed_holding(old, master)
    fake = fake_on(feed, master)
    assert fake._claim() == (old, [])  # the stale claim gets nothing, and the feed catches up
    assert feed.job is new and master.fetches == 1
    assert fake._claim() == (new, [0])


def test_a_feed_that_has_moved_on_asks_nothing() -> None:
    old, new = job(job_id=4), job(job_id=5)
    master = Master(new)
    feed = feed_holding(new, master)
    feed.catch_up(old)  # another fake's grant already brought the newer job
    assert master.fetches == 0 and feed.job is new
