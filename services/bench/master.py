"""Master overhead and memory: ``master_overhead_fraction``, ``worker_rss_mb``, ``master_rss_mb``.

A real master process at the paper settings (population 1000, M = 3, θ of 1.0M, noise
table 2^25) on the real bus, with 16 fake workers that sleep an episode's duration per task
and one real worker (for its memory): the share of a generation's wall time the master is
not waiting for workers, against the 2% goal, and the peak RSS of both processes against
the 500 MB and 1.5 GB goals.

The master process is ``python -m services.bench probe-master CONFIG ENDPOINT OUT``
(:func:`probe_master`): the master's own ``main``, which reports each generation's timings
through ``MasterSettings.on_generation``; the load rig (``services.bench.scale``) starts it
too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.bench.harness import (
    FakeWorker,
    client_config,
    real_bc,
    service,
    session,
    stop_all,
    wait_alive,
    wait_exit,
)
from services.bench.report import BenchSettings, Figure, at_most, peak_rss_mb
from services.processes import router, spawn

if TYPE_CHECKING:
    from common.bus import ArchiveBus
    from common.config import Config

log = logging.getLogger("nsres.bench")


def bench_config(settings: BenchSettings, run: str, overrides: dict, generations: int) -> Config:
    """The paper's frostbite-lid with overrides, in the bench's run folder."""
    from common.config import load_config

    return load_config(
        "frostbite-lid",
        {
            **overrides,
            "run.generations": generations,
            "run.out_dir": str(settings.root / "runs"),
            "run.run_id": run,
        },
    )


def write_preset(settings: BenchSettings, config: Config) -> tuple[Path, Path]:
    """The run's log folder with its config.toml; the config's and the probe output's paths."""
    from common.storage.runfiles import to_toml

    logs = settings.root / "logs" / config.run.run_id
    logs.mkdir(parents=True, exist_ok=True)
    preset = logs / "config.toml"
    preset.write_text(to_toml(config.to_dict()))
    return preset, logs / "probe.json"


def start_probe(endpoint: str, preset: Path, out: Path, log_file: Path) -> subprocess.Popen:
    """The master process that reports its timings to ``out`` (see :func:`probe_master`)."""
    probe = [sys.executable, "-m", "services.bench", "probe-master", str(preset), endpoint]
    return spawn([*probe, str(out)], log_file)


def serve_archive(session: Any, run: str, path: Path) -> ArchiveBus:
    """The archive service, in this process."""
    from common.bus import ArchiveBus
    from common.storage.archive import Archive
    from services.archive.service import ArchiveService

    archive = ArchiveService(run, Archive(path))
    archive.set_form(None)  # known to be none: its queries are not checked (else: busy)
    bus = ArchiveBus(session, run)
    bus.serve_novelty(archive.on_novelty)
    bus.serve_add(archive.on_add)
    bus.serve_info(archive.on_info)
    bus.declare_alive()
    return bus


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


def _run_with_fakes(
    settings: BenchSettings, config: Config, preset: Path, probe_out: Path
) -> float:
    """The probe master, an in-process archive, the fakes and a niced real worker; returns
    the real worker's peak RSS in MB once the master has finished."""
    run, logs = config.run.run_id, preset.parent
    bc = real_bc(config.env.timestep_limit)
    with router() as endpoint, session(endpoint) as bench:
        archive_bus = serve_archive(bench, run, settings.root / "runs" / run / "archive")
        master = start_probe(endpoint, preset, probe_out, logs / "master.log")
        # The real worker is there for its memory; niced, it takes only CPU the master leaves,
        # as if the master had a core of its own.
        worker = service(
            "worker", endpoint, ["--run", run, "--worker-id", "real-0"], logs / "worker.log", 19
        )
        worker_peak = [0.0]
        poller = threading.Thread(target=_poll_rss, args=(worker, worker_peak), daemon=True)
        poller.start()
        fakes: list[FakeWorker] = []
        try:
            # The fakes start once the real worker has joined, so it plays from the start.
            wait_alive(bench, run, ("worker", "real-0"), 120, logs / "worker.log")
            fakes = [
                FakeWorker(bench, run, f"fake-{i}", bc, settings.fake_episode_s)
                for i in range(settings.fake_workers)
            ]
            for fake in fakes:
                fake.thread.start()
            wait_exit(master, 900, "the paper-settings master", logs / "master.log")
            wait_exit(worker, 60, "the real worker", logs / "worker.log")
        finally:
            stop_all([master, worker])
            for fake in fakes:
                fake.close()
            archive_bus.close()
        poller.join(timeout=2.0)
    return worker_peak[0]


def measure_master(settings: BenchSettings) -> list[Figure]:
    """The paper-settings master on the real bus with 16 fake workers and one real worker."""
    run = f"bench-master-{os.getpid()}"
    config = bench_config(settings, run, settings.master, settings.master_generations)
    preset, probe_out = write_preset(settings, config)
    worker_peak = _run_with_fakes(settings, config, preset, probe_out)
    probe = summary(read_probe(probe_out))
    log.info("master: %s; real worker peak RSS %.0f MB", probe, worker_peak)
    return _master_figures(settings, probe, worker_peak)


def _master_figures(settings: BenchSettings, probe: dict, worker_peak: float) -> list[Figure]:
    """The overhead fraction and the two peak RSS figures, against their goals."""
    overhead = probe["overhead_s"] / probe["generation_s"]
    overhead_goal, overhead_met = at_most(overhead / 0.02, 1.0)
    worker_goal, worker_met = at_most(worker_peak / 500.0, 1.0)
    master_goal, master_met = at_most(probe["rss_mb"] / 1500.0, 1.0)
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
            worker_peak,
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


def read_probe(path: Path) -> dict:
    """What the probe master wrote: each generation's timings and its peak RSS."""
    return json.loads(path.read_text())


def summary(probe: dict) -> dict[str, float]:
    """Means per generation of the probe's timings, and the master's peak RSS.

    A generation runs from its start until its metrics and checkpoints are written; the
    overhead is the part of it not spent waiting for workers.
    """
    timings = probe["timings"]
    count = len(timings)

    def mean(field: str) -> float:
        return sum(t[field] for t in timings) / count

    return {
        "generation_s": mean("wall_s"),
        "overhead_s": mean("wall_s") - mean("waiting_s"),
        "generations": count,
        "rss_mb": probe["rss_mb"],
        "tell_s": mean("update_s"),
        "checkpoint_s": mean("checkpoint_s"),
        "archive_s": mean("archive_s"),
    }


def probe_master(config_path: str, endpoint: str, out_path: str) -> int:
    """Run the master, taking the timings it reports after each generation; write them, the
    process's CPU seconds at the end of each generation and its peak RSS as JSON."""
    from common.config import load_config
    from services.master.main import GenerationTimings, MasterSettings, main

    timings: list[GenerationTimings] = []
    cpu: list[float] = []

    def on_generation(generation: GenerationTimings) -> None:
        timings.append(generation)
        cpu.append(time.process_time())

    settings = MasterSettings(
        config=load_config(config_path), progress=False, on_generation=on_generation
    )
    main(client_config(endpoint), settings)
    result = {
        "timings": [dataclasses.asdict(t) for t in timings],
        "cpu_s": cpu,
        "rss_mb": peak_rss_mb(),
    }
    Path(out_path).write_text(json.dumps(result))
    return 0
