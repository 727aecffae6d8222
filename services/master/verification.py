"""The master's side of verification: it replays the tasks the arbiter
(``common.protocols.arbiter``) asks for, as a worker would, and logs the verdicts."""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable

from common import portable, wire
from common.algorithm.tasks import Phase, Task
from common.bus import MasterBus
from common.episodes.rollout import Evaluator
from common.protocols.arbiter import Arbiter, Verdict
from common.protocols.taskboard import TaskBoard
from services.master.archive_client import ArchiveClient
from services.master.reporter import Drops

__all__ = ["Verification", "same_result"]

log = logging.getLogger("nsres.master")


def same_result(a: wire.Result, b: wire.Result) -> bool:
    """Whether two results of one task agree bit for bit (return, length, BC, novelty)."""
    floats = (a.episode_return, a.knn, a.lid), (b.episode_return, b.knn, b.lid)
    if struct.pack("<3d", *floats[0]) != struct.pack("<3d", *floats[1]) or a.length != b.length:
        return False
    if a.bc is None or b.bc is None:
        return a.bc is None and b.bc is None
    try:  # a train result's BC was checked from its header only: it may not inflate
        x, y = wire.unpack_bc(a.bc), wire.unpack_bc(b.bc)
    except wire.WireError:
        return False  # a BC that does not inflate to its shape agrees with nothing
    return portable.same(x, y)


class Verification:
    """Settles a job's checks on the master: replays, verdicts, and their log lines."""

    def __init__(
        self,
        arbiter: Arbiter[wire.Result],
        bus: MasterBus,
        archive: ArchiveClient,
        drops: Drops,
        replay: Callable[[], Evaluator] | None,
        after_s: float,
    ) -> None:
        self.arbiter, self.bus, self.archive, self.drops = arbiter, bus, archive, drops
        self.after_s = after_s
        """Seconds a lone check waits for another worker before the master plays it."""
        self._replay_factory = replay
        self._evaluator: Evaluator | None = None

    def settle(self, board: TaskBoard[wire.Result], job: wire.Job) -> None:
        """Replay conflicting tasks, and checks no other worker can take, on the master."""
        for replay in self.arbiter.replays(board, self.after_s):
            if replay.first_orphan:
                log.warning(
                    "verification needs two workers: the master checks what no other worker "
                    "takes within %g s itself",
                    self.after_s,
                )
            truth = self._replay(job, job.tasks[replay.task])
            self._report(job, self.arbiter.settle(board, replay.task, replay.results, truth))

    def _report(self, job: wire.Job, verdict: Verdict[wire.Result]) -> None:
        """Log a verdict: the workers' dispute, and each worker now distrusted."""
        truth = verdict.truth
        if verdict.disputed:
            log.warning(
                "verification of job %d task %d: workers %s disagree; the master's replay "
                "(return %r, length %d) sides with %s",
                job.job_id, verdict.task, " and ".join(verdict.workers), truth.episode_return,
                truth.length, ", ".join(verdict.honest) or "neither",
            )  # fmt: skip
        for worker in verdict.liars:
            wrong, count = verdict.results[worker], verdict.dropped[worker]
            self.drops.add(count)
            log.warning(
                "worker %s gave a wrong result for job %d task %d (return %r, length %d): its "
                "%d results of this job are dropped and it gets no more tasks",
                worker, job.job_id, verdict.task, wrong.episode_return, wrong.length, count,
            )  # fmt: skip

    def _replay(self, job: wire.Job, task: Task) -> wire.Result:
        """Play one task of the current job on the master, as a worker would."""
        if self._evaluator is None:
            if self._replay_factory is None:
                raise RuntimeError("verification needs the master's evaluator")
            self._evaluator = self._replay_factory()
        played = self._evaluator.evaluate(job.theta, task, job.sigma, job.timestep_limit)
        knn = lid = 0.0
        if job.phase == Phase.TRAIN:
            scores = self.archive.novelty([played.bc], job.archive_version, [-1])
            knn, lid = float(scores[0][0]), float(scores[1][0])
        return wire.Result(
            run=self.bus.run, worker=self.bus.ident, job_id=job.job_id,
            generation=job.generation, task_id=task.task_id,
            episode_return=played.episode_return, length=played.length,
            bc=wire.pack_bc(played.bc), knn=knn, lid=lid,
        )  # fmt: skip
