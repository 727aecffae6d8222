"""A master serves its run alone: it refuses to start while another master on the bus serves
the same run id (the same sweep started on two hosts, a hand-started master beside a
sweep). Two masters of one run would answer each other's workers' claims and take each
other's results, and both runs' metrics would be wrong.

A master killed a moment ago (a restart with ``--resume``) is no obstacle: its liveliness
token goes within the zenoh lease, and a starting master waits that long for it to go.
"""

from __future__ import annotations

import logging
import time

from common.bus import MasterBus
from services.master.settings import RunFailure

__all__ = ["SECOND_MASTER_WAIT_S", "check_alone"]

log = logging.getLogger("nsres.master")

SECOND_MASTER_WAIT_S = 12.0
"""How long a starting master waits for another master of its run to leave the bus before
it refuses to start: one killed a moment ago goes within the zenoh lease (10 s)."""

TOKEN_QUERY_S = 2.0
"""Timeout of one look at the run's master tokens."""


def check_alone(bus: MasterBus, wait_s: float | None = None) -> None:
    """Refuse (RunFailure) to serve a run another master on the bus serves, once it has not
    gone within wait_s (default SECOND_MASTER_WAIT_S)."""
    wait_s = SECOND_MASTER_WAIT_S if wait_s is None else wait_s
    deadline = time.monotonic() + wait_s
    others = bus.other_masters(TOKEN_QUERY_S)
    if others:
        log.warning("run %s: another master (%s) serves it on the bus; waiting up to %.0f s"
                    " for it to go", bus.run, ", ".join(sorted(others)), wait_s)  # fmt: skip
    while others and time.monotonic() < deadline:
        time.sleep(min(1.0, max(deadline - time.monotonic(), 0.0)))
        others = bus.other_masters(TOKEN_QUERY_S)
    if others:
        raise RunFailure(
            f"run {bus.run}: another master ({', '.join(sorted(others))}) serves this run on"
            " the bus, and two masters of one run would take each other's workers and"
            " results; stop that one first, or choose another --run-id"
        )
