"""A following worker's run bookkeeping, without processes: when it is done with a run,
against stand-in buses (a master that left, an archive that never answers...)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from common import wire
from common.algorithm.tasks import Phase
from common.config import load_config
from common.protocols.following import RunEnd
from services import cli
from services.master.main import make_spec
from services.worker.loop import Worker, WorkerSettings

pytestmark = pytest.mark.usefixtures("no_nsres_environment")


def test_keep_alive_is_the_old_name_of_follow() -> None:
    parser = cli.build_parser("worker")
    assert parser.parse_args(["worker", "--keep-alive"]).follow is True
    assert parser.parse_args(["worker", "--follow"]).follow is True
    assert parser.parse_args(["worker"]).follow is False


@pytest.fixture
def worker() -> Worker:
    """A following worker of a tiny CartPole run, with no bus (only its bookkeeping runs)."""
    config = load_config("quickstart", {"env.id": "CartPole-v1", "run.run_id": "r"})
    spec, _ = make_spec(config)
    return Worker(None, spec, WorkerSettings(follow=True))  # type: ignore[arg-type]


def test_a_following_worker_leaves_its_run_when_its_last_master_goes(worker: Worker) -> None:
    worker.on_master("m1", True)
    worker.on_master("m2", True)  # a restarted master may come before the old one goes
    worker.on_master("m1", False)
    assert worker.watch.end() is None
    worker.on_master("m2", False)
    assert worker.watch.end() == RunEnd.MASTER_LEFT
    worker.on_status(DONE)  # a done status, then the master left: the run is over
    assert worker.watch.end() == RunEnd.DONE
    worker.stop()
    assert worker.watch.end() == RunEnd.STOPPED


class GoneArchive:
    """A bus whose archive never answers; the run's last master leaves at the first query."""

    run = "r"

    def __init__(self, worker: Worker) -> None:
        self.worker, self.queries = worker, 0

    def query_novelty(self, _query: object, _timeout: float, _cancel: object = None) -> None:
        self.queries += 1
        self.worker.on_master("m", False)
        if self.queries >= 3:
            self.worker.stop()  # the test's way out of a worker that would retry for ever


def test_a_following_worker_gives_up_a_novelty_query_once_its_master_left(worker) -> None:
    bus = worker.bus = GoneArchive(worker)
    worker.on_master("m", True)
    job = SimpleNamespace(archive_version=0)
    result = SimpleNamespace(bc=np.zeros(4, dtype=np.float32))
    assert worker._novelty(job, result) is None  # not retried for ever against no archive
    assert bus.queries == 1


class LastSecond:
    """A bus of a run joined in its master's last second: the master is gone, unreachable."""

    run = "r"

    def __init__(self) -> None:
        self.asked: list[str] = []

    def master_reachable(self, _timeout: float) -> bool:
        self.asked.append("reachable")
        return False

    def current_job(self, _timeout: float) -> None:
        self.asked.append("fetch")

    def claim(self, *_args: object, **_kwargs: object) -> None:
        self.asked.append("claim")


def test_a_following_worker_leaves_a_run_whose_master_is_already_gone(worker: Worker) -> None:
    bus = worker.bus = LastSecond()  # type: ignore[assignment]
    assert worker.run() == RunEnd.MASTER_LEFT  # was: fetched the job again and again, for ever
    assert bus.asked == ["reachable"]


class QuietMaster:
    """A bus whose master holds every claim unanswered until the claim is cancelled; as it
    holds the first one, the master says the run is done and then leaves."""

    run = "r"

    def __init__(self, worker: Worker, leaves: bool) -> None:
        self.worker, self.leaves = worker, leaves
        self.cancelled, self.claims = threading.Event(), 0

    def claim(self, _job_id: int, _batch: int, cancel: zenoh.CancellationToken) -> None:
        self.claims += 1
        threading.Timer(0.05, self.end).start()
        for _ in range(10 if self.claims == 1 else 0):  # the first one waits 1 s
            if cancel.is_cancelled:
                self.cancelled.set()
                return
            time.sleep(0.1)

    def end(self) -> None:
        self.worker.on_status(DONE)  # the master's last word, or a forged one
        if self.leaves:
            self.worker.on_master("m", False)

    def master_reachable(self, _timeout: float) -> bool:
        return True

    def current_job(self, _timeout: float) -> None:
        return None

    def master_says_done(self, _timeout: float, _cancel: object = None) -> bool:
        if not self.leaves:
            self.worker.stop()  # the test's way out: the master still serves a job
        return self.leaves


DONE = SimpleNamespace(phase=Phase.DONE)


def test_the_masters_leave_ends_the_claim_in_flight(worker: Worker) -> None:
    bus = worker.bus = QuietMaster(worker, leaves=True)  # type: ignore[assignment]
    worker.on_master("m", True)
    worker.held.job = SimpleNamespace(job_id=3)  # type: ignore[assignment]
    assert worker.run() == RunEnd.DONE
    assert bus.cancelled.is_set()  # the claim stopped waiting: no 5 s lost at each run's end


def test_a_done_status_alone_does_not_end_the_claim_in_flight(worker: Worker) -> None:
    """A forged done status must not make a worker drop a grant the master may have sent."""
    bus = worker.bus = QuietMaster(worker, leaves=False)  # type: ignore[assignment]
    worker.on_master("m", True)
    worker.held.job = SimpleNamespace(job_id=3)  # type: ignore[assignment]
    assert worker.run() == RunEnd.STOPPED
    assert not bus.cancelled.is_set() and bus.claims == 1


class SilentEnd:
    """A bus of a run whose master said done, then left without confirming it."""

    run = "r"

    def __init__(self, worker: Worker) -> None:
        self.worker, self.claims = worker, 0

    def master_reachable(self, _timeout: float) -> bool:
        return True  # a route to a master that has gone can linger

    def current_job(self, _timeout: float) -> None:
        return None

    def master_says_done(self, _timeout: float, _cancel: object = None) -> None:
        self.worker.on_master("m", False)  # its liveliness token goes while we ask
        return None  # and nobody answers

    def claim(self, *_args: object, **_kwargs: object) -> None:
        self.claims += 1


def test_a_worker_told_done_sends_no_claim_to_a_master_that_does_not_answer(worker) -> None:
    bus = worker.bus = SilentEnd(worker)
    worker.on_master("m", True)
    worker.held.job = SimpleNamespace(job_id=3)
    worker.on_status(DONE)
    assert worker.run() == RunEnd.DONE
    assert bus.claims == 0  # was: one more claim, unanswered for its 5 s timeout


class Archive:
    """A bus whose archive answers (or not) every novelty query; it counts them."""

    run = "r"

    def __init__(self, answers: bool) -> None:
        self.answers, self.queries = answers, 0

    def query_novelty(self, _query: object, _timeout: float, _cancel: object) -> object:
        self.queries += 1
        if not self.answers:
            return None
        return wire.NoveltyReply(run="r", version=0, knn=np.array([2.5]), lid=np.array([0.5]))


@pytest.mark.parametrize("answers", [True, False])
def test_a_worker_stopped_during_its_episode_asks_the_archive_once(worker, answers) -> None:
    bus = worker.bus = Archive(answers)
    job = SimpleNamespace(archive_version=0)
    result = SimpleNamespace(bc=np.zeros(4, dtype=np.float32))
    worker.stop()  # SIGTERM came while the episode was played
    assert worker._novelty(job, result) == ((2.5, 0.5) if answers else None)
    assert bus.queries == 1  # the finished episode counts if it can; no retries once stopped


class PooledRun:
    """A bus whose master grants one batch of three train tasks, and whose archive answers
    no novelty query until ``back`` is set; it keeps what was published."""

    run, worker_id = "r", "w1"

    def __init__(self, job: wire.Job) -> None:
        self.job, self.back, self.claims, self.queries = job, False, 0, 0
        self.published: list[wire.Result] = []

    def claim(self, job_id: int, _batch: int, cancel: object = None) -> wire.Grant:
        self.claims += 1
        ids = (0, 1, 2) if self.claims == 1 else ()
        return wire.Grant(run="r", job_id=job_id, task_ids=ids, lease_s=60.0)

    def query_novelty(self, query: wire.NoveltyQuery, _timeout: float, _cancel: object) -> object:
        self.queries += 1
        if not self.back:
            return None
        return wire.NoveltyReply(run="r", version=0, knn=np.array([1.0]), lid=np.array([2.0]))

    def publish_result(self, result: wire.Result) -> None:
        self.published.append(result)


def test_a_pooled_worker_gives_the_archives_waits_back_and_plays_on_where_it_was() -> None:
    """Each turn asks the archive once and returns; the episode played is kept (not played
    again), and the grant's other tasks follow once the archive is back."""
    config = load_config("quickstart", {"env.id": "CartPole-v1", "run.run_id": "r"})
    spec, policy = make_spec(config)
    worker = Worker(None, spec, WorkerSettings(follow=True), pooled=True)  # type: ignore[arg-type]
    theta = policy.initial_theta(0).astype(np.float32)
    job = wire.Job(
        run="r", job_id=1, generation=0, phase=Phase.TRAIN, parent=0, theta=theta,
        archive_version=0, tasks=tuple(wire.Task(i, 7 * i, 1, 100 + i) for i in range(3)),
        sigma=config.strategy.sigma, timestep_limit=config.env.timestep_limit,
    )  # fmt: skip
    bus = worker.bus = PooledRun(job)  # type: ignore[assignment]
    worker.on_master("m", True)
    worker.held.offer(job)
    worker._fetch_next = False
    played: list[int] = []
    evaluate = worker.evaluator.evaluate

    def counted(theta: np.ndarray, task: wire.Task, sigma: float, limit: int | None = None):
        played.append(task.task_id)
        return evaluate(theta, task, sigma, limit)

    worker.evaluator.evaluate = counted  # type: ignore[method-assign]
    waits = [worker.step() for _ in range(3)]
    assert all(0 < wait <= 2.0 for wait in waits) and waits == sorted(waits)  # backing off
    assert bus.queries == 3 and played == [0] and bus.published == []
    bus.back = True
    assert worker.step() == 0.0
    assert played == [0, 1, 2] and [r.task_id for r in bus.published] == [0, 1, 2]
    assert bus.claims == 1 and {(r.knn, r.lid) for r in bus.published} == {(1.0, 2.0)}


class LeavesAfterOne(PooledRun):
    """A master that grants three eval tasks and leaves (a crash) as the first result comes."""

    def __init__(self, job: wire.Job, worker: Worker) -> None:
        super().__init__(job)
        self.worker = worker

    def publish_result(self, result: wire.Result) -> None:
        super().publish_result(result)
        self.worker.on_master("m", False)


@pytest.mark.parametrize("pooled", [False, True])
def test_a_worker_plays_no_more_of_its_grant_once_its_run_ended(pooled: bool) -> None:
    """Was: it played the grant's other episodes for a master that had gone (time a pool's
    other runs waited for)."""
    config = load_config("quickstart", {"env.id": "CartPole-v1", "run.run_id": "r"})
    spec, policy = make_spec(config)
    worker = Worker(None, spec, WorkerSettings(follow=True), pooled=pooled)  # type: ignore[arg-type]
    job = wire.Job(
        run="r", job_id=1, generation=0, phase=Phase.EVAL, parent=0,
        theta=policy.initial_theta(0).astype(np.float32), archive_version=0,
        tasks=tuple(wire.Task(i, 0, 0, 100 + i) for i in range(3)),
        sigma=config.strategy.sigma, timestep_limit=config.env.timestep_limit,
    )  # fmt: skip
    bus = worker.bus = LeavesAfterOne(job, worker)  # type: ignore[assignment]
    worker.on_master("m", True)
    worker.held.offer(job)
    worker._fetch_next = False
    worker.step()
    assert worker.watch.end() == RunEnd.MASTER_LEFT
    assert [r.task_id for r in bus.published] == [0] and worker.episodes == 1
