"""The ``nsres`` command: run a whole experiment locally, or one service for lab machines.

Every command is a module with ``configure(parser)`` and ``run(args)`` (``COMMANDS``); the
options they share are ``services.args``.

    nsres run [--preset quickstart] [--workers N] [--set section.field=value ...]
              [--listen tcp/0.0.0.0:7447]
    nsres master  --config FILE | --preset NAME  [--resume] [--connect/--listen ...]
    nsres archive [--run ID] [--data-dir runs] [--replica NAME] [--connect/--listen ...]
    nsres worker  [--run ID] [--batch 8] [--follow] [--connect/--listen ...]
    nsres router  [--listen tcp/127.0.0.1:7447]

Every option can also come from an environment variable NSRES_<OPTION> (``--data-dir`` is
NSRES_DATA_DIR), so the same start-up lines work under systemd, slurm or ssh loops.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from common.bus import BusError, ZenohArgsError
from common.config import ConfigError
from common.version import describe
from services.args import check_env_values, common_options, env_defaults, setup_logging
from services.signals import watch_lifeline

log = logging.getLogger("nsres")


COMMANDS: dict[str, tuple[str, str, bool]] = {
    # name: (module with configure(parser) and run(args) -> int, help, takes zenoh options)
    "run": (
        "services.run_command",
        "run master, archive and workers on this machine (embedded zenoh)",
        False,
    ),
    "master": ("services.master.command", "run the master service", True),
    "archive": ("services.archive.command", "run the archive/novelty service", True),
    "worker": ("services.worker.command", "run one worker", True),
    "router": ("services.router.command", "run a zenoh router", True),
    "spy": (
        "services.inspection.spy",
        "print live nsres traffic, one readable line per message",
        True,
    ),
    "status": (
        "services.inspection.status",
        "generation, workers, episodes, archive size of a run",
        True,
    ),
    "health": (
        "services.inspection.health",
        "container healthcheck: is this role up on the bus?",
        True,
    ),
    "plot": (
        "services.experiments.plot",
        "thesis figures (scores, KNN vs LID; the maze's archives) of run folders",
        False,
    ),
    "report": ("services.experiments.report", "comparison table of runs (Markdown or CSV)", False),
    "sweep": (
        "services.experiments.sweep",
        "run a preset over seeds, values of k and novelty kinds, resumable; on this machine,"
        " or with --connect on a lab's router whose `nsres worker --follow` play the episodes",
        True,
    ),
    "replay": (
        "services.experiments.replay",
        "play a checkpoint's parent, write MP4 or GIF (Atari, the maze, any env that draws)",
        False,
    ),
    "eval": ("services.experiments.replay", "mean, max and std of a checkpoint's return", False),
    "bench": ("services.bench", "performance figures beside their references and goals", False),
    "archive-repair": (
        "services.archive.repair",
        "copy the good records of a damaged archive.bin to a new file, keep the old aside",
        False,
    ),
}
"""Every command: each lives in a module with ``configure(parser)`` and ``run(args)``."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The nsres argument parser; with ``only``, just that plugin's module is imported."""
    parser = argparse.ArgumentParser(
        prog="nsres",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=describe())
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text, zenoh_args) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is not None and name != only:
            continue  # light commands do not pay for the imports of heavy ones
        common_options(p, zenoh_args=zenoh_args)
        mod = importlib.import_module(module)
        mod.configure(p)
        p.set_defaults(func=mod.run)
        env_defaults(p)
    return parser


def _command(argv: list[str]) -> str | None:
    """The subcommand named in argv, if any (the first argument that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    """Parse argv, run the command, return its exit code (usable in-process)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command(argv)).parse_args(argv)
    check_env_values(args, f"nsres {args.command}")
    setup_logging(args.log_level, args.log_format)
    watch_lifeline()
    try:
        return int(args.func(args) or 0)
    except ConfigError as err:
        print(f"nsres {args.command}: config error: {err}", file=sys.stderr)
        return 2
    except ZenohArgsError as err:
        print(f"nsres {args.command}: {err}", file=sys.stderr)
        return 2
    except BusError as err:  # the bus could not start: a port in use, no router in time
        print(f"nsres {args.command}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `nsres report runs | head -1`: the reader has gone, quietly
        _mute_stdout()
        return 0


def _mute_stdout() -> None:
    """Point stdout at /dev/null, so that nothing more is written to a closed pipe."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def console() -> None:
    """The nsres console script: run main, then leave without interpreter teardown.

    Every session is closed by the time main returns; skipping teardown avoids a many-second
    wait in zenoh's native shutdown when a process held many links.
    """
    code = main()
    logging.shutdown()
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _mute_stdout()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    console()
