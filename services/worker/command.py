"""``nsres worker``: its options, and the settings they give ``services.worker.main.main``."""

from __future__ import annotations

import argparse

from common.protocols.following import MASTER_GRACE_S
from common.protocols.pacing import DEFAULT_BATCH
from services.args import checked_id, positive_seconds, whole_number

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres worker."""
    parser.add_argument(
        "--run",
        help="run id to serve (default: the newest run on the bus; with --follow, every live"
        " run, up to --max-runs)",
    )
    parser.add_argument(
        "--batch",
        default=str(DEFAULT_BATCH),
        help="most tasks claimed at once; the master grants fewer as the job's untouched tasks"
        " run out (default: %(default)s)",
    )
    parser.add_argument("--worker-id", help="id on the bus (default: host-pid-random)")
    parser.add_argument(
        "--follow",
        "--keep-alive",
        dest="follow",
        action="store_true",
        help="serve every live run at once (up to --max-runs), each run with pending tasks"
        " an equal share of this worker's time, and the next runs as they come (a resumed"
        " master again; a finished run never); leave only on SIGINT/SIGTERM. With --run,"
        " serve that run and wait for its master to come back. --keep-alive is its old name",
    )
    parser.add_argument(
        "--master-grace",
        default=f"{MASTER_GRACE_S:g}",
        help="without --follow: seconds the run's master may be gone (a restart with --resume)"
        " before this worker asks whether the run is over, and leaves it if so or if no master"
        " serves it (default: %(default)s)",
    )
    parser.add_argument(
        "--max-runs",
        default="4",
        help="with --follow and no --run: most runs served at once, each holding its own"
        " policy and θ (default: %(default)s); more runs are left to other workers",
    )
    parser.add_argument(
        "--max-noise-table",
        default=str(2**28),
        help="largest noise table, in floats, this worker builds for a run; a run that asks"
        " for more is refused (default: %(default)s, 1 GiB)",
    )
    parser.add_argument(
        "--noise-cache",
        default="",
        help="folder of the noise table files this machine's workers and master map and"
        " share, one copy in memory instead of one each; 'off' draws the table in this"
        " worker's memory (default: $XDG_CACHE_HOME/nsres or ~/.cache/nsres)",
    )
    parser.add_argument(
        "--allow-entry-points",
        action="store_true",
        help="serve runs whose env.id names a module to import (module:Env); without it a"
        " worker plays only ALE games and registered gymnasium ids",
    )


def run(args: argparse.Namespace) -> int:
    """Run one worker; a bad option is said before the worker's code (torch's too) loads."""
    from common.bus import zenoh_config_from_args
    from common.storage.noisefile import cache_folder

    run_id = checked_id(args.run, "--run", run=True)
    worker_id = checked_id(args.worker_id, "--worker-id")
    batch = whole_number(args.batch, "--batch", 1)
    max_noise_table = whole_number(args.max_noise_table, "--max-noise-table", 1024)
    max_runs = whole_number(args.max_runs, "--max-runs", 1)
    master_grace_s = positive_seconds(args.master_grace, "--master-grace")
    noise_cache = cache_folder(args.noise_cache)
    conf = zenoh_config_from_args(args)
    from services.worker.main import WorkerSettings, main

    settings = WorkerSettings(
        run=run_id,
        worker_id=worker_id,
        batch=batch,
        follow=args.follow,
        master_grace_s=master_grace_s,
        max_noise_table=max_noise_table,
        allow_entry_points=args.allow_entry_points,
        max_runs=max_runs,
        noise_cache=noise_cache,
    )
    return main(conf, settings)
