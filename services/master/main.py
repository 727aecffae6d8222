"""Master: Algorithm 1 over the bus (parent selection, dispatch, collection, update, archive).

The algorithm itself is ``common.algorithm.loop``; this module only supplies a backend that
publishes jobs, leases tasks to the workers that claim them
(``common.protocols.taskboard``), collects results, queries the archive service, and writes
metrics and a checkpoint every generation.

Who is believed.  Tasks go only to workers that hold a liveliness token and have not been
caught lying; a result counts only from the worker that holds the task's lease, on its own
result key, and only if it fits the run (its BC's dtype and shape, its length within the
timestep limit); anything else is dropped and counted before its payload is kept.  With
``run.verify_fraction`` f > 0 a random f of each job's tasks is checked by a second worker
and, on a mismatch, by the master's own replay (``common.protocols.arbiter`` decides,
``services.master.verification`` replays); ``verify_mismatches`` counts the liars caught.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from common import wire
from common.algorithm.loop import Outcome, initialise, run_generation
from common.algorithm.strategy import State
from common.algorithm.tasks import Phase, Task
from common.bus import MasterBus, limit_rx, open_session
from common.episodes.rollout import Evaluator, env_from_config
from common.episodes.setup import initial_thetas
from common.protocols.arbiter import Arbiter
from common.protocols.taskboard import TaskBoard
from common.storage.noisefile import noise_table
from common.storage.runfiles import RunFiles
from common.storage.runlock import held_lock, run_lock
from services.master.alone import check_alone
from services.master.archive_client import ArchiveClient
from services.master.reporter import (
    Drops,
    GenerationTimings,
    Increments,
    Progress,
    Stopwatch,
    best_so_far,
    summary,
)
from services.master.runfolder import check_run_folder, resumed_state, save_checkpoints, saving
from services.master.settings import BACKUP_FACTOR, MasterSettings
from services.master.spec import bc_form, make_spec, misfit, result_bytes
from services.master.tensorboard import open_writer, require_tensorboard, write_scalars
from services.master.verification import Verification, same_result
from services.master.workers import WorkerWatch
from services.signals import Shutdown

__all__ = [
    "BusBackend",
    "GenerationTimings",
    "MasterSettings",
    "check_run_folder",
    "main",
    "make_spec",
    "require_tensorboard",
    "run_master",
    "same_result",
]

log = logging.getLogger("nsres.master")


class BusBackend:
    """``common.algorithm.Backend`` over Zenoh: workers play, the archive service scores."""

    def __init__(
        self,
        bus: MasterBus,
        settings: MasterSettings,
        job_id: int,
        form: wire.BcForm | None = None,
        replay: Callable[[], Evaluator] | None = None,
    ) -> None:
        self.bus, self.settings, self.config = bus, settings, settings.config
        self.job_id = job_id
        self.form = form
        """The run's BC form; results whose BC does not fit are dropped (None: not checked)."""
        self.board: TaskBoard[wire.Result] | None = None
        self.job: wire.Job | None = None
        self.finished = False
        self.drops = Drops()
        self.reassigned = 0
        run = self.config.run
        self.arbiter: Arbiter[wire.Result] = Arbiter(
            same_result, run.verify_fraction, trusted=run.verify_trusted
        )
        """Who may take tasks, which tasks are checked, and who was caught lying."""
        self.watch = WorkerWatch(bus.run, self.arbiter, settings.no_eligible_s,
                                 run.verify_fraction > 0)  # fmt: skip
        self.best_return = -np.inf
        """The best episode return of the run's finished jobs (since this master started,
        and at least the checkpoint's best evaluation return when it resumed)."""
        self.clock = Stopwatch()
        self.archive = ArchiveClient(bus, self.config.novelty, settings.retry_s, self.clock)
        self.verification = Verification(
            self.arbiter, bus, self.archive, self.drops, replay, settings.backup_after_s
        )
        self._durations: collections.deque[float] = collections.deque(maxlen=1000)

    def counters(self) -> dict[str, int]:
        """The run's counters so far, named as their metrics columns."""
        return {
            "dropped_results": self.drops.total,
            "reassigned_tasks": self.reassigned,
            "verify_mismatches": self.arbiter.mismatches,
        }

    # --- handlers called from zenoh threads -------------------------------------------
    def on_claim(self, claim: wire.Claim) -> wire.Grant:
        """Lease tasks of the current job to a live, trusted worker (up to its batch)."""
        board = self.board
        if board is not None and claim.job_id != board.job_id:
            # The worker holds another job (stale, or forged): the grant names the current one.
            return self._grant(board.job_id, [])
        alive = self.arbiter.eligible()
        if board is None or claim.worker not in alive:
            log.debug("no tasks for %s: no liveliness token, or distrusted", claim.worker)
            return self._grant(claim.job_id, [])
        tasks = board.claim(claim.worker, claim.job_id, claim.max_tasks, alive)
        return self._grant(claim.job_id, tasks)

    def _grant(self, job_id: int, tasks: list[int]) -> wire.Grant:
        return wire.Grant(
            run=self.bus.run, job_id=job_id, task_ids=tuple(tasks), lease_s=self.settings.lease_s
        )

    def on_result(self, result: wire.Result) -> None:
        """Keep the first result of each task from the worker holding it; count the rest."""
        board, job = self.board, self.job
        if board is None or job is None:
            self._drop(result, "no-job")
            return
        if result.job_id == job.job_id:
            problem = misfit(result, job, self.form)
            if problem is not None:
                board.dropped["invalid"] += 1
                self._drop(result, f"invalid: {problem}")
                if result.job_id == board.job_id and board.revoke(result.task_id, result.worker):
                    log.info("task %d goes to another worker", result.task_id)
                return
        verdict = board.submit(result.job_id, result.task_id, result.worker, result)
        if verdict != "accepted":
            self._drop(result, verdict)

    def on_forged(self, result: wire.Result, key: str) -> None:
        """A result published under another worker's key: dropped and counted."""
        self._drop(result, f"sent on {key}")

    def _drop(self, result: wire.Result, reason: str) -> None:
        """Count a dropped result; log the first few of each reason per job."""
        self.drops.drop(result.job_id, result.task_id, result.worker, reason)

    def on_worker(self, worker: str, alive: bool) -> None:
        """Track workers; hand a departed worker's tasks back to the pool."""
        (self.arbiter.joined if alive else self.arbiter.left)(worker)
        if not alive and self.board is not None:
            count = self.board.release_worker(worker)
            if count:
                log.info("worker %s left holding %d tasks; they go to others", worker, count)

    def current_job(self) -> wire.Job | wire.Error | None:
        """The job workers should be working on (for late joiners); an Error once over."""
        if self.finished:
            return wire.Error(run=self.bus.run, reason=f"{wire.RUN_OVER}: no more jobs")
        return self.job

    # --- common.algorithm.Backend -----------------------------------------------------
    def evaluate(
        self,
        phase: Phase,
        generation: int,
        parent: int,
        theta: np.ndarray,
        tasks: list[Task],
        archive_version: int,
    ) -> list[Outcome]:
        """Publish a job and block until every task has its (verified) result."""
        self.clock.job_starts(phase)
        self.job_id += 1
        board = self.arbiter.board(
            self.job_id, len(tasks), self.settings.lease_s, self._backup_after()
        )
        job = self.job = wire.Job(
            run=self.bus.run,
            job_id=self.job_id,
            generation=generation,
            phase=phase,
            parent=parent,
            theta=np.asarray(theta, np.float32),
            archive_version=archive_version,
            tasks=tuple(tasks),
            sigma=self.config.strategy.sigma,
            timestep_limit=self.config.env.timestep_limit,
        )
        self.board = board
        self.drops.new_job()
        self.bus.publish_job(job)
        with self.clock.timing("waiting"):
            self._wait(board, job)
        return self._collect(board, phase)

    def _collect(self, board: TaskBoard[wire.Result], phase: Phase) -> list[Outcome]:
        """The finished job's outcomes in task order; its counts join the run's."""
        self.reassigned += board.reassigned
        if phase == Phase.TRAIN:
            self.clock.add("train_pending", board.pending_s())
        self._durations.extend(board.durations)
        results = board.ordered_results()
        self.best_return = max([self.best_return, *(r.episode_return for r in results)])
        outcomes = [self._outcome(r, phase) for r in results]
        self.clock.job_ends(phase)
        return outcomes

    def _backup_after(self) -> float:
        """Seconds before a held task may be copied: the floor, or 4 × the median task time."""
        typical = sorted(self._durations)[len(self._durations) // 2] if self._durations else 0.0
        return max(self.settings.backup_after_s, BACKUP_FACTOR * typical)

    def _wait(self, board: TaskBoard[wire.Result], job: wire.Job) -> None:
        """Wait for the job, showing progress (episodes, steps/s, workers, ETA) and status."""
        phase, generation = job.phase, job.generation
        bar = Progress(board.num_tasks, f"gen {generation} {phase}", self.settings.progress)
        self.watch.job_starts()
        while not board.wait(0.5):
            self.verification.settle(board, job)
            if not bar.due():
                continue  # wait() may return early (a conflict...); refresh twice a second
            workers = len(self.arbiter.alive())
            steps = sum(r.length for r in board.accepted())
            bar.show(board.progress()[0], steps, workers)
            self._status(generation, phase, job.archive_version, board)
            self.watch.tick()
        self._status(generation, phase, job.archive_version, board)  # one a job, at least
        bar.close()

    # --- status -------------------------------------------------------------------------
    def _status(
        self, generation: int, phase: Phase, archive_size: int,
        board: TaskBoard[wire.Result] | None = None,
    ) -> None:  # fmt: skip
        """Publish a Status for ``nsres status`` and the spy: the job's (done, total) tasks
        and returns so far (none once the run is done), and the run's best."""
        returns = [] if board is None else [float(r.episode_return) for r in board.accepted()]
        done, total = (0, 0) if board is None else (board.progress()[0], board.num_tasks)
        self.bus.publish_status(
            wire.Status(
                run=self.bus.run, generation=generation, phase=phase, done=done, total=total,
                workers=len(self.arbiter.alive()), eligible=len(self.arbiter.eligible()),
                archive_size=archive_size, last_returns=tuple(returns[-wire.MAX_LAST_RETURNS :]),
                best_return=best_so_far(self.best_return, returns),
            )
        )  # fmt: skip

    def finish(self, state: State) -> None:
        """Tell workers and watchers that the run is over."""
        self.finished = True  # job/current now says so: workers believe a done status
        self.board, self.job = None, None
        self._status(state.generation, Phase.DONE, state.archive_size)

    # --- the archive --------------------------------------------------------------------
    def _outcome(self, result: wire.Result, phase: Phase) -> Outcome:
        """The algorithm's view of a result; only evaluation BCs are decoded."""
        bc = wire.unpack_bc(result.bc) if phase != Phase.TRAIN and result.bc is not None else None
        return Outcome(result.episode_return, result.length, bc, result.knn, result.lid)

    def novelty(
        self, bcs: list[np.ndarray], version: int, exclude: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(KNN, LID) of bcs from the archive service."""
        return self.archive.novelty(bcs, version, exclude)

    def add_to_archive(self, index: int, bc: np.ndarray, generation: int, parent: int) -> None:
        """Promote a BC; returns once every live archive replica has written it durably."""
        self.archive.add(index, bc, generation, parent)


def _serve(bus: MasterBus, backend: BusBackend, spec: wire.Spec, form: wire.BcForm) -> None:
    """Answer spec, job and claim queries, take results, watch workers, declare the master."""
    bus.serve_spec(lambda: spec)
    bus.put_spec(spec)
    bus.serve_current_job(backend.current_job)
    bus.serve_claims(backend.on_claim)
    bus.on_result(backend.on_result, result_bytes(form), backend.on_forged)
    bus.watch_workers(lambda w: backend.on_worker(w, True), lambda w: backend.on_worker(w, False))
    bus.declare_alive()


def _start_state(
    settings: MasterSettings,
    files: RunFiles,
    backend: BusBackend,
    thetas: Callable[[], list[np.ndarray]],
) -> State:
    """The checkpoint's state when resuming from one, else a fresh initialised state."""
    resumed = resumed_state(settings.config, files, settings.resume)
    backend.archive.begin(None if resumed is None else resumed.chain)
    if resumed is None:
        return initialise(settings.config, backend, thetas())
    state, backend.job_id, _ = resumed
    return state


def run_master(bus: MasterBus, settings: MasterSettings) -> State:
    """Serve the spec, then run every generation of Algorithm 1; returns the final state."""
    config = settings.config
    check_alone(bus)  # before anything is written to the run folder
    env = env_from_config(config)
    spec, policy = make_spec(config, env)  # a config no run can have fails before the folder
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    if (changed := files.create(config, settings.resume)) is not None:
        log.warning("run %s: %s; its generations from here on come from other code "
                    "(config.toml records it under [provenance] resumed_with)",
                    config.run.run_id, changed)  # fmt: skip
    form = bc_form(config, env)
    noise = noise_table(config.strategy.noise_seed, config.strategy.noise_table_size,
                        settings.noise_cache)  # fmt: skip
    ref = None if spec.ref_batch is None else wire.unpack_array(spec.ref_batch)
    backend = BusBackend(bus, settings, -1, form, lambda: Evaluator(config, ref, noise))
    _serve(bus, backend, spec, form)
    state = _start_state(settings, files, backend, lambda: initial_thetas(config, policy))
    backend.best_return = max(backend.best_return, state.best_return)
    writer = open_writer(settings.tensorboard, files, state.generation)
    increments = Increments()  # from the start: the first row includes init
    while state.generation < config.run.generations:
        mark = backend.clock.mark()
        state, metrics = run_generation(config, state, backend, noise)
        metrics |= increments.since_last(backend.counters())
        with saving(files, config, int(metrics["generation"])):
            files.append_metrics(metrics)
            head = backend.archive.head
            checkpoint_s = save_checkpoints(files, state, metrics, backend.job_id, config, head)
        log.info("%s", summary(metrics))
        write_scalars(writer, metrics)
        if settings.on_generation is not None:
            generation = int(metrics["generation"])
            settings.on_generation(backend.clock.timings(mark, generation, checkpoint_s))
    if writer is not None:
        writer.close()
    backend.finish(state)
    return state


def main(conf: zenoh.Config, settings: MasterSettings) -> State:
    """Open a session and run the master until the last generation, holding the run
    folder's lock (``common.storage.runlock``: the one ``nsres run`` hands on, if any)."""
    config = settings.config
    root = Path(config.run.out_dir) / config.run.run_id
    with run_lock(root, config.run.run_id, held_lock(root)):
        check_run_folder(config, settings.resume)
        return _serve_run(conf, settings)


def _serve_run(conf: zenoh.Config, settings: MasterSettings) -> State:
    """Open a session and run the master until the last generation."""
    config = settings.config
    # The master receives results, claims and archive replies only: zenoh drops anything
    # bigger before reassembling it, so a forged huge payload never takes its memory.
    limit = limit_rx(conf, max(2**20, 4 * result_bytes(bc_form(config, env_from_config(config)))))
    log.debug("messages above %d bytes are dropped on arrival", limit)

    def interrupt() -> None:
        raise KeyboardInterrupt  # unwinds the generation loop; the session closes below

    shutdown = Shutdown("master", interrupt).install()
    with open_session(conf, "master") as session:
        shutdown.opened()
        bus = MasterBus(session, settings.config.run.run_id)
        try:
            return run_master(bus, settings)
        finally:
            # Close the session before undeclaring, as the archive does (see there: with
            # eclipse-zenoh 1.10.2 an undeclared queryable whose session then closed could
            # keep the router routing queries to it), so that a sweep's next discovery
            # (nsres/*/spec) cannot wait on this master's queryables.
            session.close()
            bus.close()
