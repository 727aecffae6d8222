"""``nsres bench``: the project's performance goals, each measured beside its reference.

Every figure is measured in this run on this machine, ours and the reference side by side:

- ``worker_vs_emulator``, ``worker_vs_naive``: agent steps per CPU-second of the full worker
  path (``Evaluator.evaluate``: per-episode θ load and VBN statistics, preprocessing, the
  certified fast forward pass, RAM capture, BC) against ALE alone (same game and frame
  skip, random actions) and against the naive loop (gymnasium AtariPreprocessing +
  FrameStackObservation, one torch forward pass of the same network per step). They run
  in interleaved blocks, so a busy machine slows them alike, beside two parts of the
  worker path timed alone (its env with the preprocessing; its forward pass on recorded
  frames) and the VBN pass: a note under the table weighs them against the 0.6 goal.
- ``scaling_2_workers``: episodes/s of real ``nsres run``-style generations (router,
  archive, master and worker processes) with 2 workers against 1, runs in ABBA order
  (2, 1, 2 with --quick).
- ``master_overhead_fraction``: a real master process at the paper settings (population
  1000, M = 3, θ of 0.68M, noise table 2^25) on the real bus, with 16 fake workers that
  sleep an episode's duration per task and one real worker: the share of a generation's
  wall time the master is not waiting for workers. Reference: the 2% goal.
- ``archive_query_ms_p50``: novelty of one 5000-step RAM BC against 1000 of them (k = 10)
  through the archive's index, against the plain ``sequence_distance`` loop on the same
  queries (checked equal).
- ``theta_broadcast_ms``: a train job (θ and 1000 tasks) from publication until 16
  subscribers hold it decoded. Reference: the 100 ms goal.
- ``worker_rss_mb``, ``master_rss_mb``: peak RSS of the real worker and master processes
  above. References: the 500 MB and 1.5 GB goals.

``--json`` prints one object keyed by figure name, each entry ``{ours, reference, ratio,
unit}``. Run with ``python -m services.bench probe-master ...`` it is the master process
the master figure starts, writing the timings the master reports (not for direct use).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.processes import cli_argv, router, spawn, stop

log = logging.getLogger("nsres.bench")

_QUIET = logging.getLogger("nsres.bench.session")
_QUIET.setLevel(logging.WARNING)  # seventeen sessions would say "connected" seventeen times

FIGURES = (
    "worker_vs_emulator",
    "worker_vs_naive",
    "scaling_2_workers",
    "master_overhead_fraction",
    "archive_query_ms_p50",
    "theta_broadcast_ms",
    "worker_rss_mb",
    "master_rss_mb",
)
"""Every figure, in table order; ``--json`` keys."""

GROUPS = {
    "worker": ("worker_vs_emulator", "worker_vs_naive"),
    "scaling": ("scaling_2_workers",),
    "master": ("master_overhead_fraction", "worker_rss_mb", "master_rss_mb"),
    "archive": ("archive_query_ms_p50",),
    "bus": ("theta_broadcast_ms",),
}
"""Figures measured together (``--only`` takes these names)."""


@dataclass(frozen=True)
class Figure:
    """One measured figure: ours, its reference, and how to read them."""

    name: str
    ours: float
    reference: float
    unit: str
    reference_is: str
    """What the reference figure is (shown in the table)."""
    goal: str
    """The goal on the ratio ours / reference, e.g. '≥ 0.6'."""
    met: bool
    details: dict[str, float] = field(default_factory=dict)
    """Side measurements, for the notes under the table."""

    @property
    def ratio(self) -> float:
        """ours / reference."""
        return self.ours / self.reference if self.reference else float("inf")

    def as_json(self) -> dict[str, float | str]:
        """The JSON entry other tools read."""
        return {
            "ours": self.ours,
            "reference": self.reference,
            "ratio": self.ratio,
            "unit": self.unit,
        }


def _at_least(value: float, goal: float) -> tuple[str, bool]:
    return f"≥ {goal:g}", value >= goal


def _at_most(value: float, goal: float) -> tuple[str, bool]:
    return f"≤ {goal:g}", value <= goal


@dataclass(frozen=True)
class BenchSettings:
    """How long and how big each measurement is (``for_mode`` gives the two standard sets)."""

    quick: bool = False
    """The --quick sizes: everything within two minutes on two cores."""
    root: Path = Path(tempfile.gettempdir())
    """Where run folders and logs go."""
    worker_rounds: int = 6
    """Interleaved rounds of emulator, worker and naive blocks."""
    worker_block_s: float = 3.0
    """CPU seconds per block."""
    scaling: dict = field(
        default_factory=lambda: {
            "env.timestep_limit": 1000,
            "strategy.population": 60,
            "run.generations": 2,
        }
    )
    """Config overrides of the scaling runs (on top of the quickstart preset)."""
    scaling_order: tuple[int, ...] = (1, 2, 2, 1)
    """Worker counts of the scaling runs, in order: ABBA, so a drift in the machine's load
    weighs on both counts alike."""
    master: dict = field(default_factory=dict)
    """Config overrides of the master run (on top of the paper's frostbite-lid preset)."""
    fake_workers: int = 16
    """Fake workers beside the master."""
    fake_episode_s: float = 0.8
    """Mean sleep of a fake episode: ~1000 steps at ~1200 steps/s, mid-run Frostbite."""
    master_generations: int = 2
    """Generations of the master run."""
    archive_entries: int = 1000
    """BCs in the benchmark archive."""
    archive_steps: int = 5000
    """Steps of a full-length BC."""
    archive_queries: int = 60
    """Queries timed on the fast path."""
    plain_queries: int = 3
    """Queries timed on the plain reference (each takes seconds)."""
    broadcasts: int = 25
    """θ broadcasts timed."""

    @classmethod
    def for_mode(cls, quick: bool, root: Path) -> BenchSettings:
        """The full sizes, or the --quick ones (an early generation's episode length)."""
        if not quick:
            return cls(root=root)
        return cls(
            quick=True,
            root=root,
            worker_rounds=4,
            worker_block_s=0.6,
            # 32 episodes of ≤ 150 steps: the work of 16 of 300, with half the serial tail
            scaling={
                "env.timestep_limit": 150,
                "strategy.population": 32,
                "run.generations": 1,
            },
            scaling_order=(2, 1, 2),  # still symmetric about the middle, one run fewer
            fake_episode_s=0.4,  # ~500 steps: the short episodes of an early generation
            master_generations=1,
            archive_queries=15,
            plain_queries=1,
            broadcasts=7,
        )


# --- helpers ----------------------------------------------------------------------------------


def machine() -> str:
    """CPU model and core count, from /proc/cpuinfo."""
    model = "unknown CPU"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return f"{model}, {os.cpu_count()} cores"


def peak_rss_mb(pid: int | None = None) -> float:
    """VmHWM (peak resident set) of a process, in MB (10^6 bytes); 0 for a zombie.

    A process that has exited but is not reaped yet has no VmHWM line; only for this
    process itself does the answer then come from getrusage.
    """
    path = Path(f"/proc/{pid or 'self'}/status")
    for line in path.read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024 / 1e6
    if pid is not None:
        return 0.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6


def _client_config(endpoint: str):
    """A zenoh client config on one loopback endpoint, as the services build it."""
    from common.bus import zenoh_config

    return zenoh_config("client", [endpoint])


def _session(endpoint: str):
    """A client session of the bench on endpoint (its connection lines are not logged)."""
    from common.bus import open_session

    return open_session(_client_config(endpoint), "bench", _QUIET)


def _service(
    command: str, endpoint: str, extra: list[str], log_file: Path, nice: int = 0
) -> subprocess.Popen:
    """``python -m services.cli COMMAND`` as a client of endpoint."""
    argv = cli_argv(command, "--log-level", "info", *extra, connect=endpoint)
    return spawn(argv, log_file, nice=nice)


def _stop(procs: list[subprocess.Popen]) -> None:
    """Stop children that are still running."""
    stop(procs, timeout=10.0)


def _wait_exit(proc: subprocess.Popen, timeout: float, what: str, log_file: Path) -> None:
    """Wait for a child to finish; fail with its log tail if it fails or hangs."""
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise RuntimeError(f"{what} did not finish in {timeout:.0f} s; see {log_file}") from None
    if code != 0:
        tail = log_file.read_text(errors="replace")[-2000:]
        raise RuntimeError(f"{what} exited with {code}; log {log_file}:\n{tail}")


# --- worker throughput ------------------------------------------------------------------------


def _worker_setup():
    """Config, reference batch, evaluator, θ and a task stream of a paper-settings run."""
    import cv2
    import torch

    from common.config import load_config
    from common.experiment import initial_thetas, reference_batch
    from common.noise import NoiseTable
    from common.rollout import Evaluator, Task

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    # The paper's Frostbite settings; a smaller noise table only saves generation time.
    config = load_config("frostbite-lid", {"strategy.noise_table_size": 4_000_000})
    ref = reference_batch(config)
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    evaluator = Evaluator(config, ref, noise)
    theta = initial_thetas(config, evaluator.policy)[0]
    rng = np.random.default_rng(0)

    def tasks() -> Iterator[Task]:
        for pair in range(10**9):
            index, seed = noise.sample_index(rng, theta.size), int(rng.integers(2**63))
            yield Task(2 * pair, index, +1, seed)
            yield Task(2 * pair + 1, index, -1, seed)

    return config, ref, evaluator, theta, tasks()


def _emulator_block(seconds: float, state: dict) -> int:
    """ALE alone: the same game and frame skip, random actions; returns agent steps."""
    ale, actions, rng = state["ale"], state["actions"], state["rng"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        action = actions[int(rng.integers(len(actions)))]
        for _ in range(4):
            ale.act(action)
            if ale.game_over():
                ale.reset_game()
                break
        steps += 1
    return steps


def _naive_block(seconds: float, state: dict) -> int:
    """gymnasium preprocessing and frame stack, one torch forward pass per step."""
    env, policy = state["env"], state["policy"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        action = policy.act(np.asarray(state["obs"]))
        state["obs"], _, terminated, truncated, _ = env.step(action)
        steps += 1
        if terminated or truncated:
            state["obs"], _ = env.reset(seed=steps)
    return steps


def _ours_block(seconds: float, state: dict) -> int:
    """The worker path, whole episodes: returns agent steps."""
    evaluator, theta, tasks = state["evaluator"], state["theta"], state["tasks"]
    sigma = state["sigma"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        steps += evaluator.evaluate(theta, next(tasks), sigma).length
        state["episodes"] = state.get("episodes", 0) + 1
    return steps


def _env_block(seconds: float, state: dict) -> int:
    """The worker's env alone (ALE, the paper's preprocessing, RAM), random actions."""
    env, rng = state["env"], state["rng"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        _, _, done = env.step(int(rng.integers(env.num_actions)))
        steps += 1
        if done:
            env.reset(steps)
    return steps


def _network_block(seconds: float, state: dict) -> int:
    """The fast forward pass alone (fixed θ, no emulator) on recorded observations."""
    forward, stacks = state["forward"], state["stacks"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        forward.reset(stacks[0])
        for stack in stacks[1:]:
            forward.step(stack)
            forward.act()
        steps += len(stacks) - 1
    return steps


def _network_state(config, ref: np.ndarray, theta: np.ndarray, rng) -> dict:
    """A forward pass of its own with θ loaded, and 500 observations of random play."""
    from numpy.lib.stride_tricks import sliding_window_view

    from common.fast_policy import AtariForward
    from common.rollout import env_from_config, policy_from_config

    env = env_from_config(config)
    policy = policy_from_config(config, env, ref)
    policy.load(theta)
    forward = AtariForward(policy)
    forward.load()
    frames = list(env.reset(0))
    while len(frames) < 503:
        stack, _, done = env.step(int(rng.integers(env.num_actions)))
        frames.append(stack[-1].copy())
        if done:
            frames.extend(env.reset(len(frames)))
    stacks = np.ascontiguousarray(sliding_window_view(np.stack(frames), (4, 84, 84))[:, 0, 0])
    return {"forward": forward, "stacks": stacks}


def _vbn_pass_ms(evaluator, theta: np.ndarray, tasks: Iterator, sigma: float) -> float:
    """CPU ms of one episode's θ ± σε load with its VBN statistics pass (median of 9)."""
    times = []
    for _ in range(9):
        perturbed = evaluator.perturbed(theta, next(tasks), sigma)
        start = time.process_time()
        evaluator.policy.load(perturbed)
        times.append(time.process_time() - start)
    return 1e3 * float(np.median(times))


def measure_worker(settings: BenchSettings) -> list[Figure]:
    """Worker steps/s against ALE alone and against the naive loop, interleaved."""
    import ale_py
    import gymnasium as gym
    from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

    from common.policy import AtariNet, Policy
    from common.rollout import env_from_config

    config, ref, evaluator, theta, tasks = _worker_setup()
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
    ale = ale_py.ALEInterface()
    ale.setFloat("repeat_action_probability", 0.0)
    ale.setInt("frame_skip", 1)
    ale.loadROM(ale_py.roms.get_rom_path("frostbite"))
    gym.register_envs(ale_py)
    env = gym.make("ALE/Frostbite-v5", frameskip=1, repeat_action_probability=0.0)
    env = FrameStackObservation(AtariPreprocessing(env, noop_max=30, frame_skip=4), 4)
    policy = Policy(AtariNet(env.action_space.n), True, ref)
    policy.load(theta)
    obs, _ = env.reset(seed=0)
    ours = {"evaluator": evaluator, "theta": theta, "tasks": tasks, "sigma": config.strategy.sigma}
    blocks: dict[str, tuple[Callable[[float, dict], int], dict]] = {
        "emulator": (
            _emulator_block,
            {"ale": ale, "actions": ale.getMinimalActionSet(), "rng": np.random.default_rng(1)},
        ),
        "ours": (_ours_block, ours),
        "naive": (_naive_block, {"env": env, "policy": policy, "obs": obs}),
        # the worker path's parts, for the notes: what the 0.6 goal leaves for the network
        "env": (_env_block, {"env": env_from_config(config), "rng": np.random.default_rng(2)}),
        "network": (_network_block, _network_state(config, ref, theta, np.random.default_rng(3))),
    }
    steps = dict.fromkeys(blocks, 0)
    cpu = dict.fromkeys(blocks, 0.0)
    for _ in range(settings.worker_rounds):
        for name, (block, state) in blocks.items():
            start = time.process_time()
            steps[name] += block(settings.worker_block_s, state)
            cpu[name] += time.process_time() - start
    rate = {name: steps[name] / cpu[name] for name in blocks}
    fallbacks = evaluator.forward.fallbacks if evaluator.forward is not None else 0
    log.info("worker: %s steps/s, %d certified-argmax fallbacks", rate, fallbacks)
    parts = {f"{name}_us": 1e6 / rate[name] for name in ("emulator", "env", "network", "ours")}
    parts["vbn_ms"] = _vbn_pass_ms(evaluator, theta, tasks, config.strategy.sigma)
    parts["episode_steps"] = steps["ours"] / max(1, ours.get("episodes", 0))
    emulator_goal, emulator_met = _at_least(rate["ours"] / rate["emulator"], 0.6)
    naive_goal, naive_met = _at_least(rate["ours"] / rate["naive"], 2.0)
    return [
        Figure(
            "worker_vs_emulator",
            rate["ours"],
            rate["emulator"],
            "steps/s",
            "ALE alone, random actions, frame skip 4",
            emulator_goal,
            emulator_met,
            parts,
        ),
        Figure(
            "worker_vs_naive",
            rate["ours"],
            rate["naive"],
            "steps/s",
            "gymnasium AtariPreprocessing + FrameStack + torch forward",
            naive_goal,
            naive_met,
        ),
    ]


# --- scaling ----------------------------------------------------------------------------------


def _scaling_config(settings: BenchSettings, workers: int, repeat: int):
    """A small Frostbite run: the same tasks for every worker count and repeat."""
    from common.config import load_config

    overrides = {
        "run.generations": 2,
        **settings.scaling,
        "strategy.noise_table_size": 4_000_000,
        "run.seed": 3,
        "run.out_dir": str(settings.root / "runs"),
        "run.run_id": f"bench-scaling-{workers}-{repeat}-{os.getpid()}",
    }
    return load_config("quickstart", overrides)


def run_cluster(config, workers: int, root: Path) -> list[dict]:
    """Router, archive, master and workers as real processes; the master's metrics rows."""
    from common.runfiles import RunFiles, to_toml

    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    logs = root / "logs" / config.run.run_id
    logs.mkdir(parents=True, exist_ok=True)
    preset = logs / "config.toml"
    preset.write_text(to_toml(config.to_dict()))
    run = ["--run", config.run.run_id]
    with router() as endpoint:
        procs = [
            _service(
                "archive", endpoint, [*run, "--data-dir", config.run.out_dir], logs / "archive.log"
            )
        ]
        procs += [
            _service(
                "worker", endpoint, [*run, "--worker-id", f"bench-{i}"], logs / f"worker-{i}.log"
            )
            for i in range(workers)
        ]
        master = _service(
            "master", endpoint, ["--config", str(preset), "--no-progress"], logs / "master.log"
        )
        try:
            _wait_exit(master, 600, "the benchmark master", logs / "master.log")
        finally:
            _stop([master, *procs])
    return [{key: float(value) for key, value in row.items()} for row in files.read_metrics()]


def measure_scaling(settings: BenchSettings) -> list[Figure]:
    """Episodes/s of the generations with 2 workers against 1, runs in a symmetric order.

    Every run is the same experiment, so every generation plays the same episodes whatever
    the worker count; each count's rate pools all its generations (episodes over wall time).
    """
    episodes: dict[int, float] = {}
    wall: dict[int, float] = {}
    for repeat, workers in enumerate(settings.scaling_order):
        config = _scaling_config(settings, workers, repeat)
        rows = run_cluster(config, workers, settings.root)
        per_generation = config.strategy.population + config.run.eval_episodes
        episodes[workers] = episodes.get(workers, 0.0) + per_generation * len(rows)
        wall[workers] = wall.get(workers, 0.0) + sum(row["wall_s"] for row in rows)
        log.info(
            "scaling: %d worker(s): %s episodes/s by generation",
            workers,
            ", ".join(f"{per_generation / row['wall_s']:.2f}" for row in rows),
        )
    rates = {workers: episodes[workers] / wall[workers] for workers in episodes}
    goal, met = _at_least(rates[2] / rates[1], 1.8)
    return [
        Figure(
            "scaling_2_workers",
            rates[2],
            rates[1],
            "episodes/s",
            "the same generations with 1 worker (runs in order "
            + ", ".join(map(str, settings.scaling_order))
            + ")",
            goal,
            met,
        )
    ]


# --- master overhead, worker and master memory --------------------------------------------------


class FakeWorker:
    """A worker that claims tasks and sleeps an episode's duration instead of playing it."""

    def __init__(self, session, run: str, ident: str, bc: tuple[dict, int], mean_s: float) -> None:
        from common.bus import WorkerBus

        self.bus = WorkerBus(session, run, ident)
        (self.bc, self.length), self.mean_s = bc, mean_s
        self.job = None
        self.done = threading.Event()
        self.wake = threading.Event()
        self.bus.on_job(self._on_job)
        self.bus.on_status(lambda s: s.phase == "done" and (self.done.set(), self.wake.set()))
        self.bus.declare_alive()
        self.thread = threading.Thread(target=self._run, name=f"fake-{ident}", daemon=True)

    def _on_job(self, job) -> None:
        if self.job is None or job.job_id > self.job.job_id:
            self.job = job
            self.wake.set()

    def _duration(self, job, task_id: int) -> float:
        """A task's episode time, from 0.5 to 1.5 × the mean, fixed by the task."""
        rng = np.random.default_rng([job.job_id, task_id])
        return self.mean_s * float(rng.uniform(0.5, 1.5))

    def _run(self) -> None:
        from common import wire

        while not self.done.is_set():
            job = self.job or self.bus.fetch_current_job(1.0)
            grant = self.bus.claim(job.job_id, 1) if job is not None else None
            if not isinstance(grant, wire.Grant) or not grant.task_ids:
                self.wake.wait(0.05)
                self.wake.clear()
                continue
            for task_id in grant.task_ids:
                time.sleep(self._duration(job, task_id))
                self.bus.publish_result(
                    wire.Result(
                        run=self.bus.run,
                        worker=self.bus.worker_id,
                        job_id=job.job_id,
                        generation=job.generation,
                        task_id=task_id,
                        episode_return=float(task_id % 7),
                        length=self.length,
                        bc=self.bc,
                        knn=float(task_id % 11),
                        lid=float(task_id % 5),
                        steps_per_s=1000.0,
                    )
                )

    def close(self) -> None:
        """Stop and undeclare."""
        self.done.set()
        self.wake.set()
        self.thread.join(timeout=5.0)
        self.bus.close()


def _real_bc(limit: int) -> tuple[dict, int]:
    """A packed RAM BC of real Frostbite play of at most limit steps, and its length."""
    from common import wire
    from common.envs import AtariEnv

    env, rng = AtariEnv("frostbite"), np.random.default_rng(0)
    env.reset(0)
    rows, done = [], False
    while not done and len(rows) < min(limit, 1000):
        _, _, done = env.step(int(rng.integers(env.num_actions)) if len(rows) % 8 == 0 else 0)
        rows.append(env.ram.copy())
    return wire.pack_bc(np.array(rows, dtype=np.uint8)), len(rows)


def _serve_archive(session, run: str, path: Path):
    """The archive service, in this process."""
    from common.archive import Archive
    from common.bus import ArchiveBus
    from services.archive.main import ArchiveService

    service = ArchiveService(run, Archive(path))
    bus = ArchiveBus(session, run)
    bus.serve_novelty(service.on_novelty)
    bus.serve_add(service.on_add)
    bus.serve_info(service.on_info)
    bus.declare_alive()
    return bus, service


def _wait_alive(session, run: str, ident: str, timeout: float, log_file: Path) -> None:
    """Wait until a worker's liveliness token is on the bus (it has built its evaluator)."""
    from common.bus import Alive, ObserverBus

    observer, deadline = ObserverBus(session), time.monotonic() + timeout
    while time.monotonic() < deadline:
        if Alive(run, "worker", ident) in observer.alive(run, timeout=1.0):
            return
        time.sleep(0.1)
    raise RuntimeError(f"worker {ident} did not join in {timeout:.0f} s; see {log_file}")


def _poll_rss(proc: subprocess.Popen, peak: list[float]) -> None:
    """Keep the highest VmHWM of a child until it exits (and log how its RSS splits)."""
    while proc.poll() is None:
        with contextlib.suppress(OSError, ValueError):
            now = peak_rss_mb(proc.pid)
            if now > peak[0]:
                status = Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                split = [line for line in status if line.startswith(("RssAnon", "RssFile"))]
                log.info("real worker peak RSS %.0f MB: %s", now, " ".join(" ".join(split).split()))
            peak[0] = max(peak[0], now)
        time.sleep(0.2)


def measure_master(settings: BenchSettings) -> list[Figure]:
    """The paper-settings master on the real bus with 16 fake workers and one real worker."""
    from common.config import load_config
    from common.runfiles import to_toml

    run = f"bench-master-{os.getpid()}"
    config = load_config(
        "frostbite-lid",
        {
            **settings.master,
            "run.generations": settings.master_generations,
            "run.out_dir": str(settings.root / "runs"),
            "run.run_id": run,
        },
    )
    logs = settings.root / "logs" / run
    logs.mkdir(parents=True, exist_ok=True)
    preset, probe_out = logs / "config.toml", logs / "probe.json"
    preset.write_text(to_toml(config.to_dict()))
    bc = _real_bc(config.env.timestep_limit)
    with router() as endpoint, _session(endpoint) as session:
        archive_bus, _ = _serve_archive(session, run, settings.root / "runs" / run / "archive")
        probe = [sys.executable, "-m", "services.bench", "probe-master", str(preset), endpoint]
        master = spawn([*probe, str(probe_out)], logs / "master.log")
        # The real worker is there for its memory; niced, it takes only CPU the master leaves,
        # as if the master had a core of its own.
        worker = _service(
            "worker", endpoint, ["--run", run, "--worker-id", "real-0"], logs / "worker.log", 19
        )
        worker_peak = [0.0]
        poller = threading.Thread(target=_poll_rss, args=(worker, worker_peak), daemon=True)
        poller.start()
        fakes = []
        try:
            # The fakes start once the real worker has joined, so it plays from the start.
            _wait_alive(session, run, "real-0", 120, logs / "worker.log")
            fakes = [
                FakeWorker(session, run, f"fake-{i}", bc, settings.fake_episode_s)
                for i in range(settings.fake_workers)
            ]
            for fake in fakes:
                fake.thread.start()
            _wait_exit(master, 900, "the paper-settings master", logs / "master.log")
            _wait_exit(worker, 60, "the real worker", logs / "worker.log")
        finally:
            _stop([master, worker])
            for fake in fakes:
                fake.close()
            archive_bus.close()
        poller.join(timeout=2.0)
    probe = json.loads(probe_out.read_text())
    overhead = probe["overhead_s"] / probe["generation_s"]
    log.info("master: %s; real worker peak RSS %.0f MB", probe, worker_peak[0])
    overhead_goal, overhead_met = _at_most(overhead / 0.02, 1.0)
    worker_goal, worker_met = _at_most(worker_peak[0] / 500.0, 1.0)
    master_goal, master_met = _at_most(probe["rss_mb"] / 1500.0, 1.0)
    episodes = f"{settings.fake_workers} fake workers, episodes {settings.fake_episode_s:g} s ± 50%"
    return [
        Figure(
            "master_overhead_fraction",
            overhead,
            0.02,
            "fraction",
            f"goal: 2% of a generation ({episodes})",
            overhead_goal,
            overhead_met,
            details=probe,
        ),
        Figure(
            "worker_rss_mb",
            worker_peak[0],
            500.0,
            "MB",
            "goal: 500 MB (real worker, paper settings)",
            worker_goal,
            worker_met,
        ),
        Figure(
            "master_rss_mb",
            probe["rss_mb"],
            1500.0,
            "MB",
            "goal: 1.5 GB (master, paper settings)",
            master_goal,
            master_met,
        ),
    ]


def probe_master(config_path: str, endpoint: str, out_path: str) -> int:
    """Run the master, taking the timings it reports after each generation; write their
    means per generation (and the peak RSS) as JSON.

    A generation runs from its start until its metrics and checkpoints are written.
    """
    from common.config import load_config
    from services.master.main import GenerationTimings, MasterSettings, main

    timings: list[GenerationTimings] = []
    settings = MasterSettings(
        config=load_config(config_path), progress=False, on_generation=timings.append
    )
    main(_client_config(endpoint), settings)
    count = len(timings)

    def mean(field: str) -> float:
        return sum(getattr(t, field) for t in timings) / count

    overhead = mean("wall_s") - mean("waiting_s")
    result = {
        "generation_s": mean("wall_s"),
        "overhead_s": overhead,
        "generations": count,
        "rss_mb": peak_rss_mb(),
        "tell_s": mean("update_s"),
        "checkpoint_s": mean("checkpoint_s"),
        "archive_s": mean("archive_s"),
    }
    Path(out_path).write_text(json.dumps(result))
    return 0


# --- archive ----------------------------------------------------------------------------------


def ram_trajectories(count: int, steps: int) -> list[np.ndarray]:
    """Real Frostbite RAM, one row per agent step, from biased random play (games chained)."""
    from common.envs import AtariEnv

    env = AtariEnv("frostbite")
    out = []
    for seed in range(count):
        rng = np.random.default_rng(seed)
        env.reset(seed)
        rows, action = np.empty((steps, 128), np.uint8), 0
        for t in range(steps):
            if rng.random() < 0.1:  # mostly one action held, sometimes none: long games
                action = int(rng.integers(env.num_actions)) if rng.random() < 0.5 else 0
            for _ in range(4):
                env.ale.act(env.actions[action])
                if env.ale.game_over():
                    env.ale.reset_game()
                    break
            env.ale.getRAM(rows[t])
        out.append(rows)
    return out


def lineage_archive(pool: list[np.ndarray], length: int, seed: int) -> Callable:
    """A BC maker like an NS archive: 10 lineages, each a real trajectory that diverges.

    A BC follows its lineage's trajectory (from the lineage's start offset) up to a random
    step, then another real trajectory; 30% are shorter than ``length``.
    """
    rng = np.random.default_rng(seed)
    span = min(len(p) for p in pool) - length
    lineages = [(int(rng.integers(len(pool))), int(rng.integers(0, span))) for _ in range(10)]

    def make() -> np.ndarray:
        trajectory, start = lineages[int(rng.integers(len(lineages)))]
        steps = length if rng.random() < 0.7 else int(rng.integers(length // 5, length))
        split = min(steps, int(rng.uniform(0.2, 1.0) * length))
        other, offset = pool[int(rng.integers(len(pool)))], int(rng.integers(0, span))
        head = pool[trajectory][start : start + split]
        return np.concatenate([head, other[offset : offset + steps - split]])

    return make


def measure_archive(settings: BenchSettings) -> list[Figure]:
    """Novelty query p50 against 1000 RAM BCs of 5000 steps, fast index vs plain loop."""
    import torch

    from common.archive import Archive
    from common.novelty import sequence_novelty

    torch.set_num_threads(1)
    pool = ram_trajectories(3, settings.archive_steps + 500)
    make = lineage_archive(pool, settings.archive_steps, seed=1)
    archive = Archive()
    for i in range(settings.archive_entries):
        archive.add(i, make())
    queries = [make() for _ in range(settings.archive_queries)]
    archive.novelty(queries[:1], 10)  # builds the dense summaries once
    fast = []
    for query in queries:
        start = time.perf_counter()
        archive.novelty([query], 10)
        fast.append(1e3 * (time.perf_counter() - start))
    plain = []
    for query in queries[: settings.plain_queries]:
        start = time.perf_counter()
        expected = sequence_novelty([query], archive.bcs, 10)
        plain.append(1e3 * (time.perf_counter() - start))
        got = archive.novelty([query], 10)
        if not all(np.array_equal(a, b) for a, b in zip(expected, got, strict=True)):
            raise RuntimeError("the archive's fast novelty differs from the plain reference")
    ours, reference = float(np.median(fast)), float(np.median(plain))
    goal_text, met = _at_most(ours, 20.0)
    return [
        Figure(
            "archive_query_ms_p50",
            ours,
            reference,
            "ms",
            "plain sequence_distance loop, same queries (answers checked equal); goal 20 ms",
            f"ours {goal_text}",
            met,
        )
    ]


# --- bus ----------------------------------------------------------------------------------------


def _train_job(run: str):
    """A paper-size train job: θ of the Frostbite network, 1000 mirrored tasks."""
    from common import wire
    from common.config import load_config
    from common.experiment import num_params

    rng = np.random.default_rng(0)
    theta = rng.standard_normal(num_params(load_config("frostbite-lid")), dtype=np.float32)
    tasks = [
        wire.Task(
            i, int(rng.integers(2**25 - theta.size)), 1 - 2 * (i % 2), int(rng.integers(2**62))
        )
        for i in range(1000)
    ]
    return wire.Job(
        run=run,
        job_id=1,
        generation=0,
        phase="train",
        parent=0,
        theta=theta,
        archive_version=3,
        tasks=tasks,
        sigma=0.02,
        timestep_limit=5000,
    )


def measure_broadcast(settings: BenchSettings) -> list[Figure]:
    """θ from publication until each of 16 subscribers has it; + one decode (per process)."""
    from common import wire
    from common.bus import MasterBus

    run = f"bench-bus-{os.getpid()}"
    job = _train_job(run)
    payload = job.to_bytes()
    decode = []
    for _ in range(5):
        start = time.perf_counter()
        wire.Job.from_bytes(payload)
        decode.append(time.perf_counter() - start)
    arrivals: list[float] = []
    lock, arrived = threading.Lock(), threading.Event()

    def on_sample(_sample) -> None:
        with lock:
            arrivals.append(time.perf_counter())
            if len(arrivals) == 16:
                arrived.set()

    latencies = []
    with router() as endpoint, contextlib.ExitStack() as stack:
        publisher = stack.enter_context(_session(endpoint))
        subscribers = [stack.enter_context(_session(endpoint)) for _ in range(16)]
        for session in subscribers:  # raw: they time the bytes' arrival, not a copy or a decode
            session.declare_subscriber(wire.job_key(run), on_sample)
        bus = MasterBus(publisher, run)
        stack.callback(bus.close)
        for attempt in range(settings.broadcasts + 1):
            with lock:
                arrivals.clear()
                arrived.clear()
            start = time.perf_counter()
            bus.publish_job(job)
            if not arrived.wait(10.0):
                raise RuntimeError(f"θ reached only {len(arrivals)} of 16 subscribers in 10 s")
            if attempt:  # the first one also waits for every subscription to be declared
                latencies.append(max(arrivals) - start)
    ours = 1e3 * (float(np.median(latencies)) + float(np.median(decode)))
    goal_text, met = _at_most(ours, 100.0)
    return [
        Figure(
            "theta_broadcast_ms",
            ours,
            100.0,
            "ms",
            f"goal: 100 ms (θ {job.theta.nbytes / 1e6:.1f} MB + 1000 tasks, 16 subscribers, "
            "+ decode)",
            f"ours {goal_text}",
            met,
            details={
                "arrival_ms": 1e3 * float(np.median(latencies)),
                "decode_ms": 1e3 * float(np.median(decode)),
            },
        )
    ]


# --- command ------------------------------------------------------------------------------------

MEASURES: dict[str, Callable[[BenchSettings], list[Figure]]] = {
    "worker": measure_worker,
    "scaling": measure_scaling,
    "master": measure_master,
    "archive": measure_archive,
    "bus": measure_broadcast,
}


def measure(settings: BenchSettings, groups: list[str]) -> list[Figure]:
    """Run the chosen groups of figures; figures in table order."""
    figures: dict[str, Figure] = {}
    for group in groups:
        start = time.monotonic()
        for figure in MEASURES[group](settings):
            figures[figure.name] = figure
        log.info("%s measured in %.1f s", group, time.monotonic() - start)
    return [figures[name] for name in FIGURES if name in figures]


def _number(value: float, unit: str) -> str:
    if unit == "fraction":
        return f"{100 * value:.2f}%"
    if value >= 100:
        return f"{value:,.0f} {unit}"
    return f"{value:.3g} {unit}"


def notes(figures: list[Figure]) -> list[str]:
    """What the side measurements say, as lines under the table."""
    by_name = {f.name: f for f in figures}
    lines = []
    worker = by_name.get("worker_vs_emulator")
    if worker is not None and "env_us" in worker.details:
        lines.append(worker_parts(worker.details))
    master = by_name.get("master_overhead_fraction")
    if master is not None and "generation_s" not in master.details:
        master = None
    if master is not None:
        d = master.details
        lines.append(
            f"master, per generation of {d['generation_s']:.1f} s: {d['overhead_s']:.2f} s not "
            f"waiting for workers (ES update {d['tell_s']:.2f} s, checkpoints "
            f"{d['checkpoint_s']:.2f} s, archive {d['archive_s']:.2f} s)"
        )
    bus = by_name.get("theta_broadcast_ms")
    if bus is not None and "arrival_ms" not in bus.details:
        bus = None
    if bus is not None and master is not None:
        share = 2 * bus.ours / 1e3 / master.details["generation_s"]  # train and eval jobs
        lines.append(
            f"bus: two job broadcasts per generation take {100 * share:.2f}% of it (goal < 1%)"
        )
    if bus is not None:
        lines.append(
            f"θ broadcast: {bus.details['arrival_ms']:.1f} ms until the last of 16 subscribers "
            f"has the bytes, + {bus.details['decode_ms']:.1f} ms to decode them"
        )
    return lines


def worker_parts(d: dict[str, float]) -> str:
    """A worker step's parts, each timed alone, against what 0.6 × the emulator allows."""
    budget = d["emulator_us"] / 0.6
    vbn_us = 1e3 * d["vbn_ms"] / d["episode_steps"]
    return (
        f"worker, µs a step: ALE alone {d['emulator_us']:.0f}; the worker's env alone (ALE, "
        f"preprocessing, RAM) {d['env_us']:.0f}; the forward pass alone on recorded frames "
        f"{d['network_us']:.0f}; the VBN pass {d['vbn_ms']:.1f} ms an episode ({vbn_us:.0f} a "
        f"step at {d['episode_steps']:.0f} steps); the whole worker {d['ours_us']:.0f}. 0.6× "
        f"ALE allows {budget:.0f}: the env leaves {budget - d['env_us']:.0f} for the forward "
        f"and VBN passes, which alone take {d['network_us'] + vbn_us:.0f}"
    )


def table(figures: list[Figure], settings: BenchSettings, elapsed: float, load: str) -> str:
    """The results as a Markdown table, with the machine it was measured on."""
    mode = "--quick" if settings.quick else "full"
    lines = [
        f"nsres bench ({mode}, {elapsed:.0f} s) on {machine()}; load average {load}",
        "",
        "| figure | ours | reference | ratio | goal | met | reference is |",
        "|---|---:|---:|---:|---|---|---|",
    ]
    for f in figures:
        lines.append(
            f"| {f.name} | {_number(f.ours, f.unit)} | {_number(f.reference, f.unit)} "
            f"| {f.ratio:.3g} | {f.goal} | {'yes' if f.met else 'NO'} | {f.reference_is} |"
        )
    extra = notes(figures)
    return "\n".join([*lines, "", *extra] if extra else lines)


def _load() -> str:
    """The 1-minute load average (how busy the machine was)."""
    with contextlib.suppress(OSError):
        return f"{os.getloadavg()[0]:.2f}"
    return "?"


def configure(parser: argparse.ArgumentParser) -> None:
    """Options of ``nsres bench``."""
    parser.add_argument("--quick", action="store_true", help="smaller sizes: under 2 minutes")
    parser.add_argument("--json", action="store_true", help="one JSON object, keyed by figure")
    parser.add_argument(
        "--only",
        action="append",
        choices=sorted(MEASURES),
        help="measure only these groups (repeatable; default: all)",
    )
    parser.add_argument("--dir", help="folder for run folders and logs (default: a temp dir)")


def run(args: argparse.Namespace) -> int:
    """Measure, then print the table (or the JSON object) on stdout."""
    with tempfile.TemporaryDirectory(prefix="nsres-bench-") as scratch:
        settings = BenchSettings.for_mode(args.quick, Path(args.dir or scratch))
        start, load = time.monotonic(), _load()
        figures = measure(settings, args.only or list(MEASURES))
        elapsed, load = time.monotonic() - start, f"{load} → {_load()}"
    if args.json:
        print(json.dumps({f.name: f.as_json() for f in figures}))
    else:
        print(table(figures, settings, elapsed, load))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "probe-master":
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        sys.exit(probe_master(*sys.argv[2:]))
    sys.exit("usage: python -m services.bench probe-master CONFIG ENDPOINT OUT (use nsres bench)")
