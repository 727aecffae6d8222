"""The bench's side of the bus: client sessions, services as processes, fake workers.

Sessions and keys come from ``common.bus`` and ``common.wire``, processes from
``services.processes``, as everywhere else; a :class:`FakeWorker` speaks the worker's verbs
(claim, query novelty, publish a result) without playing an episode.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.processes import cli_argv, loopback_endpoint, spawn, stop

if TYPE_CHECKING:
    import zenoh

    from common import wire

log = logging.getLogger("nsres.bench")

_QUIET = logging.getLogger("nsres.bench.session")
_QUIET.setLevel(logging.WARNING)  # seventeen sessions would say "connected" seventeen times


def client_config(endpoint: str) -> zenoh.Config:
    """A zenoh client config on one loopback endpoint, as the services build it."""
    from common.bus import zenoh_config

    return zenoh_config("client", [endpoint])


def session(endpoint: str) -> Any:
    """A client session of the bench on endpoint (its connection lines are not logged)."""
    from common.bus import open_session

    return open_session(client_config(endpoint), "bench", _QUIET)


def service(
    command: str, endpoint: str, extra: list[str], log_file: Path, nice: int = 0
) -> subprocess.Popen:
    """``python -m services.cli COMMAND`` as a client of endpoint."""
    argv = cli_argv(command, "--log-level", "info", *extra, connect=endpoint)
    return spawn(argv, log_file, nice=nice)


@contextlib.contextmanager
def router_process(log_file: Path) -> Iterator[str]:
    """A router as its own process (``nsres router``) on a free loopback port, as every
    deployment runs one; yields its endpoint (clients wait for it as they connect).

    A router in the rig's own process shares zenoh's runtime threads with the rig's client
    sessions. Under the pool's load its pushes to them blocked for zenoh's
    ``wait_before_close`` (5 s) and then closed their transports, and nothing moved
    meanwhile (``docs/performance.md``, the pool rig's stalls).
    """
    endpoint = loopback_endpoint()
    proc = spawn(cli_argv("router", "--listen", endpoint), log_file)
    try:
        yield endpoint
    finally:
        stop([proc])


def stop_all(procs: list[subprocess.Popen]) -> None:
    """Stop children that are still running."""
    stop(procs, timeout=10.0)


def wait_exit(proc: subprocess.Popen, timeout: float, what: str, log_file: Path) -> None:
    """Wait for a child to finish; fail with its log tail if it fails or hangs."""
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise RuntimeError(f"{what} did not finish in {timeout:.0f} s; see {log_file}") from None
    if code != 0:
        tail = log_file.read_text(errors="replace")[-2000:]
        raise RuntimeError(f"{what} exited with {code}; log {log_file}:\n{tail}")


def wait_alive(session: Any, run: str, alive: tuple[str, str], timeout: float, log: Path) -> None:
    """Wait until a (role, ident) liveliness token of run is on the bus."""
    from common.bus import Alive, ObserverBus

    observer, deadline = ObserverBus(session), time.monotonic() + timeout
    while time.monotonic() < deadline:
        if Alive(run, *alive) in observer.alive(run, timeout=1.0):
            return
        time.sleep(0.1)
    raise RuntimeError(f"{alive[0]} {alive[1]} did not join in {timeout:.0f} s; see {log}")


def real_bc(limit: int) -> tuple[dict, int]:
    """A packed RAM BC of real Frostbite play of at most limit steps, and its length."""
    from common import wire
    from common.episodes.envs import AtariEnv

    env, rng = AtariEnv("frostbite"), np.random.default_rng(0)
    env.reset(0)
    rows: list[np.ndarray] = []
    done = False
    while not done and len(rows) < min(limit, 1000):
        _, _, done = env.step(int(rng.integers(env.num_actions)) if len(rows) % 8 == 0 else 0)
        rows.append(env.ram.copy())
    return wire.pack_bc(np.array(rows, dtype=np.uint8)), len(rows)


class JobFeed:
    """A run's jobs and status, from one subscription, for the fake workers that share it.

    A real worker decodes each job (θ, 4 MB) in its own process; a few hundred fake workers
    in one process would otherwise decode every job a few hundred times over on the bench's
    cores. :meth:`listen` adds a call made on every newer job and at the end of the run.
    """

    def __init__(self, session: Any, run: str, ident: str) -> None:
        from common.bus import WorkerBus

        self.bus = WorkerBus(session, run, ident)
        self.job: wire.Job | None = None
        self.done = threading.Event()
        self._changed = threading.Condition()
        self._fetching = threading.Lock()
        self._listeners: list[Callable[[], None]] = []
        self.bus.on_job(self._on_job)
        self.bus.on_status(self._on_status)

    def listen(self, call: Callable[[], None]) -> None:
        """Call ``call()`` on every newer job and when the run ends (it must not block)."""
        self._listeners.append(call)

    def _on_job(self, job: wire.Job) -> None:
        with self._changed:
            newer = self.job is None or job.job_id > self.job.job_id
            if newer:
                self.job = job
                self._changed.notify_all()
        for call in self._listeners if newer else ():
            call()

    def _on_status(self, status: wire.Status) -> None:
        if status.phase == "done":
            self.stop()

    def stop(self) -> None:
        """The run is over (or the bench stops): every fake worker of this feed stops."""
        with self._changed:
            self.done.set()
            self._changed.notify_all()
        for call in self._listeners:
            call()

    def current(self) -> wire.Job | None:
        """The newest job, asked of the master (by one fake at a time) if none came yet."""
        if self.job is None:
            self.catch_up(None)
        return self.job

    def catch_up(self, seen: wire.Job | None) -> None:
        """Ask the master for its current job if the feed still holds ``seen``: a grant
        named a newer job, whose publication this feed missed (a router that was away
        for a moment), as a real worker asks (``services.worker.loop``)."""
        with self._fetching:
            if self.job is seen and (job := self.bus.fetch_current_job(1.0)) is not None:
                self._on_job(job)

    def wait(self, seconds: float, seen: wire.Job | None) -> None:
        """Wait up to seconds for a newer job than ``seen``, or the end of the run."""
        with self._changed:
            self._changed.wait_for(lambda: self.job is not seen or self.done.is_set(), seconds)

    def close(self) -> None:
        """Undeclare the subscriptions."""
        self.bus.close()


class FakeWorker:
    """A worker that claims tasks and sleeps an episode's duration instead of playing it.

    With ``query_novelty``, a train task's KNN and LID come from the archive, asked about
    the worker's real RAM BC against the job's snapshot and retried as a real worker
    retries; otherwise they are made up from the task id. It claims up to ``batch`` tasks
    at once. It follows jobs through its own
    :class:`JobFeed` unless given a shared one. When a claim got nothing, it claims again as
    a real worker does (``common.protocols.pacing.idle_wait``: soon, then every ``poll_s``).
    ``counts`` tallies what it did per job phase.
    """

    def __init__(
        self,
        session: Any,
        run: str,
        ident: str,
        bc: tuple[dict, int],
        mean_s: float,
        query_novelty: bool = False,
        k: int = 10,
        feed: JobFeed | None = None,
        poll_s: float = 0.05,
        batch: int = 1,
    ) -> None:
        from common.bus import WorkerBus

        self.bus = WorkerBus(session, run, ident)
        (self.bc, self.length), self.mean_s = bc, mean_s
        self.query_novelty, self.k, self.poll_s, self.batch = query_novelty, k, poll_s, batch
        self.counts: collections.Counter[str] = collections.Counter()
        """``<phase>_claims`` (granted), ``<phase>_empty`` claims, ``<phase>_results``,
        ``queries`` and ``query_failures`` (retried)."""
        self.first, self.last = math.inf, -math.inf
        """When (time.monotonic()) its first and its last result were published."""
        self.feed = feed or JobFeed(session, run, ident)
        self._own_feed = feed is None
        self.bus.declare_alive()
        self.thread = threading.Thread(target=self._run, name=f"fake-{ident}", daemon=True)

    def _duration(self, job: wire.Job, task_id: int) -> float:
        """A task's episode time, from 0.5 to 1.5 × the mean, fixed by the task."""
        rng = np.random.default_rng([job.job_id, task_id])
        return self.mean_s * float(rng.uniform(0.5, 1.5))

    def _run(self) -> None:
        from common.protocols.pacing import idle_wait

        empty_grants = 0  # paced as a real worker: soon after a played task, then poll_s
        while not self.feed.done.is_set():
            job, task_ids = self._claim()
            if job is None or not task_ids:
                self.feed.wait(idle_wait(empty_grants, self.poll_s), job)
                empty_grants += 1
                continue
            empty_grants = 0
            for task_id in task_ids:
                self._finish(job, task_id)

    def turn(self) -> bool:
        """One claim and the tasks it brought, played (as a pool's turn); whether any were."""
        job, task_ids = self._claim()
        for task_id in task_ids:
            assert job is not None
            self._finish(job, task_id)
        return bool(task_ids)

    def _claim(self) -> tuple[wire.Job | None, list[int]]:
        """Claim up to ``batch`` tasks of the current job; the job and the task ids granted."""
        from common import wire

        job = self.feed.current()
        grant = self.bus.claim(job.job_id, self.batch) if job is not None else None
        if job is None or not isinstance(grant, wire.Grant):
            return job, []
        if grant.job_id > job.job_id:  # the master works on a job this feed missed
            self.feed.catch_up(job)
            return job, []
        self.counts[f"{job.phase}_{'claims' if grant.task_ids else 'empty'}"] += 1
        return job, list(grant.task_ids)

    def _finish(self, job: wire.Job, task_id: int) -> None:
        """'Play' a task (sleep), score it, publish its result."""
        from common import wire

        if self.mean_s > 0:
            time.sleep(self._duration(job, task_id))
        knn, lid = self._scores(job, task_id)
        self.bus.publish_result(
            wire.Result(
                run=self.bus.run,
                worker=self.bus.worker_id,
                job_id=job.job_id,
                generation=job.generation,
                task_id=task_id,
                episode_return=float(task_id % 7),
                length=self.length,
                bc=self.bc,
                knn=knn,
                lid=lid,
            )
        )
        self.counts[f"{job.phase}_results"] += 1
        self.last = time.monotonic()
        self.first = min(self.first, self.last)

    def _scores(self, job: wire.Job, task_id: int) -> tuple[float, float]:
        """KNN and LID: the archive's answer for a train task when asked to, else made up."""
        from common.algorithm.tasks import Phase

        if self.query_novelty and job.phase == Phase.TRAIN:
            return self._novelty(job)
        return float(task_id % 11), float(task_id % 5)

    def _novelty(self, job: wire.Job) -> tuple[float, float]:
        """The archive's KNN and LID of this worker's BC, retried (backing off) until answered
        or the run ends, as a real worker does."""
        from common import wire

        query = wire.NoveltyQuery(
            run=self.bus.run,
            version=job.archive_version,
            k=self.k,
            bcs=(self.bc,),
            exclude=None,
            lid_clip=True,
        )
        attempt = 0
        while not self.feed.done.is_set():
            reply = self.bus.query_novelty(query)
            if isinstance(reply, wire.NoveltyReply):
                self.counts["queries"] += 1
                return float(reply.knn[0]), float(reply.lid[0])
            self.counts["query_failures"] += 1
            attempt += 1
            self.feed.done.wait(min(0.05 * 2**attempt, 2.0))
        return 0.0, 0.0

    def close(self) -> None:
        """Stop (with every fake worker of its feed) and undeclare."""
        self.feed.stop()
        if self.thread.ident is not None:  # a pool's fakes play in the pool's thread
            self.thread.join(timeout=5.0)
        self.bus.close()
        if self._own_feed:
            self.feed.close()
