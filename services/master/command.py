"""``nsres master``: its options, and the settings they give ``services.master.main.main``."""

from __future__ import annotations

import argparse
import logging

from services.args import add_resume_options, experiment_options, positive_seconds, resolve_config

__all__ = ["configure", "run"]

log = logging.getLogger("nsres.master")


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres master."""
    experiment_options(parser, "quickstart")
    add_resume_options(parser)
    parser.add_argument(
        "--lease",
        default="600",
        help="seconds a worker may hold a task before it goes to another (default: %(default)s)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--banned-wait",
        default="300",
        help="seconds the run waits for an honest worker once every live worker has been"
        " banned for lying, before it ends with an error (default: %(default)s)",
    )
    parser.add_argument(
        "--noise-cache",
        default="",
        help="folder of the noise table files this machine's master and workers map and"
        " share; 'off' draws the table in the master's memory (default: $XDG_CACHE_HOME/nsres"
        " or ~/.cache/nsres)",
    )


def run(args: argparse.Namespace) -> int:
    """Run the master service."""
    from common.bus import zenoh_config_from_args
    from common.storage.noisefile import cache_folder
    from services.master.settings import MasterSettings, RunFailure
    from services.master.tensorboard import require_tensorboard

    settings = MasterSettings(
        config=resolve_config(args),
        resume=args.resume,
        lease_s=positive_seconds(args.lease, "--lease"),
        progress=not args.no_progress,
        tensorboard=args.tensorboard,
        no_eligible_s=positive_seconds(args.banned_wait, "--banned-wait"),
        noise_cache=cache_folder(args.noise_cache),
    )
    if settings.tensorboard:
        require_tensorboard()
    conf = zenoh_config_from_args(args)
    from services.master.main import main  # torch and the rest, once every option holds

    try:
        main(conf, settings)
    except RunFailure as err:
        log.error("%s", err)
        return 1
    return 0
