"""The ``nsres`` command: run a whole experiment locally, or one service for lab machines.

    nsres run [--preset quickstart] [--workers N] [--set section.field=value ...]
              [--listen tcp/0.0.0.0:7447]
    nsres master  --config FILE | --preset NAME  [--resume] [--connect/--listen ...]
    nsres archive [--run ID] [--data-dir runs] [--replica NAME] [--connect/--listen ...]
    nsres worker  [--run ID] [--batch 1] [--follow] [--connect/--listen ...]
    nsres router  [--listen tcp/127.0.0.1:7447]

Every option can also come from an environment variable NSRES_<OPTION> (``--data-dir`` is
NSRES_DATA_DIR), so the same start-up lines work under systemd, slurm or ssh loops.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from common.bus import BusError, ZenohArgsError
from common.config import Config, ConfigError, load_config, parse_overrides
from common.version import describe

log = logging.getLogger("nsres")


class JsonFormatter(logging.Formatter):
    """One JSON object per line, for machines."""

    def format(self, record: logging.LogRecord) -> str:
        return json.dumps(
            {
                "t": round(record.created, 3),
                "level": record.levelname,
                "logger": record.name,
                "msg": record.getMessage(),
            }
        )


def setup_logging(level: str, fmt: str) -> None:
    """Plain lines (default) or JSON lines on stderr."""
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter()
        if fmt == "json"
        else logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s", "%H:%M:%S")
    )
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=[handler], force=True)


class _AppendOverEnv(argparse._AppendAction):
    """``append`` whose first flag replaces a default taken from the environment."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        if getattr(namespace, self.dest, None) is self.default:
            setattr(namespace, self.dest, [])
        super().__call__(parser, namespace, values, option_string)


def whole_number(value: object, flag: str, least: int) -> int:
    """A flag's (or its NSRES_* variable's) value as an integer >= least, else ConfigError."""
    text = str(value).strip()
    if not text.isdigit() or int(text) < least:
        raise ConfigError(f"{flag} must be an integer >= {least}, got {value!r}")
    return int(text)


def checked_id(value: str | None, flag: str, run: bool = False) -> str:
    """A --worker-id or --replica (a --run with run=True) as the bus takes it, "" when not
    given; else ConfigError."""
    from common import wire

    if not value:
        return ""
    try:
        return wire.check_run(value, flag) if run else wire.check_id(value, flag)
    except wire.WireError as err:
        raise ConfigError(str(err)) from None


def positive_seconds(value: object, flag: str) -> float:
    """A flag's value as a finite number of seconds > 0, else ConfigError."""
    try:
        seconds = float(str(value))
    except ValueError:
        seconds = float("nan")
    if not 0 < seconds < float("inf"):
        raise ConfigError(f"{flag} must be a number of seconds > 0, got {value!r}")
    return seconds


def _env_defaults(parser: argparse.ArgumentParser) -> None:
    """Let NSRES_<DEST> environment variables provide every option's default."""
    for action in parser._actions:
        if action.dest in ("help", argparse.SUPPRESS) or not action.option_strings:
            continue
        value = os.environ.get(f"NSRES_{action.dest.upper()}")
        if value is None:
            continue
        if isinstance(action, argparse._StoreTrueAction):
            action.default = value.lower() in ("1", "true", "yes", "on")
        elif isinstance(action, argparse._AppendAction):
            action.default = [v for v in value.split(",") if v]
            action.__class__ = _AppendOverEnv  # a flag wins over the variable, not adds to it
        else:
            action.default = value


def _common(parser: argparse.ArgumentParser, zenoh_args: bool = True) -> None:
    """Options every command shares: logging, and the zenoh --connect/--listen helpers."""
    parser.add_argument(
        "--log-level", default="info", choices=["debug", "info", "warning", "error"]
    )
    parser.add_argument(
        "--log-format",
        default="plain",
        choices=["plain", "json"],
        help="plain lines, or one JSON object per line",
    )
    if zenoh_args:
        from common.bus import add_zenoh_args

        add_zenoh_args(parser)


def _experiment_args(parser: argparse.ArgumentParser, default_preset: str | None) -> None:
    """Preset, config file and overrides."""
    parser.add_argument(
        "--preset",
        default=default_preset,
        help="a preset name from configs/ or a TOML file (default: %(default)s)",
    )
    parser.add_argument("--config", help="a resolved config.toml (e.g. runs/<id>/config.toml)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field",
    )
    parser.add_argument("--run-id", help="run id (default: <preset>-<time>)")
    parser.add_argument("--generations", type=int, help="shortcut for --set run.generations=N")
    parser.add_argument("--seed", type=int, help="shortcut for --set run.seed=N")
    parser.add_argument("--out-dir", help="shortcut for --set run.out_dir=DIR")


def resolve_config(args: argparse.Namespace) -> Config:
    """Preset or config file, then overrides; the run id is filled in."""
    overrides: dict[str, object] = dict(parse_overrides(args.overrides))
    for flag, key in (
        ("generations", "run.generations"),
        ("seed", "run.seed"),
        ("out_dir", "run.out_dir"),
        ("run_id", "run.run_id"),
    ):
        if getattr(args, flag, None) is not None:
            overrides[key] = getattr(args, flag)
    if args.config:
        path = Path(args.config)
        if not path.exists():
            raise ConfigError(f"--config {path}: no such file")
        config = load_config(str(path), overrides)
    else:
        config = load_config(args.preset, overrides)
    if not config.run.run_id:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        config = config.replace(**{"run.run_id": f"{config.preset or 'run'}-{stamp}"})
    return config


def cmd_master(args: argparse.Namespace) -> int:
    """Run the master service."""
    from common.bus import zenoh_config_from_args
    from services.master.main import MasterSettings, main

    config = resolve_config(args)
    settings = MasterSettings(
        config=config,
        resume=args.resume,
        lease_s=positive_seconds(args.lease, "--lease"),
        progress=not args.no_progress,
        tensorboard=args.tensorboard,
    )
    if settings.tensorboard:
        from services.master.main import require_tensorboard

        require_tensorboard()
    main(zenoh_config_from_args(args), settings)
    return 0


def cmd_archive(args: argparse.Namespace) -> int:
    """Run the archive service."""
    from common.bus import zenoh_config_from_args
    from services.archive.main import ArchiveSettings, main

    settings = ArchiveSettings(
        run=checked_id(args.run, "--run", run=True),
        data_dir=args.data_dir,
        replica=checked_id(args.replica, "--replica"),
    )
    return main(zenoh_config_from_args(args), settings)


def cmd_worker(args: argparse.Namespace) -> int:
    """Run one worker."""
    from common.bus import zenoh_config_from_args
    from services.worker.main import WorkerSettings, main

    settings = WorkerSettings(
        run=checked_id(args.run, "--run", run=True),
        worker_id=checked_id(args.worker_id, "--worker-id"),
        batch=whole_number(args.batch, "--batch", 1),
        follow=args.follow,
    )
    return main(zenoh_config_from_args(args), settings)


def cmd_run(args: argparse.Namespace) -> int:
    """Start router, archive, master and N workers on this machine."""
    from services.launcher import launch

    config = resolve_config(args)
    workers = whole_number(args.workers, "--workers", 1) if args.workers else (os.cpu_count() or 1)
    archives = whole_number(args.archives, "--archives", 1)
    if args.tensorboard:
        from services.master.main import require_tensorboard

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
    )


def cmd_router(args: argparse.Namespace) -> int:
    """Run a zenoh router session until SIGINT/SIGTERM."""
    from services.router.main import main

    return main(args)


PLUGINS: dict[str, tuple[str, str, bool]] = {
    # name: (module with configure(parser) and run(args) -> int, help, takes zenoh args)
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
        "thesis figures (scores, KNN vs LID) of run folders",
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
        "play a checkpoint's parent, write MP4 or GIF",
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
"""Commands that live in their own module (inspection, benchmarks, experiment tools)."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The nsres argument parser; with ``only``, just that plugin's module is imported."""
    parser = argparse.ArgumentParser(
        prog="nsres",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=describe())
    sub = parser.add_subparsers(dest="command", required=True)
    commands: dict[str, tuple[Callable[[argparse.Namespace], int], str]] = {
        "run": (cmd_run, "run master, archive and workers on this machine (embedded zenoh)"),
        "master": (cmd_master, "run the master service"),
        "archive": (cmd_archive, "run the archive/novelty service"),
        "worker": (cmd_worker, "run one worker"),
        "router": (cmd_router, "run a zenoh router"),
    }
    for name, (func, help_text) in commands.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(func=func)
        _common(p, zenoh_args=name != "run")
        if name in ("run", "master"):
            _experiment_args(p, "quickstart")
            p.add_argument(
                "--resume",
                action="store_true",
                help="continue runs/<run-id>/ from its last checkpoint",
            )
            p.add_argument(
                "--tensorboard",
                action="store_true",
                help="also write TensorBoard scalars to runs/<run-id>/tensorboard/",
            )
        if name == "run":
            p.add_argument("--workers", help="worker processes (default: one per core)")
            p.add_argument(
                "--archives", default="1", help="archive replicas (default 1; see docs/deploy.md)"
            )
            p.add_argument(
                "--listen",
                metavar="ENDPOINT",
                action="append",
                default=None,
                help="also listen here so others can attach (status, spy, more workers), "
                "e.g. tcp/0.0.0.0:7447; the bus is open to anyone who reaches it "
                "(repeatable; env NSRES_LISTEN, comma-separated)",
            )
        if name == "master":
            p.add_argument("--lease", default="600", help="seconds a worker may hold a task")
            p.add_argument("--no-progress", action="store_true", help="no progress bar")
        if name in ("archive", "worker"):
            p.add_argument("--run", help="run id to serve (default: the newest run on the bus)")
        if name == "archive":
            p.add_argument("--data-dir", default="runs", help="folder of <run>/archive/")
            p.add_argument(
                "--replica",
                metavar="NAME",
                default="",
                help="name of this archive replica, with its data in <run>/archive-NAME/ "
                "(default: the unnamed replica, in <run>/archive/)",
            )
        if name == "worker":
            p.add_argument("--batch", default="1", help="tasks claimed at once")
            p.add_argument("--worker-id", help="id on the bus (default: host-pid-random)")
            p.add_argument(
                "--follow",
                "--keep-alive",
                dest="follow",
                action="store_true",
                help="serve run after run: when a run ends or its master goes, join the "
                "newest live run (a resumed master again; a finished run never); leave only "
                "on SIGINT/SIGTERM. With --run, wait for that run's master to come back. "
                "--keep-alive is its old name",
            )
        _env_defaults(p)
    for name, (module, help_text, zenoh_args) in PLUGINS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is not None and name != only:
            continue  # light commands do not pay for the imports of heavy ones
        _common(p, zenoh_args=zenoh_args)
        mod = importlib.import_module(module)
        mod.configure(p)
        p.set_defaults(func=mod.run)
        _env_defaults(p)
    return parser


def _command(argv: list[str]) -> str | None:
    """The subcommand named in argv, if any (the first argument that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    """Parse argv, run the command, return its exit code (usable in-process)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command(argv)).parse_args(argv)
    setup_logging(args.log_level, args.log_format)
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


def console() -> None:
    """The nsres console script: run main, then leave without interpreter teardown.

    Every session is closed by the time main returns; skipping teardown avoids a many-second
    wait in zenoh's native shutdown when a process held many links.
    """
    code = main()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    console()
