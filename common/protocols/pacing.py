"""How soon a worker claims again after a claim that brought it nothing.

A claim sent right after a result can reach the master before the result does (the master
serves its result subscriber and its claim queryable apart). It then finds the worker
still holding its batch and grants nothing, so the first retries come soon (RECLAIM_S), and
only then the idle poll: a worker whose job has nothing left pending costs the master
len(RECLAIM_S) extra claims, not a lost half second per task.

The idle poll then doubles after each empty grant, up to IDLE_BACKOFF times the poll. An
idle worker is woken by the next job's publication (and a status), not by its poll: the
poll only finds tasks that came back within a job (a lease run out, a worker gone, a
backup copy), which any of the idle workers may take. At 256 workers idling through the ES
update and an evaluation job, a fixed 0.5 s poll was ~500 empty claims a second, more than
a third of the master's work in the load rig.
"""

from __future__ import annotations

__all__ = ["DEFAULT_BATCH", "IDLE_BACKOFF", "RECLAIM_S", "idle_wait"]

DEFAULT_BATCH = 8
"""Most tasks a worker claims at once unless told otherwise (``nsres worker --batch``). The
master grants fewer as the job's untouched tasks run out (``common.protocols.taskboard``,
guided grants), so a claim brings several tasks early in a job and one at its end; which
worker plays a task never changes its result."""

RECLAIM_S = (0.02, 0.1)
"""Waits before the first claims after an empty grant that followed a played task."""


IDLE_BACKOFF = 4
"""The longest idle wait, in idle polls."""


def idle_wait(empty_grants: int, idle_poll_s: float) -> float:
    """Seconds to wait after the ``empty_grants``-th empty grant since the last task played:
    RECLAIM_S first, then the idle poll, doubled after each empty grant up to IDLE_BACKOFF
    polls."""
    if empty_grants < len(RECLAIM_S):
        return min(RECLAIM_S[empty_grants], idle_poll_s)
    doublings = min(empty_grants - len(RECLAIM_S), IDLE_BACKOFF.bit_length() - 1)
    return idle_poll_s * min(2**doublings, IDLE_BACKOFF)
