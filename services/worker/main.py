"""Worker: learns the experiment from the bus, then claims and plays tasks until the run ends.

Started with nothing but a router address it discovers the run (or takes ``--run``), fetches
the spec (config, θ length, VBN reference batch) and builds a :class:`Worker` for it, which
claims and plays the run's tasks (:mod:`services.worker.loop`) until the run ends for it.

Following (``--follow``). Without ``--run``, a following worker serves every live run it
can at once, up to ``--max-runs``, each with state of its own, sharing its time fairly
between the runs with pending tasks (:mod:`services.worker.pool`,
:mod:`common.protocols.sharing`); with ``--run`` it serves that run each time its master
comes back. When a run ends for it (its master says so, or goes) it drops everything it
held for that run (spec, reference batch, policy, its bus declarations); when a run ends
is :mod:`common.protocols.following`. It leaves only on SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import zenoh

from common import wire
from common.bus import UnreadableRuns, WorkerBus, find_runs, open_session
from common.protocols.following import Itinerary, RunEnd
from services.signals import Shutdown
from services.worker.fit import refusal
from services.worker.loop import Worker, WorkerSettings, log_join, run_over
from services.worker.pool import Pool
from services.worker.process import one_core, worker_id

# cli.py takes the settings here
__all__ = ["WorkerSettings", "join_run", "main", "one_at_a_time", "serve_run"]

log = logging.getLogger("nsres.worker")


def join_run(
    session: zenoh.Session,
    settings: WorkerSettings,
    worker_id: str,
    stopping: threading.Event,
    itinerary: Itinerary,
) -> tuple[WorkerBus, wire.Spec] | None:
    """Wait until a master offers a run that is not over (settings.run, or the newest one
    the itinerary tries); its bus, on which nothing is declared yet but a querier, and its
    spec."""
    said, unreadable = False, UnreadableRuns(f"worker {worker_id}")
    while not stopping.is_set():
        offers = find_runs(session, settings.query_timeout_s, settings.run or None)
        unreadable.note(offers)
        for spec in itinerary.candidates(offers.specs):
            why = refusal(spec, settings.max_noise_table, settings.allow_entry_points)
            if why is not None:
                if itinerary.refuse(spec):
                    log.warning("worker %s: not serving run %s: %s", worker_id, spec.run, why)
                continue
            bus = WorkerBus(session, spec.run, worker_id)
            if not run_over(bus):
                return bus, spec
            log.debug("run %s is over: not joining it", spec.run)
            bus.close()
        if not said:  # once: an idle follower would say it every second
            log.info("no run %s on the bus yet; waiting", settings.run or "(any)")
            said = True
        stopping.wait(1.0)
    return None


def serve_run(
    bus: WorkerBus,
    spec: wire.Spec,
    settings: WorkerSettings,
    stopping: threading.Event,
    current: Callable[[Worker | None], None],
) -> tuple[RunEnd, int]:
    """Serve one run with state built for it alone; (why it ended, episodes played).

    ``current`` is told the Worker while it runs (so a signal can wake it), then None.
    """
    log_join(spec)
    try:
        worker = Worker(bus, spec, settings, stopping)
        current(worker)
        worker.listen()
        return worker.run(), worker.episodes
    finally:
        current(None)
        bus.close()


def one_at_a_time(
    session: zenoh.Session,
    settings: WorkerSettings,
    ident: str,
    stopping: threading.Event,
    current: Callable[[Worker | None], None],
) -> tuple[int, int]:
    """Serve one run, or (following a pinned run) that run each time it comes back; the exit
    code and the episodes played."""
    episodes, itinerary = 0, Itinerary(settings.follow)
    while (joined := join_run(session, settings, ident, stopping, itinerary)) is not None:
        try:
            end, played = serve_run(*joined, settings, stopping, current)
        except (ValueError, MemoryError) as err:  # the spec promised what cannot be built
            log.warning("worker %s: cannot serve run %s: %s", ident, joined[1].run, err)
            itinerary.refuse(joined[1])
            if not settings.follow:
                return 1, episodes
            continue
        episodes += played
        if not itinerary.ended(joined[1], end):
            break
        log.info("worker %s: run %s ended (%s) after %d episodes; looking for the next run",
                 ident, joined[1].run, end, played)  # fmt: skip
    return 0, episodes


def main(conf: zenoh.Config, settings: WorkerSettings) -> int:
    """Open a session and work: one run, or (following) every live run until a signal."""
    one_core()
    serving: list[Worker | Pool] = []

    def on_stop() -> None:
        for served in list(serving):
            served.stop()  # finish the current task; the rest go back to the master

    def current(worker: Worker | Pool | None) -> None:
        serving[:] = [] if worker is None else [worker]

    shutdown = Shutdown("worker", on_stop).install()
    ident = worker_id(settings.worker_id, conf)
    with open_session(conf, f"worker {ident}") as session:
        shutdown.opened()
        if settings.follow and not settings.run:
            pool = Pool(session, settings, ident, shutdown.event)
            current(pool)
            code, episodes = 0, pool.serve()
        else:
            code, episodes = one_at_a_time(session, settings, ident, shutdown.event, current)
        if code:
            return code
    log.info("worker %s leaves after %d episodes", ident, episodes)
    return 0
