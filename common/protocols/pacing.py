"""How soon a worker claims again after a claim that brought it nothing.

A claim sent right after a result can reach the master before the result does (the master
serves its result subscriber and its claim queryable apart). It then finds the worker
still holding its batch and grants nothing, so the first retries come soon (RECLAIM_S), and
only then the idle poll: a worker whose job has nothing left pending costs the master
len(RECLAIM_S) extra claims, not a lost half second per task.
"""

from __future__ import annotations

__all__ = ["DEFAULT_BATCH", "RECLAIM_S", "idle_wait"]

DEFAULT_BATCH = 8
"""Most tasks a worker claims at once unless told otherwise (``nsres worker --batch``). The
master grants fewer as the job's untouched tasks run out (``common.protocols.taskboard``,
guided grants), so a claim brings several tasks early in a job and one at its end; which
worker plays a task never changes its result."""

RECLAIM_S = (0.02, 0.1)
"""Waits before the first claims after an empty grant that followed a played task."""


def idle_wait(empty_grants: int, idle_poll_s: float) -> float:
    """Seconds to wait after the ``empty_grants``-th empty grant since the last task played."""
    if empty_grants < len(RECLAIM_S):
        return min(RECLAIM_S[empty_grants], idle_poll_s)
    return idle_poll_s
