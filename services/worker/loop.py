"""One worker's loop in one run: take the job, claim its tasks, play them, publish results.

The job comes pushed, or fetched when joining late (which job a worker holds is
:mod:`common.protocols.jobs`). The worker claims up to ``batch`` tasks (paced by
:mod:`common.protocols.pacing`), plays them, asks the archive for the novelty of train-phase
BCs against the job's archive snapshot, and publishes each result. A result depends only on
its task. When its run is over for it is :mod:`common.protocols.following`.

Bad input. A Job, Grant or Status it cannot act on (a θ or timestep limit that does not
fit the spec, task ids not in the job, a ``done`` status while the master still serves a
job) is logged once per kind, counted in ``Worker.bad_input`` and otherwise ignored. A task
it could not finish honestly (it was told to stop while the archive did not answer, or its
run ended) is not published: its lease hands it to another worker; once its run has ended
it plays no more of the tasks it was granted. Told to stop during an episode, it finishes
the episode, asks the archive once more and publishes the result if the archive answers.

The archive's waits. A lone worker retries a novelty query, backing off, until the archive
answers. A worker in a pool (``services.worker.pool``) does not spend those waits in its
run's turn, which would hold up every other run it serves while one run's archive is gone:
the episode played waits, with the tasks of its grant not played yet, and each of the run's
next turns asks the archive once more (backing off as alone) until it answers.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import wire
from common.algorithm.noise import NoiseTable
from common.algorithm.tasks import Phase, Task
from common.bus import WorkerBus, says_done
from common.config import Config
from common.episodes.rollout import EpisodeResult, Evaluator
from common.protocols.following import MASTER_GRACE_S, RunEnd, RunWatch
from common.protocols.jobs import HeldJob
from common.protocols.pacing import DEFAULT_BATCH, idle_wait
from common.storage.noisefile import noise_table
from services.worker.process import rss_mb

log = logging.getLogger("nsres.worker")


@dataclass(frozen=True)
class WorkerSettings:
    """How this worker runs."""

    run: str = ""
    """Run id to serve; empty means the newest run on the bus that is not over."""
    worker_id: str = ""
    """Id on the bus; empty means host-pid-random."""
    batch: int = DEFAULT_BATCH
    """Most tasks claimed at once (the master's guided grants give fewer at a job's end)."""
    idle_poll_s: float = 0.5
    """Seconds between claims while the current job has nothing pending."""
    query_timeout_s: float = 10.0
    """Timeout of one archive or master query (retried)."""
    follow: bool = False
    """Serve run after run: when one ends, or its master goes, join the next (see main)."""
    master_grace_s: float = MASTER_GRACE_S
    """Not following: how long the run's master may be away (its token gone, or claims
    unanswered) before the worker asks whether the run is over, and leaves it if so."""
    max_noise_table: int = 2**28
    """Largest noise table (floats) this worker builds for a run (1 GiB); a bigger one is
    refused (``services.worker.fit``)."""
    allow_entry_points: bool = False
    """Serve runs whose env.id names a module to import (``module:Env``)."""
    max_runs: int = 4
    """Most runs a following worker without ``run`` serves at once (``services.worker.pool``):
    each holds its spec, θ and evaluator; the noise tables are shared."""
    noise_cache: Path | None = None
    """Folder of the noise tables this machine's processes share (``common.storage.noisefile``);
    None draws each table in this process's memory."""


JOB_WAIT_S = 1.0
"""How long a worker whose claim named a newer job waits for its publication before it
fetches the job from the master."""

FINISHED_CHECK_S = 2.0
"""Seconds a discovered run's master has to say whether the run is over before joining."""


def run_over(bus: WorkerBus) -> bool:
    """Whether the run of bus is over (its master says so, or none serves it any more)."""
    return bus.master_says_done(FINISHED_CHECK_S) is True


def log_join(spec: wire.Spec) -> None:
    """The line a worker logs as it joins a run (with its resident memory)."""
    env = spec.config.get("env", {}).get("id")
    log.info("joining run %s (%s, %d params; rss %.0f MB)", spec.run, env, spec.num_params,
             rss_mb())  # fmt: skip


class Worker:
    """One worker's loop in one run; stop() makes it finish the current task and leave.

    :meth:`run` serves the run alone, turn after turn; a pool of runs calls :meth:`step`
    for one turn at a time instead (``services.worker.pool``), with its own ``wake`` event
    and an ``on_wake`` hook told when something came for this run.
    """

    def __init__(
        self,
        bus: WorkerBus,
        spec: wire.Spec,
        settings: WorkerSettings,
        stopping: threading.Event | None = None,
        wake: threading.Event | None = None,
        on_wake: Callable[[], None] | None = None,
        noise: NoiseTable | None = None,
        pooled: bool = False,
    ) -> None:
        self.bus, self.spec, self.settings = bus, spec, settings
        self.pooled = pooled
        """Served by a pool: a wait for the archive goes to the other runs (see the module)."""
        self.config = Config.from_dict(spec.config)
        ref = None if spec.ref_batch is None else wire.unpack_array(spec.ref_batch)
        strategy = self.config.strategy
        if noise is None:
            noise = noise_table(strategy.noise_seed, strategy.noise_table_size,
                                settings.noise_cache)  # fmt: skip
        self.evaluator = Evaluator(self.config, ref, noise)
        if self.evaluator.policy.num_params != spec.num_params:
            raise ValueError(
                f"spec says θ has {spec.num_params} params, the policy has "
                f"{self.evaluator.policy.num_params}: version mismatch?"
            )
        self.held: HeldJob[wire.Job] = HeldJob(spec.num_params, self.config.env.timestep_limit)
        """The job this worker plays."""
        self.stopping = stopping or threading.Event()
        self.watch = RunWatch(settings.follow, self.stopping.is_set,
                              grace_s=settings.master_grace_s)  # fmt: skip
        """Whether the run goes on for this worker."""
        self.wake = wake or threading.Event()
        self.on_wake = on_wake
        self.episodes = 0
        self.empty_grants = 0
        """Claims in a row that brought nothing since the last task played (for pacing)."""
        self._fetch_next = True
        """The next turn fetches the master's job (on joining, and after a claim without a
        job held)."""
        self._waiting: zenoh.CancellationToken | None = None
        """The claim, novelty or done-check query in flight, which _interrupt() ends."""
        self.bad_input: Counter[str] = Counter()
        """Jobs, grants, statuses and tasks this worker could not act on, by kind."""
        self._unscored: tuple[wire.Job, list[Task], EpisodeResult] | None = None
        """In a pool: an episode whose novelty the archive has not given yet, its job, and
        its task followed by the grant's tasks not played yet; the next turn goes on there."""
        self._archive_misses = 0
        """Novelty queries in a row the archive did not answer (a pool's turns back off)."""

    def listen(self) -> None:
        """Subscribe to the run's jobs, statuses and its master's liveliness, then declare
        this worker on the run."""
        self.bus.on_job(self.on_job)
        self.bus.on_status(self.on_status)
        self.bus.watch_master(lambda m: self.on_master(m, True),
                              lambda m: self.on_master(m, False))  # fmt: skip
        self.bus.declare_alive()

    def _ring(self) -> None:
        """Wake the loop (and tell the pool, if any, that something came for this run)."""
        self.wake.set()
        if self.on_wake is not None:
            self.on_wake()

    def _bad(self, kind: str, detail: str) -> None:
        """Count input this worker cannot act on; log the first of each kind."""
        self.bad_input[kind] += 1
        if self.bad_input[kind] == 1:
            log.warning("ignoring a bad %s: %s (further ones are only counted)", kind, detail)
        else:
            log.debug("ignoring a bad %s: %s", kind, detail)

    def on_job(self, job: wire.Job, adopt: bool = False) -> None:
        """A job was published (adopt: the master's answer on job/current, see HeldJob)."""
        problem = self.held.unfit(job)
        if problem is not None:
            self._bad("job", problem)
        elif self.held.offer(job, adopt):
            self._ring()

    def on_status(self, status: wire.Status) -> None:
        """A status says the run is over: check with the master before leaving."""
        if status.phase == Phase.DONE:  # not an _interrupt(): a forged one must not make
            self.watch.status_done()  # this worker drop a grant in flight (the master's leave does)
            self._ring()

    def _check_done(self) -> None:
        """Believe a done status only if the master confirms it (or serves the run no more)."""
        over = self.bus.master_says_done(self.settings.query_timeout_s, self._token())
        if self.watch.done_checked(over):
            self._bad("status", "a 'done' status while the master still serves a job")

    def on_master(self, ident: str, alive: bool) -> None:
        """A master of the run came or went; with none left, a following worker moves on (one
        that does not follow waits for it, see _check_master)."""
        if self.watch.master_seen(ident, alive):
            self._interrupt()

    def _check_master(self) -> None:
        """Not following: the master has been away for the grace; ask whether the run is
        over, and leave it if so or if no master serves it any more (a missed done status)."""
        away = self.watch.away_s()
        if self.watch.away_checked(self.bus.master_says_done(FINISHED_CHECK_S, self._token())):
            log.warning("worker %s: run %s: its master has been gone %.0f s (it left or says"
                        " the run is over); this worker stops serving it", self.bus.worker_id,
                        self.bus.run, away)  # fmt: skip

    def stop(self) -> None:
        """Finish the current task, then leave."""
        self.stopping.set()
        self._interrupt()

    def _interrupt(self) -> None:
        """End the wait of the claim, novelty or done-check query in flight (it returns None),
        and the loop's."""
        token = self._waiting
        if token is not None:
            token.cancel()
        self._ring()

    def _token(self, claim: bool = False) -> zenoh.CancellationToken:
        """A token for the next query to wait on, which _interrupt() cancels; one already
        cancelled if the watch says the query should not wait (see RunWatch.cancels)."""
        token = self._waiting = zenoh.CancellationToken()
        if self.watch.cancels(claim):
            token.cancel()
        return token

    def _fetch_job(self) -> None:
        """Fetch the master's current job (see on_job_fetched) and tell the watch its answer.

        A following worker first checks that a master answers for the run: one joined in its
        master's last second is left at once (the token may have gone before it was watched).
        """
        if self.watch.fetching() and not self.bus.master_reachable(FINISHED_CHECK_S / 2):
            self.watch.unreachable()
            return
        reply = self.on_job_fetched()
        self.watch.fetched(self.held.job is not None, says_done(reply))

    def run(self) -> RunEnd:
        """Claim and play until stopped, the run is done or (following) its master left."""
        while (end := self.watch.end()) is None:
            wait = self.step()
            if wait > 0:
                self._idle(wait)
        return end

    def step(self) -> float:
        """One turn: fetch the job, check a done status, or claim and play what is granted;
        the seconds to wait before the next turn (0: at once; the caller checks
        ``watch.end()`` first)."""
        if self._fetch_next:
            self._fetch_next = False
            self._fetch_job()
            return 0.0
        if self.watch.done_unchecked():
            self._check_done()  # no verdict yet: the master did not answer; its leave ends
            return self.settings.idle_poll_s if self.watch.done_unchecked() else 0.0  # the wait
        if self.watch.overdue():
            self._check_master()
            return 0.0
        if self._unscored is not None and self._still_held(self._unscored[0]):
            return self._play_on(*self._unscored)
        job, grant = self._claim()
        if job is not None and grant is not None and grant.job_id != job.job_id:
            if grant.job_id < job.job_id or not self._published(grant.job_id):
                self.on_job_fetched(adopt=True)  # the master works on another job
            return 0.0
        if job is None or grant is None or not grant.task_ids:
            self._fetch_next = grant is None and job is None
            self.empty_grants += 1
            return idle_wait(self.empty_grants - 1, self.settings.idle_poll_s)
        self.empty_grants = 0
        return self._play_on(job, self._granted(job, grant))

    def _still_held(self, job: wire.Job) -> bool:
        """Whether job is still the job held (its tasks are worth playing on); else forget
        what waited for the archive."""
        held = self.held.job
        if held is not None and held.job_id == job.job_id:
            return True
        self._unscored = None
        return False

    def _play_on(
        self, job: wire.Job, tasks: list[Task], played: EpisodeResult | None = None
    ) -> float:
        """Play tasks of job in turn and publish each result (``played``: the first task's
        episode, from an earlier turn); the seconds to wait before the next turn. In a pool,
        an episode the archive did not score waits with the tasks after it (_unscored)."""
        self._unscored = None
        for i, task in enumerate(tasks):
            unscored = self._play_safely(job, task, played if i == 0 else None)
            if unscored is not None:
                self._unscored = (job, tasks[i:], unscored)
                return min(0.05 * 2**self._archive_misses, 2.0)  # as a lone worker backs off
            if self.watch.end() is not None:  # told to stop, or the run ended: no one waits
                break  # for the grant's other episodes
        return 0.0

    def _claim(self) -> tuple[wire.Job | None, wire.Grant | None]:
        """Claim tasks of the job held; that job and the grant (None: no job, no answer or a
        refusal). A following worker whose claim got no answer asks if the run is over."""
        job = self.held.job
        token = self._token(claim=True)
        grant = self.bus.claim(job.job_id, self.settings.batch, cancel=token) if job else None
        if grant is not None:
            self.watch.claim_answered()
        elif job is not None and not token.is_cancelled and self.watch.claim_unanswered():
            self.watch.master_checked(self.bus.master_says_done(FINISHED_CHECK_S))
        if isinstance(grant, wire.Error):
            log.warning("master refused a claim: %s", grant.reason)
            return job, None
        return job, grant

    def _idle(self, seconds: float) -> None:
        """Wait up to seconds, or until woken (a job, a status, a leave or a stop came)."""
        self.wake.wait(seconds)
        self.wake.clear()

    def _published(self, job_id: int) -> bool:
        """Wait up to JOB_WAIT_S for job_id's publication; whether it came.

        A grant that names a newer job than the worker holds usually came just ahead of that
        job's publication; fetching the job instead would bring θ across the network again.
        """
        deadline = time.monotonic() + JOB_WAIT_S
        while not self.held.holds(job_id):
            left = deadline - time.monotonic()
            if left <= 0 or self.stopping.is_set():
                return False
            self._idle(left)
        return True

    def _granted(self, job: wire.Job, grant: wire.Grant) -> list[Task]:
        """The tasks of job a grant names; ids the job does not have are bad input."""
        tasks, unknown = self.held.tasks(job, grant.task_ids)
        if unknown:
            self._bad("grant", f"task ids {unknown[:8]} are not in job {job.job_id}")
        return tasks

    def _play_safely(
        self, job: wire.Job, task: Task, played: EpisodeResult | None = None
    ) -> EpisodeResult | None:
        """Play a task (see _play); one this worker cannot play is bad input, not the end of
        the worker."""
        try:
            return self._play(job, task, played)
        except (ValueError, IndexError, wire.WireError) as exc:
            self._bad("task", f"job {job.job_id} task {task.task_id}: {exc}")
            return None

    def on_job_fetched(self, adopt: bool = False) -> wire.Job | wire.Error | None:
        """Ask the master for its current job (late join, a missed or a forged publication);
        its answer.

        With adopt, the master's answer replaces the job held even if its id is lower.
        """
        job = self.bus.current_job(self.settings.query_timeout_s)
        if isinstance(job, wire.Job):
            self.on_job(job, adopt)
        return job

    def _play(
        self, job: wire.Job, task: Task, played: EpisodeResult | None = None
    ) -> EpisodeResult | None:
        """Play one task (``played``: its episode, played already), score it, publish the
        result; the episode if, in a pool, the archive did not score it (a later turn asks)."""
        result = played or self.evaluator.evaluate(job.theta, task, job.sigma, job.timestep_limit)
        scores = self._novelty(job, result) if job.phase == Phase.TRAIN else (0.0, 0.0)
        if scores is None and self.pooled and self.watch.end() is None:
            return result
        if scores is None:  # stopped before the archive answered: not an honest result
            log.info("task %d of job %d not published: its lease returns it", task.task_id,
                     job.job_id)  # fmt: skip
            return None
        knn, lid = scores
        self.bus.publish_result(
            wire.Result(
                run=self.bus.run,
                worker=self.bus.worker_id,
                job_id=job.job_id,
                generation=job.generation,
                task_id=task.task_id,
                episode_return=result.episode_return,
                length=result.length,
                bc=wire.pack_bc(result.bc),
                knn=knn,
                lid=lid,
            )
        )
        self.episodes += 1
        return None

    def _novelty(self, job: wire.Job, result: EpisodeResult) -> tuple[float, float] | None:
        """KNN and LID of the episode's BC against the job's archive snapshot.

        Retried, backing off, while the archive is away, busy or refusing; None once its run
        ends (a following worker's master left: the archive may be gone for good) or, after
        a first query that got no novelty, once the worker is told to stop. A worker told to
        stop during its episode still asks once, so that the episode it finished counts. In
        a pool, None after one query that got no novelty: the run's next turn asks again.
        """
        query = wire.NoveltyQuery(
            run=self.bus.run,
            version=job.archive_version,
            k=self.config.novelty.k,
            bcs=(wire.pack_bc(result.bc),),
            exclude=None,
            lid_clip=self.config.novelty.lid_clip,
        )
        attempt = 0
        while (end := self.watch.end()) is None or (end == RunEnd.STOPPED and attempt == 0):
            token = self._token() if end is None else zenoh.CancellationToken()
            reply = self.bus.query_novelty(query, self.settings.query_timeout_s, token)
            if token.is_cancelled:
                continue  # the watch says why (a stop: the one last query follows)
            if isinstance(reply, wire.NoveltyReply):
                self._archive_misses = 0
                return float(reply.knn[0]), float(reply.lid[0])
            attempt += 1
            self._archive_misses += 1
            if isinstance(reply, wire.Error):
                level = logging.INFO if reply.reason.startswith(wire.BUSY) else logging.WARNING
                log.log(level, "archive refused a novelty query (%s); retrying", reply.reason)
            else:
                log.warning("no answer from the archive of run %s; retrying", self.bus.run)
            if self.pooled and end is None:
                return None  # the wait goes to the pool's other runs (see _play)
            self.stopping.wait(min(0.05 * 2**attempt, 2.0))
        return None
