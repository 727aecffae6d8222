"""Worker: learns the experiment from the bus, then claims and plays tasks until the run ends.

Started with nothing but a router address it discovers the run (or takes ``--run``), fetches
the spec (config, θ length, VBN reference batch) and builds an ``Evaluator`` for it. It then
loops: take the current job (pushed, or fetched when joining late), claim up to ``batch``
tasks, play them, ask the archive for the novelty of train-phase BCs against the job's
archive snapshot, publish each result. A result depends only on its task.

Following (``--follow``). A following worker serves run after run: when its run is over, or
its master's liveliness token goes (a crash, a restart, a lost router), it drops everything
it held for that run (spec, reference batch, policy, its bus declarations) and goes back to
discovery, which joins the newest run (by the spec's ``created``) whose master does not say
it is over. A finished run is never joined again; a master that comes back (``--resume``)
is. It leaves only on SIGINT/SIGTERM.

Bad input. A Job, Grant or Status it cannot act on (a θ or timestep limit that does not
fit the spec, task ids not in the job, a ``done`` status while the master still serves a
job) is logged once per kind, counted in ``Worker.bad_input`` and otherwise ignored; a
``done`` status is believed only once the master's job/current says the run is over, or no
master serves the run any more. A task it could not finish honestly (it was told to stop
while the archive did not answer, or its run ended) is not published: its lease hands it to
another worker. Told to stop during an episode, it finishes the episode, asks the archive
once more and publishes the result if the archive answers.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import enum
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Collection
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import zenoh

from common import wire
from common.algorithm.tasks import Phase, Task
from common.bus import WorkerBus, open_session, says_done
from common.config import Config
from common.episodes.rollout import EpisodeResult, Evaluator
from services.signals import Shutdown

log = logging.getLogger("nsres.worker")


@dataclass(frozen=True)
class WorkerSettings:
    """How this worker runs."""

    run: str = ""
    """Run id to serve; empty means the newest run on the bus that is not over."""
    worker_id: str = ""
    """Id on the bus; empty means host-pid-random."""
    batch: int = 1
    """Tasks claimed at once."""
    idle_poll_s: float = 0.5
    """Seconds between claims while the current job has nothing pending."""
    query_timeout_s: float = 10.0
    """Timeout of one archive or master query (retried)."""
    follow: bool = False
    """Serve run after run: when one ends, or its master goes, join the next (see above)."""


RECLAIM_S = (0.02, 0.1)
"""Waits before the first claims after an empty grant that followed a played task."""


def idle_wait(empty_grants: int, idle_poll_s: float) -> float:
    """Seconds to wait after the ``empty_grants``-th empty grant since the last task played.

    A claim sent right after a result can reach the master before the result does (the
    master serves its result subscriber and its claim queryable apart). It then finds the
    worker still holding its batch and grants nothing, so the first retries come soon
    (RECLAIM_S), and only then the idle poll: a worker whose job has nothing left pending
    costs the master len(RECLAIM_S) extra claims, not a lost half second per task.
    """
    if empty_grants < len(RECLAIM_S):
        return min(RECLAIM_S[empty_grants], idle_poll_s)
    return idle_poll_s


UNANSWERED_LIMIT = 3
"""Claims in a row without an answer after which a following worker takes its master as gone."""

JOB_WAIT_S = 1.0
"""How long a worker whose claim named a newer job waits for its publication before it
fetches the job from the master."""

FINISHED_CHECK_S = 2.0
"""Seconds a discovered run's master has to say whether the run is over before joining."""


class RunEnd(enum.StrEnum):
    """Why a worker stopped serving a run."""

    DONE = "the run is over"
    MASTER_LEFT = "its master left"
    """Only while following: its liveliness token went, or it stopped answering. A master
    also leaves right after its last generation, often before its done status arrives."""
    STOPPED = "told to stop"


def default_worker_id() -> str:
    """host-pid-xxxx: unique and readable in the spy and in status."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:4]}"


def login_id(conf: zenoh.Config) -> str:
    """The user name the session logs in with, if it is a valid id (else empty).

    On a secured bus each worker has its own login and the ACL lets it use only its own
    result, claim and liveliness keys, so its id must be that login.
    """
    try:
        user = json.loads(conf.get_json("transport/auth/usrpwd/user"))
    except (zenoh.ZError, ValueError):
        return ""
    try:
        return wire.check_id(user) if user else ""
    except wire.WireError:
        return ""


class Worker:
    """One worker's loop; stop() makes it finish the current task and leave."""

    def __init__(
        self,
        bus: WorkerBus,
        spec: wire.Spec,
        settings: WorkerSettings,
        stopping: threading.Event | None = None,
    ) -> None:
        self.bus, self.spec, self.settings = bus, spec, settings
        self.config = Config.from_dict(spec.config)
        ref = None if spec.ref_batch is None else wire.unpack_array(spec.ref_batch)
        self.evaluator = Evaluator(self.config, ref)
        if self.evaluator.policy.num_params != spec.num_params:
            raise RuntimeError(
                f"spec says θ has {spec.num_params} params, the policy has "
                f"{self.evaluator.policy.num_params}: version mismatch?"
            )
        self.job: wire.Job | None = None
        self.done = False
        self.done_said = False
        """A status said the run is over; believed once the master confirms it."""
        self.stopping = stopping or threading.Event()
        self.wake = threading.Event()
        self.masters: set[str] = set()
        self.master_left = False
        """Following only: no master of the run is alive any more."""
        self.unanswered = 0
        """Claims in a row that got no answer (following only)."""
        self.episodes = 0
        self._waiting: zenoh.CancellationToken | None = None
        """The claim, novelty or done-check query in flight, which _interrupt() ends."""
        self.bad_input: Counter[str] = Counter()
        """Jobs, grants, statuses and tasks this worker could not act on, by kind."""
        self._tasks: tuple[int, dict[int, Task]] = (-1, {})

    def _bad(self, kind: str, detail: str) -> None:
        """Count input this worker cannot act on; log the first of each kind."""
        self.bad_input[kind] += 1
        if self.bad_input[kind] == 1:
            log.warning("ignoring a bad %s: %s (further ones are only counted)", kind, detail)
        else:
            log.debug("ignoring a bad %s: %s", kind, detail)

    def _unfit(self, job: wire.Job) -> str | None:
        """Why this worker cannot play a job of its run, or None."""
        if job.theta.size != self.spec.num_params:
            return (
                f"job {job.job_id}: θ has {job.theta.size} params, expected {self.spec.num_params}"
            )
        limit = self.config.env.timestep_limit
        if job.timestep_limit > limit:
            return f"job {job.job_id}: timestep limit {job.timestep_limit} > the run's {limit}"
        return None

    def on_job(self, job: wire.Job) -> None:
        """A new job was published."""
        problem = self._unfit(job)
        if problem is not None:
            self._bad("job", problem)
            return
        if self.job is None or job.job_id > self.job.job_id:
            self.job = job
            self.wake.set()

    def on_status(self, status: wire.Status) -> None:
        """A status says the run is over: check with the master before leaving."""
        if status.phase == Phase.DONE:  # not an _interrupt(): a forged one must not make
            self.done_said = True  # this worker drop a grant in flight (the master's leave does)
            self.wake.set()

    def _check_done(self) -> None:
        """Believe a done status only if the master confirms it (or serves the run no more)."""
        verdict = self.bus.master_says_done(self.settings.query_timeout_s, self._token())
        if verdict is None:
            return  # no answer (or the master left as we asked): ask again next round
        self.done_said = False
        if verdict:
            self.done = True
        else:
            self._bad("status", "a 'done' status while the master still serves a job")

    def on_master(self, ident: str, alive: bool) -> None:
        """A master of the run came or went; with none left, a following worker moves on."""
        (self.masters.add if alive else self.masters.discard)(ident)
        if not alive and not self.masters:
            self.master_left = True
            self._interrupt()
            self.wake.set()

    def stop(self) -> None:
        """Finish the current task, then leave."""
        self.stopping.set()
        self._interrupt()
        self.wake.set()

    def _interrupt(self) -> None:
        """End the wait of the claim, novelty or done-check query in flight (it returns None)."""
        token = self._waiting
        if token is not None:
            token.cancel()

    def _token(self, claim: bool = False) -> zenoh.CancellationToken:
        """A token for the next query to wait on, which _interrupt() cancels; one
        already cancelled if the run is over for this worker by now (for a claim: or said to
        be, the run loop checking that first), which came while no query was in flight."""
        token = self._waiting = zenoh.CancellationToken()
        if self._ended() is not None or (claim and self.done_said):
            token.cancel()
        return token

    def _ended(self) -> RunEnd | None:
        """Why this worker is done with its run, or None while it serves it."""
        if self.stopping.is_set():
            return RunEnd.STOPPED
        if self.done or (self.master_left and self.done_said):  # said done, then left
            return RunEnd.DONE
        return RunEnd.MASTER_LEFT if self.master_left else None

    def _unanswered(self) -> None:
        """A claim got no answer: a following worker checks that the master is still there.

        The master may have left before this worker watched its liveliness (a run joined in
        its last second), and a router may still route queries to it for a while: after
        UNANSWERED_LIMIT claims in a row with no answer and no verdict, it counts as gone (a
        master that is alive after all is found again by discovery).
        """
        if not self.settings.follow:
            return
        self.unanswered += 1
        verdict = self.bus.master_says_done(FINISHED_CHECK_S)
        if verdict or (verdict is None and self.unanswered >= UNANSWERED_LIMIT):
            self.master_left = True

    def _fetch_job(self) -> None:
        """Fetch the master's current job (see on_job_fetched); a following worker that
        gets none checks that its master is still there.

        A run joined in its master's last second is left at once: no master answers for it
        any more, and its liveliness token may have gone before this worker watched it.
        """
        if self.settings.follow and not self.bus.master_reachable(FINISHED_CHECK_S / 2):
            self.master_left = True
            return
        reply = self.on_job_fetched()
        if self.job is None and self.settings.follow and says_done(reply):
            self.master_left = True

    def run(self) -> RunEnd:
        """Claim and play until stopped, the run is done or (following) its master left."""
        self._fetch_job()
        empty_grants = 0  # since the last task played
        while (end := self._ended()) is None:
            if self.done_said:
                self._check_done()
                if self.done_said:  # no verdict yet: the master did not answer
                    self.wake.wait(self.settings.idle_poll_s)  # its leave ends the wait
                    self.wake.clear()
                continue  # _ended says whether the run is over now
            job = self.job
            token = self._token(claim=True)
            grant = self.bus.claim(job.job_id, self.settings.batch, cancel=token) if job else None
            if grant is None and job is not None and not token.is_cancelled:
                self._unanswered()
            elif grant is not None:
                self.unanswered = 0
            if isinstance(grant, wire.Error):
                log.warning("master refused a claim: %s", grant.reason)
                grant = None
            if job is not None and grant is not None and grant.job_id != job.job_id:
                if grant.job_id < job.job_id or not self._published(grant.job_id):
                    self.on_job_fetched(adopt=True)  # the master works on another job
                continue
            if job is None or grant is None or not grant.task_ids:
                self.wake.wait(idle_wait(empty_grants, self.settings.idle_poll_s))
                self.wake.clear()
                empty_grants += 1
                if grant is None and job is None:
                    self._fetch_job()
                continue
            empty_grants = 0
            for task in self._granted(job, grant):
                self._play_safely(job, task)
                if self.stopping.is_set():
                    break
        return end

    def _published(self, job_id: int) -> bool:
        """Wait up to JOB_WAIT_S for job_id's publication; whether it came.

        A grant that names a newer job than the worker holds usually came just ahead of that
        job's publication; fetching the job instead would bring θ across the network again.
        """
        deadline = time.monotonic() + JOB_WAIT_S
        while self.job is None or self.job.job_id < job_id:
            left = deadline - time.monotonic()
            if left <= 0 or self.stopping.is_set():
                return False
            self.wake.wait(left)
            self.wake.clear()
        return True

    def _granted(self, job: wire.Job, grant: wire.Grant) -> list[Task]:
        """The tasks of job a grant names; ids the job does not have are bad input."""
        if self._tasks[0] != job.job_id:
            self._tasks = (job.job_id, {t.task_id: t for t in job.tasks})
        tasks = self._tasks[1]
        unknown = [i for i in grant.task_ids if i not in tasks]
        if unknown:
            self._bad("grant", f"task ids {unknown[:8]} are not in job {job.job_id}")
        return [tasks[i] for i in grant.task_ids if i in tasks]

    def _play_safely(self, job: wire.Job, task: Task) -> None:
        """Play a task; one this worker cannot play is bad input, not the end of the worker."""
        try:
            self._play(job, task)
        except (ValueError, IndexError, wire.WireError) as exc:
            self._bad("task", f"job {job.job_id} task {task.task_id}: {exc}")

    def on_job_fetched(self, adopt: bool = False) -> wire.Job | wire.Error | None:
        """Ask the master for its current job (late join, a missed or a forged publication);
        its answer.

        With adopt, the master's answer replaces the job held even if its id is lower.
        """
        job = self.bus.current_job(self.settings.query_timeout_s)
        if isinstance(job, wire.Job):
            if adopt and self._unfit(job) is None:
                self.job = job
            self.on_job(job)
        return job

    def _play(self, job: wire.Job, task: Task) -> None:
        """Play one task, score it, publish the result."""
        start = time.perf_counter()
        result = self.evaluator.evaluate(job.theta, task, job.sigma, job.timestep_limit)
        scores = self._novelty(job, result) if job.phase == Phase.TRAIN else (0.0, 0.0)
        if scores is None:  # stopped before the archive answered: not an honest result
            log.info("task %d of job %d not published: its lease returns it", task.task_id,
                     job.job_id)  # fmt: skip
            return
        knn, lid = scores
        elapsed = time.perf_counter() - start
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
                steps_per_s=result.length / elapsed if elapsed > 0 else 0.0,
            )
        )
        self.episodes += 1

    def _novelty(self, job: wire.Job, result: EpisodeResult) -> tuple[float, float] | None:
        """KNN and LID of the episode's BC against the job's archive snapshot.

        Retried, backing off, while the archive is away, busy or refusing; None once its run
        ends (a following worker's master left: the archive may be gone for good) or, after
        a first query that got no novelty, once the worker is told to stop. A worker told to
        stop during its episode still asks once, so that the episode it finished counts.
        """
        query = wire.NoveltyQuery(
            run=self.bus.run,
            version=job.archive_version,
            k=self.config.novelty.k,
            bcs=(wire.pack_bc(result.bc),),
            exclude=None,
        )
        attempt = 0
        while (end := self._ended()) is None or (end == RunEnd.STOPPED and attempt == 0):
            token = self._token() if end is None else zenoh.CancellationToken()
            reply = self.bus.query_novelty(query, self.settings.query_timeout_s, token)
            if token.is_cancelled:
                continue  # _ended says why (a stop: the one last query follows)
            if isinstance(reply, wire.NoveltyReply):
                return float(reply.knn[0]), float(reply.lid[0])
            attempt += 1
            if isinstance(reply, wire.Error):
                level = logging.INFO if reply.reason.startswith(wire.BUSY) else logging.WARNING
                log.log(level, "archive refused a novelty query (%s); retrying", reply.reason)
            else:
                log.warning("no answer from the archive of run %s; retrying", self.bus.run)
            self.stopping.wait(min(0.05 * 2**attempt, 2.0))
        return None


def _rss_mb() -> float:
    """This process's resident memory in MB (0 where /proc is missing)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _over(bus: WorkerBus) -> bool:
    """Whether the run of bus is over (its master says so, or none serves it any more)."""
    return bus.master_says_done(FINISHED_CHECK_S) is True


def join_run(
    session: zenoh.Session,
    settings: WorkerSettings,
    worker_id: str,
    stopping: threading.Event,
    over: Collection[tuple[str, float]] = (),
) -> tuple[WorkerBus, wire.Spec] | None:
    """Wait until a master offers a run that is not over (settings.run, or the newest one);
    its bus, on which nothing is declared yet but a querier, and its spec.

    A run in ``over`` (run id and spec time: its master said it is over to this worker) is
    not joined again while that master, finishing, still answers for its spec; a master
    that resumes the run makes a new spec, and is joined.
    """
    while not stopping.is_set():
        with WorkerBus(session, settings.run or "_", worker_id) as finder:
            specs = finder.discover_runs(settings.query_timeout_s, settings.run or None)
        for spec in sorted(specs, key=lambda s: s.created, reverse=True):
            if (spec.run, spec.created) in over:
                continue
            bus = WorkerBus(session, spec.run, worker_id)
            if not _over(bus):
                return bus, spec
            log.debug("run %s is over: not joining it", spec.run)
            bus.close()
        log.info("no run %s on the bus yet; waiting", settings.run or "(any)")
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
    log.info(
        "joining run %s (%s, %d params; rss %.0f MB)",
        spec.run,
        spec.config.get("env", {}).get("id"),
        spec.num_params,
        _rss_mb(),
    )
    try:
        worker = Worker(bus, spec, settings, stopping)
        current(worker)
        bus.on_job(worker.on_job)
        bus.on_status(worker.on_status)
        if settings.follow:
            bus.watch_master(lambda m: worker.on_master(m, True),
                             lambda m: worker.on_master(m, False))  # fmt: skip
        bus.declare_alive()
        return worker.run(), worker.episodes
    finally:
        current(None)
        bus.close()


def tame_malloc() -> None:
    """Fixed glibc malloc thresholds: freed episode buffers go back to the system.

    With the default dynamic mmap threshold, the large per-episode buffers (VBN pass, fc
    weights) end up on the heap once one is freed, and the heap only grows: about 25 MB of
    resident memory per worker that no one uses. Two arenas are enough for one worker.
    """
    name = ctypes.util.find_library("c")
    if not name:
        return
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(name)
        for option, value in ((-3, 256 * 1024), (-1, 1024 * 1024), (-8, 2)):
            libc.mallopt(option, value)  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD, M_ARENA_MAX


def main(conf: zenoh.Config, settings: WorkerSettings) -> int:
    """Open a session, join a run and work until it ends (following: until a signal)."""
    tame_malloc()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # one core per worker: a resize split over threads only contends
    np.seterr(all="ignore")
    serving: list[Worker] = []

    def on_stop() -> None:
        for worker in list(serving):
            worker.stop()  # finish the current task; the rest go back to the master

    def current(worker: Worker | None) -> None:
        serving[:] = [] if worker is None else [worker]

    shutdown = Shutdown("worker", on_stop).install()
    stopping = shutdown.event
    worker_id = settings.worker_id or login_id(conf) or default_worker_id()
    episodes = 0
    over: set[tuple[str, float]] = set()  # (run, spec time) whose master said: over
    with open_session(conf, f"worker {worker_id}") as session:
        shutdown.opened()
        while (joined := join_run(session, settings, worker_id, stopping, over)) is not None:
            end, played = serve_run(*joined, settings, stopping, current)
            episodes += played
            if end == RunEnd.DONE:
                over.add((joined[1].run, joined[1].created))
            if end == RunEnd.STOPPED or not settings.follow:
                break
            log.info("worker %s: run %s ended (%s) after %d episodes; looking for the next run",
                     worker_id, joined[1].run, end, played)  # fmt: skip
    log.info("worker %s leaves after %d episodes", worker_id, episodes)
    return 0
