"""What ``nsres bench`` reports: its figures, its sizes, and the table, notes and JSON.

A :class:`Figure` is one measured figure beside its reference (``ours / reference`` is its
ratio, checked against the goal); :class:`BenchSettings` says how long and how big each
measurement is. The measuring modules of this package return figures; this one prints them.
"""

from __future__ import annotations

import contextlib
import math
import os
import resource
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.protocols.pacing import DEFAULT_BATCH

FIGURES = (
    "worker_vs_emulator",
    "worker_vs_naive",
    "scaling_2_workers",
    "master_overhead_fraction",
    "archive_query_ms_p50",
    "theta_broadcast_ms",
    "worker_rss_mb",
    "master_rss_mb",
    "master_ops_per_s_256",
    "master_claims_per_s_256",
    "master_results_per_s_256",
    "master_ops_per_cpu_s_256",
    "master_ops_per_episode_256",
    "master_idle_fraction_256",
    "master_generation_256_vs_16",
    "archive_queries_per_s_1",
    "archive_queries_per_s_2",
    "archive_replicas_speedup",
    "archive_replica_share_min",
    "pool_two_runs_vs_one",
)
"""Every figure, in table order; ``--json`` keys."""

GROUPS = {
    "worker": ("worker_vs_emulator", "worker_vs_naive"),
    "scaling": ("scaling_2_workers",),
    "master": ("master_overhead_fraction", "worker_rss_mb", "master_rss_mb"),
    "archive": ("archive_query_ms_p50",),
    "bus": ("theta_broadcast_ms",),
    "scale": (
        "master_ops_per_s_256",
        "master_claims_per_s_256",
        "master_results_per_s_256",
        "master_ops_per_cpu_s_256",
        "master_ops_per_episode_256",
        "master_idle_fraction_256",
        "master_generation_256_vs_16",
        "archive_queries_per_s_1",
        "archive_queries_per_s_2",
        "archive_replicas_speedup",
        "archive_replica_share_min",
        "pool_two_runs_vs_one",
    ),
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
    """The goal on the ratio ours / reference, e.g. '≥ 0.6'; '–' when there is none."""
    met: bool | None
    """Whether the goal is met; None when there is no goal, or nothing could be measured."""
    details: dict[str, float] = field(default_factory=dict)
    """Side measurements, for the notes under the table."""
    unavailable: str = ""
    """Why ours could not be measured (then ``ours`` is NaN and means nothing)."""
    published: tuple[str, ...] = ()
    """The keys of ``details`` that ``--json`` gives too (under "details"), so that a figure
    can be judged where the machine limits it."""

    @property
    def ratio(self) -> float:
        """ours / reference."""
        return self.ours / self.reference if self.reference else float("inf")

    def as_json(self) -> dict[str, Any]:
        """The JSON entry other tools read (ours and ratio null when unavailable)."""
        if self.unavailable:
            return {
                "ours": None,
                "reference": self.reference if math.isfinite(self.reference) else None,
                "ratio": None,
                "unit": self.unit,
                "unavailable": self.unavailable,
            }
        entry: dict[str, Any] = {
            "ours": self.ours,
            "reference": self.reference,
            "ratio": self.ratio,
            "unit": self.unit,
        }
        shown = {k: self.details[k] for k in self.published if k in self.details}
        return entry | ({"details": shown} if shown else {})


def at_least(value: float, goal: float) -> tuple[str, bool]:
    """The goal text and whether value meets it from below."""
    return f"≥ {goal:g}", value >= goal


def at_most(value: float, goal: float) -> tuple[str, bool]:
    """The goal text and whether value meets it from above."""
    return f"≤ {goal:g}", value <= goal


def _scale_overrides() -> dict:
    """Config overrides of the load rig's masters (on top of the paper's frostbite-lid).

    A smaller noise table only shortens each master's start-up: the slices it reads are θ's
    size whatever the table's.
    """
    return {"strategy.noise_table_size": 4_000_000}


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
    scale_workers: tuple[int, ...] = (16, 64, 256)
    """Simulated worker counts of the load rig, one master run each; the first and the last
    give master_generation_256_vs_16, the last the master's ops/s."""
    scale_master: dict = field(default_factory=_scale_overrides)
    """Config overrides of the load rig's masters (on top of the paper's frostbite-lid)."""
    scale_generations: int = 3
    """Generations of each load-rig master run."""
    scale_batch: int = DEFAULT_BATCH
    """Most tasks a simulated worker claims at once: the real worker's default ``--batch``."""
    replica_entries: int = 1000
    """BCs in the archive the replica figure queries."""
    replica_steps: int = 5000
    """Steps of a full-length BC of that archive."""
    replica_clients: int = 16
    """Client threads querying the archive(s) at once."""
    replica_round_s: float = 8.0
    """Seconds of queries per round."""
    replica_order: tuple[int, ...] = (1, 2, 2, 1)
    """Replica counts of the query rounds, in order (ABBA)."""
    pool_workers: int = 256
    """Simulated following workers of the pool figure (``services.bench.pool``)."""
    pool_generations: int = 2
    """Generations of each master run of the pool figure."""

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
            scale_generations=2,
            replica_entries=300,
            replica_steps=2000,
            replica_round_s=3.0,
            pool_generations=1,
        )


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


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a running process has used so far (from /proc); 0 if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load_average() -> str:
    """The 1-minute load average (how busy the machine was)."""
    with contextlib.suppress(OSError):
        return f"{os.getloadavg()[0]:.2f}"
    return "?"


def number(value: float, unit: str) -> str:
    """A figure's value for the table: a percentage, thousands separated, or 3 digits."""
    if not math.isfinite(value):
        return "–"
    if unit == "fraction":
        return f"{100 * value:.2f}%"
    if value >= 100:
        return f"{value:,.0f} {unit}"
    return f"{value:.3g} {unit}"


def _row(f: Figure) -> str:
    """One figure's table row."""
    if f.unavailable:
        ours, ratio, met = f"not measured: {f.unavailable}", "–", "–"
    else:
        ours, ratio = number(f.ours, f.unit), f"{f.ratio:.3g}"
        met = "–" if f.met is None else "yes" if f.met else "NO"
    return (
        f"| {f.name} | {ours} | {number(f.reference, f.unit)} | {ratio} | {f.goal} | {met} "
        f"| {f.reference_is} |"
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
    lines += [_row(f) for f in figures]
    extra = notes(figures)
    return "\n".join([*lines, "", *extra] if extra else lines)


def notes(figures: list[Figure]) -> list[str]:
    """What the side measurements say, as lines under the table."""
    by_name = {f.name: f for f in figures}
    worker = by_name.get("worker_vs_emulator")
    master = by_name.get("master_overhead_fraction")
    if master is not None and "generation_s" not in master.details:
        master = None
    bus = by_name.get("theta_broadcast_ms")
    if bus is not None and "arrival_ms" not in bus.details:
        bus = None
    lines = []
    if worker is not None and "env_us" in worker.details:
        lines.append(worker_parts(worker.details))
    if master is not None:
        lines.append(master_parts(master.details))
    lines += bus_notes(bus, master)
    return lines + scale_notes(by_name) + pool_notes(by_name.get("pool_two_runs_vs_one"))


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


def master_parts(d: dict[str, float]) -> str:
    """Where the master's time of a generation went, beside waiting for workers."""
    return (
        f"master, per generation of {d['generation_s']:.1f} s: {d['overhead_s']:.2f} s not "
        f"waiting for workers (ES update {d['tell_s']:.2f} s, checkpoints "
        f"{d['checkpoint_s']:.2f} s, archive {d['archive_s']:.2f} s)"
    )


def bus_notes(bus: Figure | None, master: Figure | None) -> list[str]:
    """The broadcast's share of a generation, and its arrival and decode times."""
    lines = []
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


def scale_notes(by_name: dict[str, Figure]) -> list[str]:
    """The load rig's per-worker-count generation times, and who had which cores."""
    lines = []
    generation = by_name.get("master_generation_256_vs_16")
    if generation is not None and generation.details and "master_ops_per_s_256" in by_name:
        times = ", ".join(
            f"{key.removeprefix('generation_s_')} workers {value:.2f} s"
            for key, value in generation.details.items()
            if key.startswith("generation_s_")
        )
        population = by_name["master_ops_per_s_256"].details.get("population", 0)
        lines.append(f"load rig, master time per generation at population {population:,}: {times}")
    ops = by_name.get("master_ops_per_s_256")
    if ops is not None and "master_cpu_s" in ops.details and "run_s" in ops.details:
        d = ops.details
        lines.append(
            f"load rig, master at the most workers: {d['master_cpu_s']:.2f} CPU-s a generation "
            f"of {d['generation_s']:.2f} s, {d['ops_per_master_cpu_s']:,.0f} claims + results "
            f"per CPU-second of the master; {d['query_failures']:.0f} novelty queries answered "
            "busy or not at all (then retried)"
        )
        lines.append(
            f"load rig, CPU-s over that run of {d['run_s']:.1f} s ({d['cores']:.0f} cores): "
            f"master {d['master_run_cpu_s']:.1f}, archive {d['archive_cpu_s']:.1f}, the bench "
            f"(router and simulated workers) {d['bench_cpu_s']:.1f}; "
            f"{d['empty_claims']:.0f} claims got no task "
            f"({d.get('empty_claims_eval', 0):.0f} of them in eval jobs)"
        )
    idle = by_name.get("master_idle_fraction_256")
    if idle is not None and "generation_s" in idle.details:
        d = idle.details
        lines.append(
            f"load rig, idle at the most workers: {100 * idle.ours:.0f}% of a generation of "
            f"{d['generation_s']:.2f} s had no task for a worker that asked (ES update "
            f"{d['update_s']:.2f} s, checkpoints {d['checkpoint_s']:.2f} s, archive "
            f"{d['archive_s']:.2f} s, the eval job and the train job's end)"
        )
    speedup = by_name.get("archive_replicas_speedup")
    if speedup is not None and "cores" in speedup.details:
        lines.append(
            f"load rig, cores: {speedup.details['cores']:.0f} in all, shared by the router and "
            "the simulated workers (threads of the bench process), the master process and "
            "the archive process(es), each archive with "
            f"{speedup.details['archive_threads']:.0f} query threads"
        )
        lines += _replica_notes(speedup.details)
    return lines


def pool_notes(pool: Figure | None) -> list[str]:
    """Episodes, and the seconds they took, of one run and of two runs on the pool."""
    if pool is None or "episodes_1" not in pool.details:
        return []
    d = pool.details
    return [
        f"load rig, pool of {d['workers']:.0f} simulated following workers: one run "
        f"{d['episodes_1']:.0f} episodes in {d['span_s_1']:.1f} s, two runs "
        f"{d['episodes_2']:.0f} in {d['span_s_2']:.1f} s ({d['cores']:.0f} cores shared by "
        "both masters, both archives and the pool); the cores were "
        f"{_percent(d.get('cpu_busy_1'))} busy with one run, {_percent(d.get('cpu_busy_2'))} "
        "with two (near 100 % with one run: the machine, not the pool, sets the figure)"
    ]


def _percent(fraction: float | None) -> str:
    """A fraction as a whole percentage, or 'n/a' where it was not measured."""
    return "n/a" if fraction is None or math.isnan(fraction) else f"{100 * fraction:.0f} %"


def _replica_notes(details: dict[str, float]) -> list[str]:
    """The replica rounds' pinning, each archive's CPU per query and the replicas' shares."""
    per_query = {k.removeprefix("cpu_s_per_query_"): v for k, v in details.items()
                 if k.startswith("cpu_s_per_query_")}  # fmt: skip
    if not per_query:
        return []
    pinned = "each archive process pinned to one core" if details.get("pinned") else "unpinned"
    cpu = ", ".join(f"{name} {1e3 * v:.1f} ms" for name, v in per_query.items())
    shares = ", ".join(f"{k.removeprefix('share_')} {v:.0%}" for k, v in details.items()
                       if k.startswith("share_"))  # fmt: skip
    return [f"archive replicas ({pinned}): CPU per query answered: {cpu}; shares of the "
            f"two-replica rounds: {shares or 'none'}"]  # fmt: skip
