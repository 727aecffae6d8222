"""Worker: learns the experiment from the bus, then claims and plays tasks until the run ends.

Started with nothing but a router address it discovers the run (or takes ``--run``), fetches
the spec (config, θ length, VBN reference batch) and builds an ``Evaluator`` once. It then
loops: take the current job (pushed, or fetched when joining late), claim up to ``batch``
tasks, play them, ask the archive for the novelty of train-phase BCs against the job's
archive snapshot, publish each result. A result depends only on its task.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import zenoh

from common import wire
from common.bus import WorkerBus, open_session
from common.config import Config
from common.rollout import EpisodeResult, Evaluator, Task
from services.signals import Shutdown

log = logging.getLogger("nsres.worker")


@dataclass(frozen=True)
class WorkerSettings:
    """How this worker runs."""

    run: str = ""
    """Run id to serve; empty means the first run found on the bus."""
    worker_id: str = ""
    """Id on the bus; empty means host-pid-random."""
    batch: int = 1
    """Tasks claimed at once."""
    idle_poll_s: float = 0.5
    """Seconds between claims while the current job has nothing pending."""
    query_timeout_s: float = 10.0
    """Timeout of one archive or master query (retried)."""
    exit_when_done: bool = True
    """Exit when the run's master announces it is done."""


def default_worker_id() -> str:
    """host-pid-xxxx: unique and readable in the spy and in status."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:4]}"


class Worker:
    """One worker's loop; stop() makes it finish the current task and leave."""

    def __init__(self, bus: WorkerBus, spec: wire.Spec, settings: WorkerSettings) -> None:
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
        self.stopping = threading.Event()
        self.wake = threading.Event()
        self.episodes = 0

    def on_job(self, job: wire.Job) -> None:
        """A new job was published."""
        if job.theta.size != self.spec.num_params:
            log.warning(
                "ignoring job %d: θ has %d params, expected %d",
                job.job_id,
                job.theta.size,
                self.spec.num_params,
            )
            return
        if self.job is None or job.job_id > self.job.job_id:
            self.job = job
            self.wake.set()

    def on_status(self, status: wire.Status) -> None:
        """The master says the run is over."""
        if status.phase == "done":
            self.done = True
            self.wake.set()

    def stop(self) -> None:
        """Finish the current task, then leave."""
        self.stopping.set()
        self.wake.set()

    def run(self) -> None:
        """Claim and play until stopped or the run is done."""
        self.on_job_fetched()
        while not self.stopping.is_set() and not (self.done and self.settings.exit_when_done):
            job = self.job
            grant = self.bus.claim(job.job_id, self.settings.batch) if job else None
            if isinstance(grant, wire.Error):
                log.warning("master refused a claim: %s", grant.reason)
                grant = None
            if grant is not None and grant.job_id != job.job_id:
                self.on_job_fetched(adopt=True)  # the master works on another job
                continue
            if grant is None or not grant.task_ids:
                self.wake.wait(self.settings.idle_poll_s)
                self.wake.clear()
                if grant is None and job is None:
                    self.on_job_fetched()
                continue
            for task_id in grant.task_ids:
                self._play(job, job.tasks[task_id])
                if self.stopping.is_set():
                    break

    def on_job_fetched(self, adopt: bool = False) -> None:
        """Ask the master for its current job (late join, a missed or a forged publication).

        With adopt, the master's answer replaces the job held even if its id is lower.
        """
        job = self.bus.fetch_current_job(self.settings.query_timeout_s)
        if isinstance(job, wire.Job):
            if adopt and job.theta.size == self.spec.num_params:
                self.job = job
            self.on_job(job)

    def _play(self, job: wire.Job, task: wire.Task) -> None:
        """Play one task, score it, publish the result."""
        start = time.perf_counter()
        result = self.evaluator.evaluate(
            job.theta,
            Task(task.task_id, task.noise_index, task.sign, task.episode_seed),
            job.sigma,
            job.timestep_limit,
        )
        knn, lid = self._novelty(job, result) if job.phase == "train" else (0.0, 0.0)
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

    def _novelty(self, job: wire.Job, result: EpisodeResult) -> tuple[float, float]:
        """KNN and LID of the episode's BC against the job's archive snapshot."""
        query = wire.NoveltyQuery(
            run=self.bus.run,
            version=job.archive_version,
            k=self.config.novelty.k,
            bcs=[wire.pack_bc(result.bc)],
            exclude=None,
        )
        while True:
            reply = self.bus.query_novelty(query, self.settings.query_timeout_s)
            if isinstance(reply, wire.NoveltyReply):
                return float(reply.knn[0]), float(reply.lid[0])
            if isinstance(reply, wire.Error):
                raise RuntimeError(f"archive refused a novelty query: {reply.reason}")
            log.warning("no answer from the archive of run %s; retrying", self.bus.run)
            if self.stopping.is_set():
                return 0.0, 0.0


def discover_spec(
    bus: WorkerBus, settings: WorkerSettings, stopping: threading.Event
) -> wire.Spec | None:
    """Wait until a master offers a spec (for settings.run, or any run)."""
    while not stopping.is_set():
        specs = bus.discover_runs(settings.query_timeout_s, settings.run or None)
        if specs:
            spec = sorted(specs, key=lambda s: s.created)[-1]
            log.info(
                "joining run %s (%s, %d params)",
                spec.run,
                spec.config.get("env", {}).get("id"),
                spec.num_params,
            )
            return spec
        log.info("no run %s on the bus yet; waiting", settings.run or "(any)")
        stopping.wait(1.0)
    return None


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
    """Open a session, join a run and work until it ends or a signal arrives."""
    tame_malloc()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # one core per worker: a resize split over threads only contends
    np.seterr(all="ignore")
    worker: Worker | None = None

    def on_stop() -> None:
        if worker is not None:
            worker.stop()  # finish the current task; the rest go back to the master

    shutdown = Shutdown("worker", on_stop).install()
    stopping = shutdown.event
    worker_id = settings.worker_id or default_worker_id()
    with open_session(conf, f"worker {worker_id}") as session:
        shutdown.opened()
        bus = WorkerBus(session, settings.run or "_", worker_id)
        try:
            spec = discover_spec(bus, settings, stopping)
            if spec is None:
                return 0
            bus.set_run(spec.run)
            worker = Worker(bus, spec, settings)
            bus.on_job(worker.on_job)
            bus.on_status(worker.on_status)
            bus.declare_alive()
            if stopping.is_set():
                return 0
            worker.run()
            log.info("worker %s leaves after %d episodes", worker_id, worker.episodes)
        finally:
            bus.close()
    return 0
