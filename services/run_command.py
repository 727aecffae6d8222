"""``nsres run``: its options; ``services.launcher.launch`` does the work."""

from __future__ import annotations

import argparse
import os

from services.args import add_resume_options, experiment_options, resolve_config, whole_number

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres run."""
    experiment_options(parser, "quickstart")
    add_resume_options(parser)
    parser.add_argument("--workers", help="worker processes (default: one per core)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--archives", default="1", help="archive replicas (default 1; see docs/deploy.md)"
    )
    parser.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help="also listen here so others can attach (status, spy, more workers), "
        "e.g. tcp/0.0.0.0:7447; the bus is open to anyone who reaches it "
        "(repeatable; env NSRES_LISTEN, comma-separated)",
    )


def run(args: argparse.Namespace) -> int:
    """Start router, archive, master and N workers on this machine. SIGUSR1 prints every
    thread's stack and goes on, as in the services (where a run that seems stuck waits)."""
    from services.launcher import launch
    from services.signals import dump_stacks_on_usr1

    dump_stacks_on_usr1()
    from services.master.tensorboard import require_tensorboard

    config = resolve_config(args)
    workers = whole_number(args.workers, "--workers", 1) if args.workers else (os.cpu_count() or 1)
    archives = whole_number(args.archives, "--archives", 1)
    if args.tensorboard:
        require_tensorboard()
    return launch(
        config,
        workers,
        args.resume,
        args.log_format,
        args.log_level,
        args.listen,
        tensorboard=args.tensorboard,
        archives=archives,
        progress=not args.no_progress,
    )
