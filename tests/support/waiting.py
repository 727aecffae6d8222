"""Waiting on events, never on sleeps: poll a predicate with a bounded timeout."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_for(predicate: Callable[[], T], timeout: float, what: str | Callable[[], str]) -> T:
    """Poll ``predicate`` until it returns something truthy; fail naming what was awaited
    (``what`` may be a callable, so that the message shows the state at the deadline)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            detail = what() if callable(what) else what
            raise AssertionError(f"timed out after {timeout:g} s waiting for {detail}")
        time.sleep(0.05)
