"""A following worker's pool of runs: every live run it can serve, one turn at a time.

``nsres worker --follow`` without ``--run`` serves up to ``max_runs`` live runs at once, not
one after the other. Which runs it takes, and which one gets the next turn, is
:mod:`common.protocols.sharing`: runs ranked by a hash of (worker, run), not by their
spec's time, and each run with pending tasks an equal share of the worker's time.

- **A scout thread** looks for runs once a second. A discovery or a "run over?" query may
  wait for its timeout on a run whose master does not answer, so the scout never holds up
  the turns. It checks each new spec as a lone worker does (``services.worker.fit``; a run
  whose master says it is over is skipped) and offers it to the loop.
- **The loop** builds each offered run's state, a :class:`~services.worker.loop.Worker` of
  its own (spec, VBN reference batch, policy and evaluator, the job held, its bus
  declarations), and gives turns (:meth:`Worker.step`: one claim and the episodes granted,
  or one fetch or check) to the run :class:`~common.protocols.sharing.FairShare` names.
  A turn's result depends only on its task, so a run's metrics are those of the run served
  alone. A turn never waits for a run's archive: an episode it did not score waits for the
  run's next turns (``services.worker.loop``), so a run whose archive is gone holds up no
  other run.
- **A run ends** for this worker as it does for a lone follower
  (:mod:`common.protocols.following`): its master says it is over, or goes. Its state is
  dropped at once, declarations and all, and the room goes to the next run on offer. A run
  whose state cannot be built, or whose turn fails, is dropped and not joined again under
  that spec; the other runs go on.
- **Memory** is bounded by ``max_runs`` runs' states (each about a θ, a policy and an
  environment); runs with the same noise table (seed and size), as a sweep's are, share
  one copy, which goes with the last run that uses it.
- **SIGINT/SIGTERM** (:meth:`Pool.stop`): the turn in progress finishes its episode and
  publishes it; every run is then left.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path

import zenoh

from common import wire
from common.algorithm.noise import NoiseTable
from common.bus import UnreadableRuns, WorkerBus, find_runs
from common.config import Config
from common.protocols.following import Itinerary, RunEnd
from common.protocols.sharing import FairShare, ranked
from common.storage.noisefile import noise_table
from services.worker.fit import refusal
from services.worker.loop import Worker, WorkerSettings, log_join, run_over

__all__ = ["LOOK_S", "NoiseTables", "Pool"]

log = logging.getLogger("nsres.worker")

LOOK_S = 1.0
"""Seconds between two looks for runs, and the longest the loop sleeps between turns."""


class NoiseTables:
    """The noise tables of the runs served, one per (seed, size), shared by the runs that
    use it; a table is freed with the last run holding it. With a cache folder they are
    mapped from its files (``common.storage.noisefile``), shared with the machine too."""

    def __init__(self, cache: Path | None = None) -> None:
        self.cache = cache
        self._tables: weakref.WeakValueDictionary[tuple[int, int], NoiseTable] = (
            weakref.WeakValueDictionary()
        )

    def of(self, config: Config) -> NoiseTable:
        """The noise table a run of config uses (built if no run served holds it)."""
        key = (config.strategy.noise_seed, config.strategy.noise_table_size)
        table = self._tables.get(key)
        if table is None:
            table = self._tables[key] = noise_table(*key, self.cache)
        return table


class Pool:
    """The runs one following worker serves at once; :meth:`serve` until a signal."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: WorkerSettings,
        ident: str,
        stopping: threading.Event,
    ) -> None:
        self.session, self.settings, self.ident, self.stopping = session, settings, ident, stopping
        self.share = FairShare()
        self.wake = threading.Event()
        """Set when something came for a run (a job, a status, a leave) or a run is offered."""
        self.workers: dict[str, Worker] = {}
        """The runs served, by run id."""
        self.episodes = 0
        """Episodes played in the runs already left."""
        self.itinerary = Itinerary(follow=True)
        self._unreadable = UnreadableRuns(f"worker {ident}")
        self._reserved: set[str] = set()  # runs the scout is checking or has offered
        self._offers: queue.SimpleQueue[tuple[WorkerBus, wire.Spec]] = queue.SimpleQueue()
        self._noise = NoiseTables(settings.noise_cache)
        self._lock = threading.Lock()  # workers, _reserved and the itinerary, with the scout

    # -- the loop

    def serve(self) -> int:
        """Serve runs until told to stop; the episodes played in all of them."""
        scout = threading.Thread(target=self._scout, name="nsres-worker-scout", daemon=True)
        scout.start()
        try:
            while not self.stopping.is_set():
                self._admit()
                self._retire()
                self._turn()
        finally:
            self._leave()
        return self.episodes

    def stop(self) -> None:
        """Finish the turn in progress, then leave every run (safe in a signal handler: it
        takes none of the pool's locks)."""
        for worker in list(self.workers.values()):
            worker.stop()
        self.wake.set()

    def _turn(self) -> None:
        """One turn of the run due with the least time so far, or a wait until one is due."""
        now = time.monotonic()
        run = self.share.next(now)
        if run is None:
            due = self.share.wait_s(now)
            self.wake.wait(LOOK_S if due is None else min(due, LOOK_S))
            self.wake.clear()  # a poke after the wait is in the share, seen at the next turn
            return
        worker = self.workers[run]
        if worker.watch.end() is not None:
            return  # left at the next _retire
        start = time.monotonic()
        try:
            wait = worker.step()
        except Exception as err:  # one run's failure must not end the other runs
            log.warning("worker %s: leaving run %s: %s: %s", self.ident, run,
                        type(err).__name__, err)  # fmt: skip
            self._drop(run, refuse=True)
            return
        end = time.monotonic()
        self.share.turn(run, end - start, wait, end)

    def _admit(self) -> None:
        """Start serving every run the scout has offered since the last turn."""
        while True:
            try:
                bus, spec = self._offers.get_nowait()
            except queue.Empty:
                return
            if self.stopping.is_set():
                bus.close()
                continue
            self._join(bus, spec)

    def _join(self, bus: WorkerBus, spec: wire.Spec) -> None:
        """Build the run's state and declare this worker on it; the time it took is the
        run's first turn."""
        log_join(spec)
        start = time.monotonic()
        try:
            noise = self._noise.of(Config.from_dict(spec.config))
            poke = self._poker(spec.run)
            worker = Worker(bus, spec, self.settings, self.stopping, self.wake, poke, noise,
                            pooled=True)  # fmt: skip
            worker.listen()
        except Exception as err:  # a spec that promised what cannot be built, or an env's
            log.warning("worker %s: cannot serve run %s: %s: %s", self.ident, spec.run,
                        type(err).__name__, err,  # own code that failed (where: its trace)
                        exc_info=not isinstance(err, ValueError))  # fmt: skip
            bus.close()
            with self._lock:
                self._reserved.discard(spec.run)
                self.itinerary.refuse(spec)
            return
        with self._lock:
            self.workers[spec.run] = worker
            self._reserved.discard(spec.run)
        self.share.add(spec.run, start)
        end = time.monotonic()
        self.share.turn(spec.run, end - start, 0.0, end)

    def _poker(self, run: str) -> Callable[[], None]:
        """What a run's Worker calls when something came for it: its turn is due."""
        return lambda: self.share.poke(run, time.monotonic())

    def _retire(self) -> None:
        """Leave every run that ended for this worker (over, or its master gone)."""
        for run, worker in list(self.workers.items()):
            end = worker.watch.end()
            if end is None or end == RunEnd.STOPPED:
                continue
            self._drop(run)
            with self._lock:
                self.itinerary.ended(worker.spec, end)
                others = len(self.workers)
            after = f"serving {others} other run(s)" if others else "looking for the next run"
            log.info("worker %s: run %s ended (%s) after %d episodes; %s",
                     self.ident, run, end, worker.episodes, after)  # fmt: skip

    def _drop(self, run: str, refuse: bool = False) -> None:
        """Forget a run: its share, its state and its bus declarations (refuse: never join
        it again under this spec)."""
        with self._lock:
            worker = self.workers.pop(run)
            if refuse:
                self.itinerary.refuse(worker.spec)
        self.share.remove(run)
        worker.bus.close()
        self.episodes += worker.episodes

    def _leave(self) -> None:
        """Leave every run served and every run offered (the worker stops)."""
        for run in list(self.workers):
            self._drop(run)
        while True:
            try:
                bus, _ = self._offers.get_nowait()
            except queue.Empty:
                return
            bus.close()

    # -- the scout

    def _scout(self) -> None:
        """Look for runs once a second until the worker stops; offer each new one."""
        said = False
        while not self.stopping.is_set():
            try:
                offered = self._look()
            except Exception as err:  # the session closing as the worker stops, or the bus
                if self.stopping.is_set():
                    return
                log.warning("worker %s: looking for runs failed: %s", self.ident, err)
                offered = False
            with self._lock:
                idle = not self.workers and not self._reserved
            if not idle:
                said = False
            elif not offered and not said:  # once: an idle follower would say it every second
                log.info("no run (any) on the bus yet; waiting")
                said = True
            self.stopping.wait(LOOK_S)

    def _look(self) -> bool:
        """One look: offer each run there is room for that this worker can serve; whether
        one was offered."""
        offers = find_runs(self.session, self.settings.query_timeout_s)
        self._unreadable.note(offers)
        with self._lock:
            candidates = ranked(self.itinerary.candidates(offers.specs), self.ident)
        offered = False
        for spec in candidates:
            if self.stopping.is_set() or not self._reserve(spec.run):
                continue
            bus = self._check(spec)
            if bus is None:
                with self._lock:
                    self._reserved.discard(spec.run)
                continue
            self._offers.put((bus, spec))
            self.wake.set()
            offered = True
        return offered

    def _reserve(self, run: str) -> bool:
        """Hold room for run unless it is served, being checked, or there is no room."""
        with self._lock:
            taken = len(self.workers) + len(self._reserved)
            if run in self.workers or run in self._reserved or taken >= self.settings.max_runs:
                return False
            self._reserved.add(run)
            return True

    def _check(self, spec: wire.Spec) -> WorkerBus | None:
        """The bus of a run this worker may join, or None (refused, or over)."""
        why = refusal(spec, self.settings.max_noise_table, self.settings.allow_entry_points)
        if why is not None:
            with self._lock:
                first = self.itinerary.refuse(spec)
            if first:
                log.warning("worker %s: not serving run %s: %s", self.ident, spec.run, why)
            return None
        bus = WorkerBus(self.session, spec.run, self.ident)
        if not run_over(bus):
            return bus
        log.debug("run %s is over: not joining it", spec.run)
        bus.close()
        return None
