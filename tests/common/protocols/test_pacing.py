"""The worker's claim pacing, without processes."""

from __future__ import annotations

import pytest

from common.protocols.pacing import RECLAIM_S, idle_wait


def test_the_first_claims_after_an_empty_grant_come_soon_then_the_idle_poll() -> None:
    waits = [idle_wait(n, 0.5) for n in range(6)]
    assert waits[: len(RECLAIM_S)] == list(RECLAIM_S)
    assert all(w == 0.5 for w in waits[len(RECLAIM_S) :])
    assert sum(waits[: len(RECLAIM_S)]) < 0.5  # the quick retries cost less than one poll


@pytest.mark.parametrize("poll", [0.01, 0.05])
def test_a_short_idle_poll_is_never_lengthened(poll: float) -> None:
    assert all(idle_wait(n, poll) <= poll for n in range(5))
