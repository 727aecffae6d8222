"""``nsres bench``: the project's performance goals, each measured beside its reference.

Every figure is measured in this run on this machine, ours and the reference side by side,
one module of this package per group (``--only`` takes the group names):

- ``worker`` (:mod:`services.bench.worker`): ``worker_vs_emulator``, ``worker_vs_naive``,
  agent steps per CPU-second of the worker path against ALE alone and the naive loop;
- ``scaling`` (:mod:`services.bench.scaling`): ``scaling_2_workers``, episodes/s of real
  ``nsres run``-style generations with 2 workers against 1;
- ``master`` (:mod:`services.bench.master`): ``master_overhead_fraction``, the share of a
  paper-settings generation the master is not waiting for workers, and ``worker_rss_mb``,
  ``master_rss_mb``, the peak RSS of a real worker and master;
- ``archive`` (:mod:`services.bench.archive`): ``archive_query_ms_p50``, one novelty query
  against 1000 RAM BCs through the index against the plain loop (answers checked equal);
- ``bus`` (:mod:`services.bench.bus`): ``theta_broadcast_ms``, a train job from
  publication until 16 subscribers hold it decoded;
- ``scale`` (:mod:`services.bench.scale`): the load rig, one master and one or two archive
  replicas driven by many simulated workers: the master's claims and results per second,
  its time per generation with 256 workers against 16, and the archive's novelty queries
  per second with two replicas against one; and (:mod:`services.bench.pool`) the episodes
  per second of two runs sharing one pool of 256 simulated following workers against one
  run on it.

``--json`` prints one object keyed by figure name, each entry ``{ours, reference, ratio,
unit}`` (:mod:`services.bench.report`).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from services.bench.archive import measure_archive
from services.bench.bus import measure_broadcast
from services.bench.master import measure_master
from services.bench.report import FIGURES, BenchSettings, Figure, load_average, table
from services.bench.scale import measure_scale
from services.bench.scaling import measure_scaling
from services.bench.worker import measure_worker

log = logging.getLogger("nsres.bench")

MEASURES: dict[str, Callable[[BenchSettings], list[Figure]]] = {
    "worker": measure_worker,
    "scaling": measure_scaling,
    "master": measure_master,
    "archive": measure_archive,
    "bus": measure_broadcast,
    "scale": measure_scale,
}
"""Each group's measurement (``--only`` takes these names)."""

DEFAULT_GROUPS = ("worker", "scaling", "master", "archive", "bus", "scale")
"""The groups measured without ``--only``: all of them, the load rig last."""


def measure(settings: BenchSettings, groups: list[str]) -> list[Figure]:
    """Run the chosen groups of figures; figures in table order."""
    figures: dict[str, Figure] = {}
    for group in groups:
        start = time.monotonic()
        for figure in MEASURES[group](settings):
            figures[figure.name] = figure
        log.info("%s measured in %.1f s", group, time.monotonic() - start)
    return [figures[name] for name in FIGURES if name in figures]


def configure(parser: argparse.ArgumentParser) -> None:
    """Options of ``nsres bench``."""
    parser.add_argument("--quick", action="store_true", help="smaller sizes: a few minutes")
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
        start, load = time.monotonic(), load_average()
        groups = args.only or [g for g in DEFAULT_GROUPS if g in MEASURES]
        figures = measure(settings, groups)
        elapsed, load = time.monotonic() - start, f"{load} → {load_average()}"
    if args.json:
        print(json.dumps({f.name: f.as_json() for f in figures}))
    else:
        print(table(figures, settings, elapsed, load))
    return 0
