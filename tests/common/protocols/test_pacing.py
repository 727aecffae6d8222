"""The worker's claim pacing, without processes."""

from __future__ import annotations

import pytest

from common.protocols.pacing import IDLE_BACKOFF, RECLAIM_S, idle_wait


def test_the_first_claims_after_an_empty_grant_come_soon_then_the_idle_poll_doubling() -> None:
    waits = [idle_wait(n, 0.5) for n in range(8)]
    assert waits[: len(RECLAIM_S)] == list(RECLAIM_S)
    assert waits[len(RECLAIM_S) :] == [0.5, 1.0, 2.0, 2.0, 2.0, 2.0]
    assert max(waits) == IDLE_BACKOFF * 0.5
    assert sum(waits[: len(RECLAIM_S)]) < 0.5  # the quick retries cost less than one poll


@pytest.mark.parametrize("poll", [0.01, 0.05])
def test_a_short_idle_poll_stays_short(poll: float) -> None:
    """The quick retries never exceed the poll, and the backoff never IDLE_BACKOFF polls."""
    assert all(idle_wait(n, poll) <= poll for n in range(len(RECLAIM_S) + 1))
    assert all(idle_wait(n, poll) <= IDLE_BACKOFF * poll for n in range(50))
