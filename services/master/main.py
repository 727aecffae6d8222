"""Master: Algorithm 1 over the bus (parent selection, dispatch, collection, update, archive).

The algorithm itself is ``common.algorithm``; this module only supplies a backend that
publishes jobs, leases tasks to the workers that claim them (``common.taskboard``), collects
results, queries the archive service, and writes metrics and a checkpoint every generation.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from common import wire
from common.algorithm import Outcome, initialise, run_generation
from common.analysis import tensorboard_scalars
from common.bus import MasterBus, open_session
from common.checkpoint import load_checkpoint, save_checkpoint
from common.config import Config, ConfigError
from common.experiment import initial_thetas, reference_batch
from common.noise import NoiseTable
from common.policy import Policy
from common.rollout import Task, env_from_config, policy_from_config
from common.runfiles import RunFiles
from common.strategy import State
from common.taskboard import TaskBoard
from services.signals import Shutdown

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

log = logging.getLogger("nsres.master")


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


class BusBackend:
    """``common.algorithm.Backend`` over Zenoh: workers play, the archive service scores."""

    def __init__(self, bus: MasterBus, settings: MasterSettings, job_id: int) -> None:
        self.bus, self.settings, self.config = bus, settings, settings.config
        self.job_id = job_id
        self.board: TaskBoard | None = None
        self.job: wire.Job | None = None
        self.dropped = 0
        self.reassigned = 0
        self.workers: set[str] = set()
        self._lock = threading.Lock()

    # --- handlers called from zenoh threads -------------------------------------------
    def on_claim(self, claim: wire.Claim) -> wire.Grant:
        """Lease tasks of the current job to a worker."""
        board = self.board
        if board is not None and claim.job_id != board.job_id:
            # The worker holds another job (stale, or forged): the grant names the current one.
            return wire.Grant(
                run=self.bus.run, job_id=board.job_id, task_ids=[], lease_s=self.settings.lease_s
            )
        tasks = board.claim(claim.worker, claim.job_id, claim.max_tasks) if board else []
        return wire.Grant(
            run=self.bus.run, job_id=claim.job_id, task_ids=tasks, lease_s=self.settings.lease_s
        )

    def on_result(self, result: wire.Result) -> None:
        """Keep the first result of each task of the current job; count the rest."""
        board = self.board
        if board is None:
            self.dropped += 1
            return
        verdict = board.submit(result.job_id, result.task_id, result)
        if verdict != "accepted":
            self.dropped += 1
            log.info(
                "dropped result job %d task %d from %s: %s",
                result.job_id,
                result.task_id,
                result.worker,
                verdict,
            )

    def on_worker(self, worker: str, alive: bool) -> None:
        """Track workers; hand a departed worker's tasks back to the pool."""
        with self._lock:
            (self.workers.add if alive else self.workers.discard)(worker)
        if not alive and self.board is not None:
            count = self.board.release_worker(worker)
            if count:
                log.info("worker %s left holding %d tasks; they go to others", worker, count)

    def current_job(self) -> wire.Job | None:
        """The job workers should be working on (for late joiners)."""
        return self.job

    # --- common.algorithm.Backend -----------------------------------------------------
    def evaluate(
        self,
        phase: str,
        generation: int,
        parent: int,
        theta: np.ndarray,
        tasks: list[Task],
        archive_version: int,
    ) -> list[Outcome]:
        """Publish a job and block until every task has exactly one result."""
        self.job_id += 1
        board: TaskBoard = TaskBoard(self.job_id, len(tasks), self.settings.lease_s)
        self.job = wire.Job(
            run=self.bus.run,
            job_id=self.job_id,
            generation=generation,
            phase=phase,
            parent=parent,
            theta=np.asarray(theta, np.float32),
            archive_version=archive_version,
            tasks=[wire.Task(t.task_id, t.noise_index, t.sign, t.episode_seed) for t in tasks],
            sigma=self.config.strategy.sigma,
            timestep_limit=self.config.env.timestep_limit,
        )
        self.board = board
        self.bus.publish_job(self.job)
        self._wait(board, phase, generation)
        self.reassigned += board.reassigned
        return [self._outcome(r, phase) for r in board.ordered_results()]

    def _wait(self, board: TaskBoard, phase: str, generation: int) -> None:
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
            if time.monotonic() < next_tick:
                continue  # wait() returns on every result; refresh twice a second at most
            next_tick = time.monotonic() + 0.5
            done, _, _ = board.progress()
            bar.update(done - bar.n)
            steps = sum(r.length for r in list(board.results.values()))
            rate = steps / max(time.monotonic() - start, 1e-9)
            bar.set_postfix_str(f"{rate:,.0f} steps/s, {len(self.workers)} workers", refresh=False)
            self._status(board, phase, generation)
            if not self.workers and time.monotonic() - last_note > 10:
                log.info("waiting for workers (none alive) on run %s", self.bus.run)
                last_note = time.monotonic()
        bar.update(board.num_tasks - bar.n)
        bar.close()

    def _status(self, board: TaskBoard, phase: str, generation: int) -> None:
        """Publish progress for ``nsres status`` and the spy."""
        done, _, _ = board.progress()
        returns = [float(r.episode_return) for r in list(board.results.values())[-64:]]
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
                last_returns=returns,
                best_return=max(returns, default=0.0),
                elapsed_s=time.monotonic() - getattr(self, "_run_start", time.monotonic()),
            )
        )

    def finish(self, state: State) -> None:
        """Tell workers and watchers that the run is over."""
        self.board = None
        self.bus.publish_status(
            wire.Status(
                run=self.bus.run,
                generation=state.generation,
                phase="done",
                done=0,
                total=0,
                workers=len(self.workers),
                archive_size=state.archive_size,
                last_returns=[],
                best_return=float(state.best_return) if np.isfinite(state.best_return) else 0.0,
                elapsed_s=0.0,
            )
        )

    def _outcome(self, result: wire.Result, phase: str) -> Outcome:
        """The algorithm's view of a result; only evaluation BCs are decoded."""
        bc = wire.unpack_bc(result.bc) if phase != "train" and result.bc is not None else None
        return Outcome(result.episode_return, result.length, bc, result.knn, result.lid)

    def novelty(
        self, bcs: list[np.ndarray], version: int, exclude: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ask the archive service, retrying until it answers."""
        query = wire.NoveltyQuery(
            run=self.bus.run,
            version=version,
            k=self.config.novelty.k,
            bcs=[wire.pack_bc(b) for b in bcs],
            exclude=list(exclude),
        )
        reply = self._retry(
            "novelty query", lambda: self.bus.query_novelty(query, self.settings.retry_s)
        )
        return np.asarray(reply.knn), np.asarray(reply.lid)

    def add_to_archive(self, index: int, bc: np.ndarray, generation: int, parent: int) -> None:
        """Promote a BC; returns once the archive has written it durably."""
        add = wire.ArchiveAdd(
            run=self.bus.run, index=index, bc=wire.pack_bc(bc), generation=generation, parent=parent
        )
        self._retry("archive add", lambda: self.bus.add_to_archive(add, self.settings.retry_s))

    def _retry(self, what: str, call):
        """Call until it returns a reply, logging while the archive is away."""
        while True:
            reply = call()
            if isinstance(reply, wire.Error):
                raise RuntimeError(f"archive refused {what}: {reply.reason}")
            if reply is not None:
                return reply
            log.warning("%s: no answer from the archive of run %s; retrying", what, self.bus.run)


def make_spec(config: Config) -> tuple[wire.Spec, Policy]:
    """The experiment spec workers need (config, θ length, reference batch)."""
    env = env_from_config(config)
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
    spec, policy = make_spec(config)
    backend = BusBackend(bus, settings, job_id=-1)
    bus.serve_spec(lambda: spec)
    bus.put_spec(spec)
    bus.serve_current_job(backend.current_job)
    bus.serve_claims(backend.on_claim)
    bus.on_result(backend.on_result)
    bus.watch_workers(lambda w: backend.on_worker(w, True), lambda w: backend.on_worker(w, False))
    bus.declare_alive()
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    state = _start_state(settings, files, backend, policy)
    writer = _tensorboard(settings, files, state.generation)
    dropped, reassigned = 0, 0  # counted from the start, so the first row includes init
    while state.generation < config.run.generations:
        state, metrics = run_generation(config, state, backend, noise)
        metrics |= {
            "dropped_results": backend.dropped - dropped,
            "reassigned_tasks": backend.reassigned - reassigned,
        }
        dropped, reassigned = backend.dropped, backend.reassigned
        files.append_metrics(metrics)
        save_checkpoint(files.latest, state, {"job_id": backend.job_id, "run": config.run.run_id})
        if metrics["eval_return"] >= state.best_return or not files.best.exists():
            extra = {
                "job_id": backend.job_id,
                "parent": metrics["parent"],
                "eval_return": metrics["eval_return"],
            }
            save_checkpoint(files.best, state, extra)
        log.info("%s", _summary(metrics))
        if writer is not None:
            for tag, value in tensorboard_scalars(metrics).items():
                writer.add_scalar(tag, value, metrics["generation"])
            writer.flush()
    if writer is not None:
        writer.close()
    backend.finish(state)
    return state


def check_run_folder(config: Config, resume: bool) -> None:
    """Refuse to start a fresh run on top of another one's metrics and checkpoints."""
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    if not resume and files.holds_run():
        raise ConfigError(
            f"run.run_id {config.run.run_id!r}: {files.root} already holds a run; "
            "pass --resume to continue it, or choose another --run-id"
        )


def main(conf: zenoh.Config, settings: MasterSettings) -> State:
    """Open a session and run the master until the last generation."""
    check_run_folder(settings.config, settings.resume)

    def interrupt() -> None:
        raise KeyboardInterrupt  # unwinds the generation loop; the session closes below

    shutdown = Shutdown("master", interrupt).install()
    with open_session(conf, "master") as session:
        shutdown.opened()
        bus = MasterBus(session, settings.config.run.run_id)
        try:
            return run_master(bus, settings)
        finally:
            bus.close()
