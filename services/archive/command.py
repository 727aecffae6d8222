"""``nsres archive``: its options, and the settings they give ``services.archive.main.main``."""

from __future__ import annotations

import argparse

from services.args import checked_id

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres archive."""
    parser.add_argument("--run", help="run id to serve (default: the newest run on the bus)")
    parser.add_argument("--data-dir", default="runs", help="folder of <run>/archive/")
    parser.add_argument(
        "--replica",
        metavar="NAME",
        default="",
        help="name of this archive replica, with its data in <run>/archive-NAME/ "
        "(default: the unnamed replica, in <run>/archive/)",
    )
    parser.add_argument(
        "--keep-alive",
        action="store_true",
        help="stay when the run ends (for a resume, or readers); by default the archive"
        " closes and exits 0 once the run's master says the run is over",
    )


def run(args: argparse.Namespace) -> int:
    """Run the archive service."""
    from common.bus import zenoh_config_from_args

    run_id, replica = checked_id(args.run, "--run", run=True), checked_id(args.replica, "--replica")
    conf = zenoh_config_from_args(args)
    from services.archive.main import ArchiveSettings, main  # torch too, once the options hold

    settings = ArchiveSettings(
        run=run_id, data_dir=args.data_dir, replica=replica, keep_alive=args.keep_alive
    )
    return main(conf, settings)
