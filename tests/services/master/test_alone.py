"""A master refuses to serve a run another master on the bus serves (two masters of one
run id, e.g. the same sweep started on two hosts): they would answer each other's workers
and take each other's results. A master that leaves within the wait (one just killed,
then resumed) is no obstacle. Masters in this process (no processes)."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from common.bus import MasterBus
from services.master import alone, main
from services.master.settings import MasterSettings, RunFailure
from tests.support.masters import JobMaster, cartpole
from tests.support.waiting import wait_for


def test_a_second_master_of_a_live_run_refuses_to_start_and_writes_nothing(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = JobMaster(sessions[0], cartpole("twice", 0), tasks=3)
    monkeypatch.setattr(alone, "SECOND_MASTER_WAIT_S", 0.5)
    config = cartpole("twice", 1).replace(**{"run.out_dir": str(tmp_path)})
    bus = MasterBus(sessions[1], "twice")
    wait_for(lambda: bus.other_masters(1.0), 10, "the first master's token")
    raised: list[BaseException] = []

    def second() -> None:
        try:
            main.run_master(bus, MasterSettings(config, progress=False))
        except BaseException as err:  # the test looks at what it was
            raised.append(err)

    thread = threading.Thread(target=second, daemon=True)
    thread.start()
    thread.join(15.0)
    assert raised and isinstance(raised[0], RunFailure), raised  # not a second run
    assert "another master" in str(raised[0]) and first.bus.ident in str(raised[0])
    assert not (tmp_path / "twice").exists()
    bus.close()
    first.close()


def test_a_master_that_goes_within_the_wait_is_no_obstacle(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    first = JobMaster(sessions[0], cartpole("again", 0), tasks=3)
    bus = MasterBus(sessions[1], "again")
    wait_for(lambda: bus.other_masters(1.0), 10, "the first master's token")
    timer = threading.Timer(1.0, first.close)  # killed, and its token goes
    start = time.monotonic()
    timer.start()
    alone.check_alone(bus, 10.0)
    assert time.monotonic() - start < 8.0
    assert bus.other_masters(1.0) == set()
    bus.close()
