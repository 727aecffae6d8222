"""The job a worker plays, free of any transport: the newest job of its run that fits it.

A worker holds one job at a time. A published job replaces the one held only if it is
newer (a late or replayed publication of an older one changes nothing); the master's own
answer on job/current replaces it whatever its id (the master works on that job: a forged
publication with a higher id must not keep the worker on a job nobody grants). A job that
does not fit the run (a θ of another length, a timestep limit above the run's) is refused
with its reason, whoever sent it. A grant names task ids of a job; ids that job does not
have are reported, not played.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

import numpy as np

from common.algorithm.tasks import Task

__all__ = ["HeldJob"]


class Job(Protocol):
    """What of a job the worker checks (a wire Job is one)."""

    @property
    def job_id(self) -> int: ...

    @property
    def theta(self) -> np.ndarray: ...

    @property
    def timestep_limit(self) -> int: ...

    @property
    def tasks(self) -> Sequence[Task]: ...


J = TypeVar("J", bound=Job)


@dataclass
class HeldJob(Generic[J]):
    """The job a worker holds for its run; thread-safe."""

    num_params: int
    """θ's length in the run."""
    timestep_limit: int
    """The run's most steps per episode: no job may ask for more."""
    job: J | None = field(default=None, init=False)
    """The job held, if any."""
    _tasks: tuple[int, dict[int, Task]] = field(
        default_factory=lambda: (-1, {}), init=False, repr=False
    )  # the tasks of the job a grant last named, by id
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def unfit(self, job: J) -> str | None:
        """Why the worker cannot play job, or None."""
        if job.theta.size != self.num_params:
            return f"job {job.job_id}: θ has {job.theta.size} params, expected {self.num_params}"
        if job.timestep_limit > self.timestep_limit:
            return (
                f"job {job.job_id}: timestep limit {job.timestep_limit} "
                f"> the run's {self.timestep_limit}"
            )
        return None

    def offer(self, job: J, adopt: bool = False) -> bool:
        """Hold a job that fits if it is newer than the one held (adopt, the master's own
        answer: whatever its id); whether a newer one came unasked (the loop wakes for it)."""
        with self._lock:
            newer = self.job is None or job.job_id > self.job.job_id
            if newer or adopt:
                self.job = job
            return newer and not adopt

    def holds(self, job_id: int) -> bool:
        """Whether the job held is job_id or a newer one."""
        job = self.job
        return job is not None and job.job_id >= job_id

    def tasks(self, job: J, task_ids: Sequence[int]) -> tuple[list[Task], list[int]]:
        """The tasks of job a grant names, and the ids it names that job does not have."""
        with self._lock:
            if self._tasks[0] != job.job_id:
                self._tasks = (job.job_id, {task.task_id: task for task in job.tasks})
            tasks = self._tasks[1]
        unknown = [i for i in task_ids if i not in tasks]
        return [tasks[i] for i in task_ids if i in tasks], unknown
