"""A wildcard key is refused at the key parser: a Result put on ``nsres/*/result/w1`` (which
an ACL rule written with a wildcard lets through) reaches the master's subscriber, which
counts it as rejected, with one warning and no traceback."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from common import bus, wire


def result(run: str, worker: str) -> wire.Result:
    """A valid Result of worker."""
    return wire.Result(run=run, worker=worker, job_id=0, generation=0, task_id=0,
                       episode_return=1.0, length=1, bc=None, knn=0.0, lid=0.0)  # fmt: skip


def test_the_key_parser_refuses_wildcards() -> None:
    for key in ("nsres/*/result/w1", "nsres/r/result/*", "nsres/**", "nsres/$*x/status"):
        with pytest.raises(wire.WireError, match="wildcard expression, not a key"):
            wire.parse_key(key)
    assert wire.parse_key("nsres/r/result/w1").rest == "w1"


def test_a_result_on_a_wildcard_key_is_rejected_without_a_traceback(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    crashes: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: crashes.append(args.exc_value))
    master = bus.MasterBus(sessions[0], run)
    got: list[wire.Result] = []
    master.on_result(got.append)
    forged = result(run, "w1").to_bytes()
    honest = result(run, "w2").to_bytes()
    publisher = sessions[1]
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        publisher.put("nsres/*/result/w1", forged)
        publisher.put(wire.result_key(run, "w2"), honest)
        time.sleep(0.05)
    deadline = time.monotonic() + 5
    while not master.rejected["result"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert got and {r.worker for r in got} == {"w2"}
    assert master.rejected["result"] >= 1 and not crashes, crashes
