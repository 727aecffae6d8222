"""The master's BusBackend on a stand-in bus: what its Status says of the run's returns.

No zenoh here: a stand-in bus hands each job's tasks to one worker as soon as it is
published, holding back the last result until the master has published a Status.
"""

from __future__ import annotations

import numpy as np

from common import wire
from common.algorithm.tasks import Phase, Task
from common.config import load_config
from services.master.main import BusBackend, MasterSettings
from tests.support import messages

RUN = "master-status"


def result(job: wire.Job, task: int, episode_return: float) -> wire.Result:
    """Worker w1's result of one task of job."""
    return messages.result_of(job, task, run=RUN, worker="w1", episode_return=episode_return)


class StandInBus:
    """Plays every job's tasks at once (episode returns given per job) and keeps each Status."""

    run, ident = RUN, "master"

    def __init__(self, returns: list[list[float]]) -> None:
        self.returns = returns
        self.statuses: list[wire.Status] = []
        self.backend: BusBackend | None = None
        self.held: list[wire.Result] = []

    def publish_job(self, job: wire.Job) -> None:
        """Claim the whole job as worker w1 (grant after grant: a grant is a part of what is
        left) and submit all but its last result."""
        assert self.backend is not None
        returns = self.returns[job.job_id]
        claim = wire.Claim(run=RUN, worker="w1", job_id=job.job_id, max_tasks=len(job.tasks))
        task_ids: list[int] = []
        while granted := self.backend.on_claim(claim).task_ids:
            task_ids += granted
        results = [result(job, t, returns[t]) for t in task_ids]
        for early in results[:-1]:
            self.backend.on_result(early)
        self.held = results[-1:]

    def publish_status(self, status: wire.Status) -> None:
        """Keep the Status, then let the held result in."""
        self.statuses.append(status)
        assert self.backend is not None
        for late in self.held:
            self.backend.on_result(late)
        self.held = []


def test_status_best_return_is_the_best_of_the_run_so_far() -> None:
    config = load_config(None, {"strategy.noise_table_size": 10_000})
    bus = StandInBus([[9.0, 1.0], [2.0, 3.0, 4.0]])
    settings = MasterSettings(config, progress=False)
    backend = BusBackend(bus, settings, job_id=-1)  # type: ignore[arg-type]
    bus.backend = backend
    backend.on_worker("w1", True)
    theta = np.zeros(4, np.float32)

    def tasks(n: int) -> list[Task]:
        return [Task(i, 10 * i, 1 - 2 * (i % 2), i) for i in range(n)]

    first = backend.evaluate(Phase.TRAIN, 0, 0, theta, tasks(2), 0)
    assert [o.episode_return for o in first] == [9.0, 1.0]
    assert backend.best_return == 9.0
    second = backend.evaluate(Phase.EVAL, 1, 0, theta, tasks(3), 1)
    assert [o.episode_return for o in second] == [2.0, 3.0, 4.0]
    during, ended = bus.statuses[-2:]  # one while the job runs, one as it ends
    assert during.phase is Phase.EVAL and during.last_returns == (2.0, 3.0)
    assert during.best_return == 9.0  # the first job's best, not this job's last returns'
    assert ended.phase is Phase.EVAL and ended.last_returns == (2.0, 3.0, 4.0)
    assert ended.best_return == 9.0

    state = type("Done", (), {"generation": 2, "archive_size": 3, "best_return": 4.0})()
    backend.finish(state)  # type: ignore[arg-type]
    done = bus.statuses[-1]
    assert done.phase is Phase.DONE and done.best_return == 9.0
