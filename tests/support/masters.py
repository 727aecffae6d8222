"""A master of one job in this process, for tests of how workers serve runs.

:class:`JobMaster` serves a run's spec, its current job (an eval-phase job by default: no
archive needed; a train-phase one makes the workers ask the run's archive for each
episode's novelty) and its claims, a task at a time, and keeps every result with the time
it came. With ``endless`` it grants tasks for ever (a rogue that never runs out of work).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from common import wire
from common.algorithm.tasks import Phase
from common.bus import MasterBus
from common.config import Config, load_config
from common.episodes.rollout import Evaluator

CARTPOLE = {"env.id": "CartPole-v1", "strategy.noise_table_size": 100_000}
"""A run whose episodes take milliseconds."""


def cartpole(run: str, seed: int = 0) -> Config:
    """A tiny CartPole config of run id ``run``."""
    return load_config("quickstart", CARTPOLE | {"run.run_id": run, "run.seed": seed})


@dataclass
class JobMaster:
    """The master of one eval job of ``tasks`` tasks on ``session`` (see the module)."""

    session: zenoh.Session
    config: Config
    tasks: int = 12
    endless: bool = False
    """Grant tasks for ever, round and round the job."""
    created: float = field(default_factory=time.time)
    """The spec's time (a rogue says 1e12)."""
    phase: Phase = Phase.EVAL
    """The job's phase (TRAIN: its episodes need the archive's novelty)."""
    results: list[tuple[float, wire.Result]] = field(default_factory=list, init=False)
    """(time.monotonic() when it came, result), in order."""

    def __post_init__(self) -> None:
        from services.master.spec import make_spec

        spec, policy = make_spec(self.config)
        self.spec = wire.Spec(run=spec.run, config=spec.config, num_params=spec.num_params,
                              ref_batch=spec.ref_batch, created=self.created)  # fmt: skip
        theta = policy.initial_theta(self.config.run.seed)
        self.job = wire.Job(
            run=spec.run, job_id=1, generation=0, phase=self.phase, parent=0,
            theta=theta.astype(np.float32), archive_version=0,
            tasks=tuple(wire.Task(i, 0, 0, 1000 + i) for i in range(self.tasks)),
            sigma=self.config.strategy.sigma, timestep_limit=self.config.env.timestep_limit,
        )  # fmt: skip
        self._next, self._lock = 0, threading.Lock()
        self.bus = MasterBus(self.session, spec.run)
        self.bus.serve_spec(lambda: self.spec)
        self.bus.serve_current_job(lambda: self.job)
        self.bus.serve_claims(self._grant)
        self.bus.on_result(self._keep)
        self.bus.declare_alive()

    def _grant(self, claim: wire.Claim) -> wire.Grant:
        with self._lock:
            ids: tuple[int, ...] = ()
            if claim.job_id == self.job.job_id and (self.endless or self._next < self.tasks):
                ids, self._next = (self._next % self.tasks,), self._next + 1
        return wire.Grant(run=self.spec.run, job_id=self.job.job_id, task_ids=ids, lease_s=60.0)

    def _keep(self, result: wire.Result) -> None:
        with self._lock:
            self.results.append((time.monotonic(), result))

    @property
    def done(self) -> bool:
        """Every task of the job has a result."""
        with self._lock:
            return len({r.task_id for _, r in self.results}) == self.tasks

    def alone(self) -> list[tuple[float, int]]:
        """(return, length) of every task, played by an evaluator of the run alone."""
        ref = None if self.spec.ref_batch is None else wire.unpack_array(self.spec.ref_batch)
        evaluator = Evaluator(self.config, ref)
        played = [
            evaluator.evaluate(self.job.theta, task, self.job.sigma) for task in self.job.tasks
        ]
        return [(p.episode_return, p.length) for p in played]

    def close(self) -> None:
        """Leave the bus (the master's token goes)."""
        self.bus.close()
