"""Master: Algorithm 1 over the bus (parent selection, dispatch, collection, update, archive).

The algorithm itself is ``common.algorithm.loop``; this module only supplies a backend that
publishes jobs, leases tasks to the workers that claim them
(``common.protocols.taskboard``), collects results, queries the archive service, and writes
metrics and a checkpoint every generation.

Who is believed.  Tasks go only to workers that hold a liveliness token and have not been
caught lying; a result counts only from the worker that holds the task's lease, on its own
result key, and only if it fits the run (its BC's dtype and shape, its length within the
timestep limit); anything else is dropped and counted before its payload is kept.  With
``run.verify_fraction`` f > 0, a random f of each job's tasks is also played by a second,
different worker and the two results must agree bit for bit; on a mismatch the master
replays the task itself, and a worker whose result differs from the replay loses its
results of that job and gets no more tasks (``verify_mismatches`` counts these events).
"""

from __future__ import annotations

import collections
import logging
import random
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np
import zenoh

from common import wire
from common.algorithm.loop import Outcome, initialise, run_generation
from common.algorithm.noise import NoiseTable
from common.algorithm.strategy import State
from common.algorithm.tasks import Phase, Task
from common.bus import MasterBus, limit_rx, open_session
from common.config import Config, ConfigError
from common.episodes.bc import make_recorder
from common.episodes.envs import Env
from common.episodes.policy import Policy
from common.episodes.rollout import Evaluator, env_from_config, policy_from_config
from common.episodes.setup import initial_thetas, reference_batch
from common.protocols.taskboard import ARBITER, TaskBoard
from common.storage.checkpoint import load_checkpoint, save_checkpoint
from common.storage.runfiles import RunFiles
from services.master.tensorboard import tensorboard_scalars
from services.signals import Shutdown

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

log = logging.getLogger("nsres.master")

T = TypeVar("T")

BACKUP_FACTOR = 4.0
"""A task held this many times the median task time may be copied to an idle worker."""

ARCHIVE_REFUSALS = 5
"""Refusals in a row (other than busy) after which an archive query is a fatal error."""

LOGGED_DROPS = 5
"""Dropped results logged per reason and job; the rest are only counted."""


@dataclass(frozen=True)
class GenerationTimings:
    """Where one generation's wall time went, in seconds (see ``MasterSettings.on_generation``)."""

    generation: int
    wall_s: float
    """From the start of the generation until its metrics and checkpoints are written."""
    waiting_s: float
    """Waiting for the workers' results (the master's replays of checked tasks included)."""
    archive_s: float
    """Novelty queries and archive adds, retries included."""
    update_s: float
    """From the end of the train job to the start of the eval job: the ES update (eq. 3)."""
    checkpoint_s: float
    """Writing the latest (and best) checkpoint."""


@dataclass(frozen=True)
class MasterSettings:
    """How this master runs (the experiment itself is ``config``)."""

    config: Config
    """The resolved experiment config (run.run_id set)."""
    resume: bool = False
    """Continue from runs/<run-id>/checkpoints/latest.pt instead of starting afresh."""
    lease_s: float = 600.0
    """Seconds a worker may hold a task before it is handed to another."""
    retry_s: float = 5.0
    """Timeout of one archive query; queries are retried until the archive answers."""
    progress: bool = True
    """Show a progress bar (when stderr is a terminal)."""
    tensorboard: bool = False
    """Also write every generation's metrics as TensorBoard scalars to runs/<id>/tensorboard/."""
    backup_after_s: float = 10.0
    """Least seconds a task is held before an idle worker may get a second copy of it (the
    bound is also BACKUP_FACTOR × the median task time)."""
    on_generation: Callable[[GenerationTimings], None] | None = None
    """Called after every generation with where its time went (``nsres bench`` uses it)."""


def same_result(a: wire.Result, b: wire.Result) -> bool:
    """Whether two results of one task agree bit for bit (return, length, BC, novelty)."""
    floats = (a.episode_return, a.knn, a.lid), (b.episode_return, b.knn, b.lid)
    if struct.pack("<3d", *floats[0]) != struct.pack("<3d", *floats[1]) or a.length != b.length:
        return False
    if a.bc is None or b.bc is None:
        return a.bc is None and b.bc is None
    x, y = wire.unpack_bc(a.bc), wire.unpack_bc(b.bc)
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def pick_verified(count: int, fraction: float) -> frozenset[int]:
    """A random (unpredictable) fraction of count tasks: f·count of them on average."""
    if fraction <= 0.0 or count == 0:
        return frozenset()
    rng = random.SystemRandom()
    expected = fraction * count
    picked = int(expected) + (rng.random() < expected - int(expected))
    return frozenset(rng.sample(range(count), min(picked, count)))


def bc_form(config: Config, env: Env) -> wire.BcForm:
    """What every BC of this run looks like (dtype, width, most rows), from a reset env."""
    novelty = config.novelty
    recorder = make_recorder(novelty.bc, env, config.env.timestep_limit, novelty.trajectory_points)
    recorder.reset(env, env.reset(0))
    return wire.BcForm.of(recorder.result(), config.env.timestep_limit)


def chunked(items: list[T], nbytes: list[int]) -> Iterator[slice]:
    """Slices of items, each at most MAX_QUERY_BCS long and MAX_INFLATE bytes in all."""
    start, size = 0, 0
    for i, n in enumerate(nbytes):
        if i > start and (i - start >= wire.MAX_QUERY_BCS or size + n > wire.MAX_INFLATE):
            yield slice(start, i)
            start, size = i, 0
        size += n
    if start < len(items):
        yield slice(start, len(items))


class BusBackend:
    """``common.algorithm.Backend`` over Zenoh: workers play, the archive service scores."""

    def __init__(
        self,
        bus: MasterBus,
        settings: MasterSettings,
        job_id: int,
        form: wire.BcForm | None = None,
        replay: Callable[[], Evaluator] | None = None,
    ) -> None:
        self.bus, self.settings, self.config = bus, settings, settings.config
        self.job_id = job_id
        self.form = form
        """The run's BC form; results whose BC does not fit are dropped (None: not checked)."""
        self.board: TaskBoard | None = None
        self.job: wire.Job | None = None
        self.finished = False
        self.dropped = 0
        self.reassigned = 0
        self.mismatches = 0
        """Verification events: a worker's result differed from the master's replay."""
        self.best_return = -np.inf
        """The best episode return of the run's finished jobs (since this master started,
        and at least the checkpoint's best evaluation return when it resumed)."""
        self.workers: set[str] = set()
        self.banned: set[str] = set()
        """Workers caught with a wrong result: they get no more tasks this run."""
        self._replay_factory = replay
        self._evaluator: Evaluator | None = None
        self._durations: collections.deque[float] = collections.deque(maxlen=1000)
        self._drops_logged: collections.Counter[str] = collections.Counter()
        self._orphans_noted = False
        self._lock = threading.Lock()
        self.seconds: collections.defaultdict[str, float] = collections.defaultdict(float)
        """Seconds spent so far waiting for workers ("waiting"), on the archive ("archive")
        and between a train job and the next eval job ("update")."""
        self._train_end: float | None = None

    # --- handlers called from zenoh threads -------------------------------------------
    def eligible(self) -> frozenset[str]:
        """Workers that may take tasks now: alive (a liveliness token) and not banned."""
        with self._lock:
            return frozenset(self.workers - self.banned)

    def on_claim(self, claim: wire.Claim) -> wire.Grant:
        """Lease tasks of the current job to a live, trusted worker (up to its batch)."""
        board = self.board
        if board is not None and claim.job_id != board.job_id:
            # The worker holds another job (stale, or forged): the grant names the current one.
            return self._grant(board.job_id, [])
        alive = self.eligible()
        if board is None or claim.worker not in alive:
            log.debug("no tasks for %s: no liveliness token, or distrusted", claim.worker)
            return self._grant(claim.job_id, [])
        tasks = board.claim(claim.worker, claim.job_id, claim.max_tasks, alive)
        return self._grant(claim.job_id, tasks)

    def _grant(self, job_id: int, tasks: list[int]) -> wire.Grant:
        return wire.Grant(
            run=self.bus.run, job_id=job_id, task_ids=tuple(tasks), lease_s=self.settings.lease_s
        )

    def on_result(self, result: wire.Result) -> None:
        """Keep the first result of each task from the worker holding it; count the rest."""
        board, job = self.board, self.job
        if board is None or job is None:
            self._drop(result, "no-job")
            return
        if result.job_id == job.job_id:
            problem = self.invalid(result, job)
            if problem is not None:
                board.dropped["invalid"] += 1
                self._drop(result, f"invalid: {problem}")
                if result.job_id == board.job_id and board.revoke(result.task_id, result.worker):
                    log.info("task %d goes to another worker", result.task_id)
                return
        verdict = board.submit(result.job_id, result.task_id, result.worker, result)
        if verdict != "accepted":
            self._drop(result, verdict)

    def invalid(self, result: wire.Result, job: wire.Job) -> str | None:
        """Why a result of the current job does not fit the run, or None."""
        if result.generation != job.generation:
            return f"generation {result.generation}, the job's is {job.generation}"
        if result.length > job.timestep_limit:
            return f"length {result.length} > the timestep limit {job.timestep_limit}"
        if self.form is not None:
            try:
                self.form.check(result.bc, "bc")
            except wire.WireError as exc:
                return str(exc)
        return None

    def on_forged(self, result: wire.Result, key: str) -> None:
        """A result published under another worker's key: dropped and counted."""
        self._drop(result, f"sent on {key}")

    def _drop(self, result: wire.Result, reason: str) -> None:
        """Count a dropped result; log the first few of each reason per job."""
        kind = reason.split(":")[0]
        with self._lock:
            self.dropped += 1
            self._drops_logged[kind] += 1
            seen = self._drops_logged[kind]
        if seen <= LOGGED_DROPS:
            more = " (more of these in this job are only counted)" if seen == LOGGED_DROPS else ""
            log.info(
                "dropped result job %d task %d from %s: %s%s",
                result.job_id, result.task_id, result.worker, reason, more,
            )  # fmt: skip

    def on_worker(self, worker: str, alive: bool) -> None:
        """Track workers; hand a departed worker's tasks back to the pool."""
        with self._lock:
            (self.workers.add if alive else self.workers.discard)(worker)
        if not alive and self.board is not None:
            count = self.board.release_worker(worker)
            if count:
                log.info("worker %s left holding %d tasks; they go to others", worker, count)

    def current_job(self) -> wire.Job | wire.Error | None:
        """The job workers should be working on (for late joiners); an Error once over."""
        if self.finished:
            return wire.Error(run=self.bus.run, reason=f"{wire.RUN_OVER}: no more jobs")
        return self.job

    # --- common.algorithm.Backend -----------------------------------------------------
    def evaluate(
        self,
        phase: Phase,
        generation: int,
        parent: int,
        theta: np.ndarray,
        tasks: list[Task],
        archive_version: int,
    ) -> list[Outcome]:
        """Publish a job and block until every task has its (verified) result."""
        if phase == Phase.EVAL and self._train_end is not None:  # the ES update ran since
            self.seconds["update"] += time.perf_counter() - self._train_end
            self._train_end = None
        self.job_id += 1
        board: TaskBoard = TaskBoard(
            self.job_id,
            len(tasks),
            self.settings.lease_s,
            verify=pick_verified(len(tasks), self.config.run.verify_fraction),
            agree=same_result,
            backup_after_s=self._backup_after(),
        )
        self.job = wire.Job(
            run=self.bus.run,
            job_id=self.job_id,
            generation=generation,
            phase=phase,
            parent=parent,
            theta=np.asarray(theta, np.float32),
            archive_version=archive_version,
            tasks=tuple(tasks),
            sigma=self.config.strategy.sigma,
            timestep_limit=self.config.env.timestep_limit,
        )
        self.board = board
        with self._lock:
            self._drops_logged.clear()
        self.bus.publish_job(self.job)
        start = time.perf_counter()
        self._wait(board, phase, generation)
        self.seconds["waiting"] += time.perf_counter() - start
        self.reassigned += board.reassigned
        self._durations.extend(board.durations)
        results = board.ordered_results()
        self.best_return = max([self.best_return, *(r.episode_return for r in results)])
        outcomes = [self._outcome(r, phase) for r in results]
        if phase == Phase.TRAIN:
            self._train_end = time.perf_counter()
        return outcomes

    def _backup_after(self) -> float:
        """Seconds before a held task may be copied: the floor, or 4 × the median task time."""
        typical = sorted(self._durations)[len(self._durations) // 2] if self._durations else 0.0
        return max(self.settings.backup_after_s, BACKUP_FACTOR * typical)

    def _wait(self, board: TaskBoard, phase: Phase, generation: int) -> None:
        """Wait for the job, showing progress (episodes, steps/s, workers, ETA) and status."""
        from tqdm import tqdm

        self._run_start = getattr(self, "_run_start", time.monotonic())
        bar = tqdm(
            total=board.num_tasks,
            desc=f"gen {generation} {phase}",
            unit="ep",
            leave=False,
            dynamic_ncols=True,
            disable=None if self.settings.progress else True,
        )
        start = last_note = time.monotonic()
        next_tick = start
        while not board.wait(0.5):
            self._settle(board)
            if time.monotonic() < next_tick:
                continue  # wait() returns on every result; refresh twice a second at most
            next_tick = time.monotonic() + 0.5
            done, _, _ = board.progress()
            bar.update(done - bar.n)
            steps = sum(r.length for r in board.accepted())
            rate = steps / max(time.monotonic() - start, 1e-9)
            bar.set_postfix_str(f"{rate:,.0f} steps/s, {len(self.workers)} workers", refresh=False)
            self._status(board, phase, generation)
            if not self.workers and time.monotonic() - last_note > 10:
                log.info("waiting for workers (none alive) on run %s", self.bus.run)
                last_note = time.monotonic()
        bar.update(board.num_tasks - bar.n)
        bar.close()

    # --- verification -------------------------------------------------------------------
    def _settle(self, board: TaskBoard) -> None:
        """Replay conflicting tasks, and checks no other worker can take, on the master."""
        for task, outcomes in board.take_conflicts().items():
            self._arbitrate(board, task, outcomes)
        orphans = board.orphans(self.eligible(), self.settings.backup_after_s)
        if orphans and not self._orphans_noted:
            self._orphans_noted = True
            log.warning(
                "verification needs two workers: the master checks what no other worker "
                "takes within %g s itself",
                self.settings.backup_after_s,
            )
        for task in orphans:
            self._arbitrate(board, task, board.outcome_of(task))

    def _arbitrate(self, board: TaskBoard, task: int, outcomes: dict[str, wire.Result]) -> None:
        """The master's own replay decides; workers whose result differs are distrusted."""
        job = self.job
        assert job is not None  # only called while a job runs
        truth = self._replay(job, job.tasks[task])
        board.settle(task, truth)
        workers = sorted(w for w in outcomes if w != ARBITER)
        liars = [w for w in workers if not same_result(outcomes[w], truth)]
        if len(workers) > 1:
            log.warning(
                "verification of job %d task %d: workers %s disagree; the master's replay "
                "(return %r, length %d) sides with %s",
                job.job_id, task, " and ".join(workers), truth.episode_return, truth.length,
                ", ".join(sorted(set(workers) - set(liars))) or "neither",
            )  # fmt: skip
        for worker in liars:
            self._distrust(board, worker, job, task, outcomes[worker])

    def _distrust(
        self, board: TaskBoard, worker: str, job: wire.Job, task: int, wrong: wire.Result
    ) -> None:
        """Drop every result of worker in this job and give it no more tasks."""
        with self._lock:
            self.banned.add(worker)  # first: no new grant between the two steps
        count = board.discard_worker(worker)
        with self._lock:
            self.mismatches += 1
            self.dropped += count
        log.warning(
            "worker %s gave a wrong result for job %d task %d (return %r, length %d): its %d "
            "results of this job are dropped and it gets no more tasks",
            worker, job.job_id, task, wrong.episode_return, wrong.length, count,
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
            scores = self.novelty([played.bc], job.archive_version, [-1])
            knn, lid = float(scores[0][0]), float(scores[1][0])
        return wire.Result(
            run=self.bus.run, worker=self.bus.ident, job_id=job.job_id,
            generation=job.generation, task_id=task.task_id,
            episode_return=played.episode_return, length=played.length,
            bc=wire.pack_bc(played.bc), knn=knn, lid=lid, steps_per_s=0.0,
        )  # fmt: skip

    def _status(self, board: TaskBoard, phase: Phase, generation: int) -> None:
        """Publish progress for ``nsres status`` and the spy."""
        done, _, _ = board.progress()
        returns = [float(r.episode_return) for r in board.accepted()]
        job = self.job
        self.bus.publish_status(
            wire.Status(
                run=self.bus.run,
                generation=generation,
                phase=phase,
                done=done,
                total=board.num_tasks,
                workers=len(self.workers),
                archive_size=job.archive_version if job is not None else 0,
                last_returns=tuple(returns[-wire.MAX_LAST_RETURNS :]),
                best_return=self._best_so_far(returns),
                elapsed_s=time.monotonic() - getattr(self, "_run_start", time.monotonic()),
            )
        )

    def finish(self, state: State) -> None:
        """Tell workers and watchers that the run is over."""
        self.finished = True  # job/current now says so: workers believe a done status
        self.board, self.job = None, None
        self.bus.publish_status(
            wire.Status(
                run=self.bus.run,
                generation=state.generation,
                phase=Phase.DONE,
                done=0,
                total=0,
                workers=len(self.workers),
                archive_size=state.archive_size,
                last_returns=(),
                best_return=self._best_so_far([]),
                elapsed_s=0.0,
            )
        )

    def _best_so_far(self, returns: list[float]) -> float:
        """The best episode return so far: finished jobs' and these; 0 before any."""
        best = max([self.best_return, *returns])
        return float(best) if np.isfinite(best) else 0.0

    def _outcome(self, result: wire.Result, phase: Phase) -> Outcome:
        """The algorithm's view of a result; only evaluation BCs are decoded."""
        bc = wire.unpack_bc(result.bc) if phase != Phase.TRAIN and result.bc is not None else None
        return Outcome(result.episode_return, result.length, bc, result.knn, result.lid)

    def novelty(
        self, bcs: list[np.ndarray], version: int, exclude: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ask the archive service in queries of at most MAX_QUERY_BCS, retrying each."""
        start = time.perf_counter()
        knn: list[np.ndarray] = []
        lid: list[np.ndarray] = []
        for part in chunked(bcs, [np.asarray(b).nbytes for b in bcs]):
            query = wire.NoveltyQuery(
                run=self.bus.run,
                version=version,
                k=self.config.novelty.k,
                bcs=tuple(wire.pack_bc(b) for b in bcs[part]),
                exclude=tuple(exclude[part]),
            )
            ask = partial(self.bus.query_novelty, query, self.settings.retry_s)
            reply = self._retry("novelty query", ask)
            knn.append(np.asarray(reply.knn))
            lid.append(np.asarray(reply.lid))
        self.seconds["archive"] += time.perf_counter() - start
        return np.concatenate(knn), np.concatenate(lid)

    def add_to_archive(self, index: int, bc: np.ndarray, generation: int, parent: int) -> None:
        """Promote a BC; returns once every live archive replica has written it durably."""
        start = time.perf_counter()
        add = wire.ArchiveAdd(
            run=self.bus.run, index=index, bc=wire.pack_bc(bc), generation=generation, parent=parent
        )
        self._retry("archive add", lambda: self.bus.add_to_archive(add, self.settings.retry_s))
        self.seconds["archive"] += time.perf_counter() - start

    def _retry(self, what: str, call: Callable[[], T | wire.Error | None]) -> T:
        """Call until it returns a reply, backing off while the archive is away or busy.

        A refusal other than busy is retried too (one message cannot end the run), but
        ARCHIVE_REFUSALS of them in a row mean the archive cannot serve this run.
        """
        refusals, attempt = 0, 0
        while True:
            reply = call()
            if reply is not None and not isinstance(reply, wire.Error):
                return reply
            attempt += 1
            if reply is None:
                log.warning(
                    "%s: no answer from the archive of run %s (from every live replica, for"
                    " an add); retrying", what, self.bus.run,
                )  # fmt: skip
            elif reply.reason.startswith(wire.BUSY):
                log.info("%s: the archive is busy; retrying", what)
            else:
                refusals += 1
                if refusals >= ARCHIVE_REFUSALS:
                    raise RuntimeError(f"archive refused {what} {refusals} times: {reply.reason}")
                log.warning("archive refused %s (%s); retrying", what, reply.reason)
            time.sleep(min(0.05 * 2**attempt, 2.0))


def make_spec(config: Config, env: Env | None = None) -> tuple[wire.Spec, Policy]:
    """The experiment spec workers need (config, θ length, reference batch)."""
    env = env or env_from_config(config)
    ref = reference_batch(config, env)
    policy = policy_from_config(config, env, ref)
    spec = wire.Spec(
        run=config.run.run_id,
        config=config.to_dict(),
        num_params=policy.num_params,
        ref_batch=None if ref is None else wire.pack_array(ref, compress=True),
        created=time.time(),
    )
    return spec, policy


def _start_state(
    settings: MasterSettings, files: RunFiles, backend: BusBackend, policy: Policy
) -> State:
    """A fresh initialised state, or the checkpoint's when resuming."""
    config = settings.config
    if settings.resume and files.latest.exists():
        state, extra = load_checkpoint(files.latest)
        backend.job_id = int(extra.get("job_id", backend.job_id))
        files.truncate_metrics(state.generation)
        log.info("resumed run %s at generation %d", config.run.run_id, state.generation)
        return state
    if settings.resume:  # a sweep or compose resumes a run that never checkpointed so
        log.warning("--resume: no checkpoint at %s; starting run %s at generation 0",
                    files.latest, config.run.run_id)  # fmt: skip
    return initialise(config, backend, initial_thetas(config, policy))


def _summary(metrics: dict) -> str:
    """One line per generation: best and mean return, eval return, KNN, LID, archive size."""
    steps_per_s = metrics["timesteps"] / max(metrics["wall_s"], 1e-9)
    return (
        "gen {generation:>3} parent {parent} | return max {return_max:.1f} mean {return_mean:.1f}"
        " | eval {eval_return:.1f} (best {best_eval_return:.1f}) | knn {knn_mean:.3g}"
        " lid {lid_mean:.3g} | archive {archive_size} | {episodes} ep {timesteps} steps"
        " {steps_per_s:,.0f} steps/s | {wall_s:.1f}s"
    ).format(**metrics, steps_per_s=steps_per_s)


TENSORBOARD_FIX = "pip install 'nsres[tensorboard]' (or: pip install tensorboard==2.21.0)"


def require_tensorboard() -> None:
    """Fail at start, naming the fix, when TensorBoard output is asked for but not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        raise ConfigError(
            f"--tensorboard needs the tensorboard package: {TENSORBOARD_FIX}"
        ) from None


def _tensorboard(
    settings: MasterSettings, files: RunFiles, generation: int
) -> SummaryWriter | None:
    """A SummaryWriter on runs/<id>/tensorboard/, or None; redone generations are purged."""
    if not settings.tensorboard:
        return None
    require_tensorboard()
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(files.root / "tensorboard"), purge_step=generation or None)


def run_master(bus: MasterBus, settings: MasterSettings) -> State:
    """Serve the spec, then run every generation of Algorithm 1; returns the final state."""
    config = settings.config
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    files.create(config)
    env = env_from_config(config)
    spec, policy = make_spec(config, env)
    form = bc_form(config, env)
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    ref = None if spec.ref_batch is None else wire.unpack_array(spec.ref_batch)
    backend = BusBackend(bus, settings, -1, form, lambda: Evaluator(config, ref, noise))
    bus.serve_spec(lambda: spec)
    bus.put_spec(spec)
    bus.serve_current_job(backend.current_job)
    bus.serve_claims(backend.on_claim)
    bus.on_result(backend.on_result, result_bytes(form), backend.on_forged)
    bus.watch_workers(lambda w: backend.on_worker(w, True), lambda w: backend.on_worker(w, False))
    bus.declare_alive()
    state = _start_state(settings, files, backend, policy)
    backend.best_return = max(backend.best_return, state.best_return)
    writer = _tensorboard(settings, files, state.generation)
    dropped, reassigned, mismatches = 0, 0, 0  # from the start: the first row includes init
    while state.generation < config.run.generations:
        start, spent = time.perf_counter(), dict(backend.seconds)
        state, metrics = run_generation(config, state, backend, noise)
        metrics |= {
            "dropped_results": backend.dropped - dropped,
            "reassigned_tasks": backend.reassigned - reassigned,
            "verify_mismatches": backend.mismatches - mismatches,
        }
        dropped, reassigned = backend.dropped, backend.reassigned
        mismatches = backend.mismatches
        files.append_metrics(metrics)
        checkpoint_s = _save_checkpoints(files, state, metrics, backend.job_id, config.run.run_id)
        log.info("%s", _summary(metrics))
        if writer is not None:
            for tag, value in tensorboard_scalars(metrics).items():
                writer.add_scalar(tag, value, metrics["generation"])
            writer.flush()
        if settings.on_generation is not None:
            settings.on_generation(
                GenerationTimings(
                    generation=int(metrics["generation"]),
                    wall_s=time.perf_counter() - start,
                    waiting_s=backend.seconds["waiting"] - spent.get("waiting", 0.0),
                    archive_s=backend.seconds["archive"] - spent.get("archive", 0.0),
                    update_s=backend.seconds["update"] - spent.get("update", 0.0),
                    checkpoint_s=checkpoint_s,
                )
            )
    if writer is not None:
        writer.close()
    backend.finish(state)
    return state


def _save_checkpoints(files: RunFiles, state: State, metrics: dict, job_id: int, run: str) -> float:
    """Write the latest checkpoint, and the best when this evaluation is the best; seconds."""
    start = time.perf_counter()
    save_checkpoint(files.latest, state, {"job_id": job_id, "run": run})
    if metrics["eval_return"] >= state.best_return or not files.best.exists():
        extra = {
            "job_id": job_id,
            "parent": metrics["parent"],
            "eval_return": metrics["eval_return"],
        }
        save_checkpoint(files.best, state, extra)
    return time.perf_counter() - start


def check_run_folder(config: Config, resume: bool) -> None:
    """Refuse to start a fresh run on top of another one's metrics and checkpoints."""
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    if not resume and files.holds_run():
        raise ConfigError(
            f"run.run_id {config.run.run_id!r}: {files.root} already holds a run; "
            "pass --resume to continue it, or choose another --run-id"
        )


def result_bytes(form: wire.BcForm) -> int:
    """The most bytes a valid Result of a run with this BC form can take."""
    return form.max_packed_bytes() + 4096


def main(conf: zenoh.Config, settings: MasterSettings) -> State:
    """Open a session and run the master until the last generation."""
    check_run_folder(settings.config, settings.resume)
    config = settings.config
    # The master receives results, claims and archive replies only: zenoh drops anything
    # bigger before reassembling it, so a forged huge payload never takes its memory.
    limit = limit_rx(conf, max(2**20, 4 * result_bytes(bc_form(config, env_from_config(config)))))
    log.debug("messages above %d bytes are dropped on arrival", limit)

    def interrupt() -> None:
        raise KeyboardInterrupt  # unwinds the generation loop; the session closes below

    shutdown = Shutdown("master", interrupt).install()
    with open_session(conf, "master") as session:
        shutdown.opened()
        bus = MasterBus(session, settings.config.run.run_id)
        try:
            return run_master(bus, settings)
        finally:
            # Close the session before undeclaring, as the archive does (see there: with
            # eclipse-zenoh 1.10.2 an undeclared queryable whose session then closed could
            # keep the router routing queries to it), so that a sweep's next discovery
            # (nsres/*/spec) cannot wait on this master's queryables.
            session.close()
            bus.close()
