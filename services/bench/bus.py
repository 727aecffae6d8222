"""The θ broadcast: ``theta_broadcast_ms``.

A paper-size train job (θ and 1000 tasks) published once per round to 16 subscriber
sessions on a router: the median time until the last one has the bytes, plus one decode
(which each worker does in its own process). Reference: the 100 ms goal.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from services.bench.harness import session
from services.bench.report import BenchSettings, Figure, at_most
from services.processes import router

if TYPE_CHECKING:
    from common import wire


def _train_job(run: str) -> wire.Job:
    """A paper-size train job: θ of the Frostbite network, 1000 mirrored tasks."""
    from common import wire
    from common.algorithm.tasks import Phase
    from common.config import load_config
    from common.episodes.setup import num_params

    rng = np.random.default_rng(0)
    theta = rng.standard_normal(num_params(load_config("frostbite-lid")), dtype=np.float32)
    tasks = tuple(
        wire.Task(
            i, int(rng.integers(2**25 - theta.size)), 1 - 2 * (i % 2), int(rng.integers(2**62))
        )
        for i in range(1000)
    )
    return wire.Job(
        run=run,
        job_id=1,
        generation=0,
        phase=Phase.TRAIN,
        parent=0,
        theta=theta,
        archive_version=3,
        tasks=tasks,
        sigma=0.02,
        timestep_limit=5000,
    )


def _decode_s(job: wire.Job) -> float:
    """Median seconds of decoding the job's bytes (of 5)."""
    from common import wire

    payload, decode = job.to_bytes(), []
    for _ in range(5):
        start = time.perf_counter()
        wire.Job.from_bytes(payload)
        decode.append(time.perf_counter() - start)
    return float(np.median(decode))


def _arrival_s(settings: BenchSettings, job: wire.Job) -> float:
    """Median seconds from publishing the job until the last of 16 subscribers has it."""
    from common import wire
    from common.bus import MasterBus

    arrivals: list[float] = []
    lock, arrived = threading.Lock(), threading.Event()

    def on_sample(_sample: object) -> None:
        with lock:
            arrivals.append(time.perf_counter())
            if len(arrivals) == 16:
                arrived.set()

    latencies = []
    with router() as endpoint, contextlib.ExitStack() as stack:
        publisher = stack.enter_context(session(endpoint))
        subscribers = [stack.enter_context(session(endpoint)) for _ in range(16)]
        for subscriber in subscribers:  # raw: they time the bytes' arrival, not a decode
            subscriber.declare_subscriber(wire.job_key(job.run), on_sample)
        bus = MasterBus(publisher, job.run)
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
    return float(np.median(latencies))


def measure_broadcast(settings: BenchSettings) -> list[Figure]:
    """θ from publication until each of 16 subscribers has it; + one decode (per process)."""
    job = _train_job(f"bench-bus-{os.getpid()}")
    decode = _decode_s(job)
    arrival = _arrival_s(settings, job)
    ours = 1e3 * (arrival + decode)
    goal_text, met = at_most(ours, 100.0)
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
            details={"arrival_ms": 1e3 * arrival, "decode_ms": 1e3 * decode},
        )
    ]
