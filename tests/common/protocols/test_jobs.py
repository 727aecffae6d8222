"""The job a worker holds: newest wins, the master's word wins, misfits are refused."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from common.algorithm.tasks import Task
from common.protocols.jobs import HeldJob


def job(job_id: int, params: int = 4, limit: int = 100, tasks: int = 3) -> SimpleNamespace:
    """A job of job_id with a θ of params entries and task ids 0..tasks-1."""
    return SimpleNamespace(
        job_id=job_id,
        theta=np.zeros(params, dtype=np.float32),
        timestep_limit=limit,
        tasks=tuple(Task(i, 10 * i, 1, i) for i in range(tasks)),
    )


def held() -> HeldJob:
    """What a worker of a run with a 4-parameter θ and at most 100 steps holds."""
    return HeldJob(num_params=4, timestep_limit=100)


def test_a_job_that_does_not_fit_the_run_is_refused_with_its_reason() -> None:
    jobs = held()
    assert jobs.unfit(job(1)) is None
    assert jobs.unfit(job(1, limit=100)) is None
    assert jobs.unfit(job(2, params=5)) == "job 2: θ has 5 params, expected 4"
    assert jobs.unfit(job(3, limit=101)) == "job 3: timestep limit 101 > the run's 100"


def test_a_published_job_replaces_the_one_held_only_if_newer() -> None:
    jobs = held()
    assert jobs.job is None and not jobs.holds(0)
    first, second = job(1), job(2)
    assert jobs.offer(first) is True  # the loop wakes for it
    assert jobs.offer(second) is True and jobs.job is second
    assert jobs.offer(job(1)) is False and jobs.job is second  # a late publication
    assert jobs.offer(job(2)) is False and jobs.job is second  # a replay
    assert jobs.holds(1) and jobs.holds(2) and not jobs.holds(3)


def test_the_masters_own_answer_is_held_whatever_its_id() -> None:
    jobs = held()
    forged, current = job(10**6), job(3)
    jobs.offer(forged)  # a forged publication with a higher id
    assert jobs.offer(current, adopt=True) is False  # asked for: no wake
    assert jobs.job is current
    newer = job(4)
    assert jobs.offer(newer, adopt=True) is False and jobs.job is newer


def test_a_grant_gives_the_jobs_tasks_and_names_the_ids_it_does_not_have() -> None:
    jobs = held()
    three = job(1)
    tasks, unknown = jobs.tasks(three, (2, 1000000, 0))
    assert tasks == [three.tasks[2], three.tasks[0]] and unknown == [1000000]
    five = job(2, tasks=5)  # the tasks follow the job the grant names
    tasks, unknown = jobs.tasks(five, (4,))
    assert tasks == [five.tasks[4]] and unknown == []
    assert jobs.tasks(three, (4,)) == ([], [4])
