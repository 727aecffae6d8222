"""Valid wire messages for the tests: every field has a default, a test names the ones it
cares about (``result(worker="w2", episode_return=1e9)``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from common import wire


def result(**fields: Any) -> wire.Result:
    """A valid Result: task 0 of job 0, generation 0, of worker w1 in run "run", with a
    return of 1, one step, no BC and zero novelty; keyword arguments replace fields."""
    defaults: dict[str, Any] = {
        "run": "run",
        "worker": "w1",
        "job_id": 0,
        "generation": 0,
        "task_id": 0,
        "episode_return": 1.0,
        "length": 1,
        "bc": None,
        "knn": 0.0,
        "lid": 0.0,
    }
    return wire.Result(**(defaults | fields))


def result_of(job: wire.Job, task_id: int, **fields: Any) -> wire.Result:
    """A valid Result of one task of ``job`` (its run, job id and generation)."""
    return result(
        **({"run": job.run, "job_id": job.job_id, "generation": job.generation} | fields),
        task_id=task_id,
    )


def job(**fields: Any) -> wire.Job:
    """A valid Job: job 0 of generation 0 of run "run", a training job of parent 0 with a
    zero θ of 4 parameters and one task; keyword arguments replace fields."""
    defaults: dict[str, Any] = {
        "run": "run",
        "job_id": 0,
        "generation": 0,
        "phase": "train",
        "parent": 0,
        "theta": np.zeros(4, np.float32),
        "archive_version": 0,
        "tasks": [wire.Task(0, 0, 1, 0)],
        "sigma": 0.02,
        "timestep_limit": 10,
    }
    return wire.Job(**(defaults | fields))
