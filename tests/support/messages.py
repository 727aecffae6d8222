"""Valid wire messages for the tests: every field has a default, a test names the ones it
cares about (``result(worker="w2", episode_return=1e9)``)."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from common import wire
from common.protocols.chain import Chain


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


def archive_add(run: str, bcs: list[np.ndarray], index: int, **fields: Any) -> wire.ArchiveAdd:
    """The master's add of ``bcs[index]``, stating the archive chain's head over
    ``bcs[:index]``, as the master would (generation and parent 0 unless given)."""
    defaults: dict[str, Any] = {"generation": 0, "parent": 0}
    head = Chain(run, bcs[:index]).head.value
    return wire.ArchiveAdd(
        run=run, index=index, bc=wire.pack_bc(bcs[index]), chain=head, **(defaults | fields)
    )


def archive_head(run: str, bcs: list[np.ndarray]) -> wire.ArchiveHead:
    """The master's ArchiveHead of an archive that holds ``bcs``."""
    head = Chain(run, bcs).head
    return wire.ArchiveHead(run=run, size=head.size, chain=head.value)


def older(message: wire.Message) -> bytes:
    """message as a peer of another nsres version (wire schema v1) sends it."""
    body = msgpack.unpackb(message.to_bytes(), raw=False)
    return msgpack.packb({**body, "v": 1}, use_bin_type=True)
