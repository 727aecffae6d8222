"""The arguments every nsres command shares, declared once.

Logging options, the zenoh options (``common.bus.add_zenoh_args``), the experiment options
of ``run`` and ``master``, and the checks that turn a flag's text into a value with a
one-line error. ``env_defaults`` lets an ``NSRES_<OPTION>`` variable give any option's
default, so start-up lines under systemd, slurm or compose stay short.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from common.config import Config, ConfigError, config_difference, load_config, parse_overrides
from common.storage.runfiles import RunFiles, say_other_code
from common.storage.runfolder import check_generations

__all__ = [
    "AppendOverEnv",
    "JsonFormatter",
    "add_resume_options",
    "check_env",
    "check_env_values",
    "checked_id",
    "common_options",
    "config_file",
    "default_run_id",
    "duration",
    "env_defaults",
    "experiment_options",
    "integer",
    "positive_seconds",
    "resolve_config",
    "resumed_config",
    "setup_logging",
    "source",
    "whole_number",
]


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
    """Plain lines (default) or JSON lines on stderr; with ``RUST_LOG`` set (``error``,
    ``zenoh=debug``, ...), zenoh's own log too, in its format and on stdout (where zenoh
    writes it): what its transport did, such as a session it closed because pushes to it
    were blocked."""
    if os.environ.get("RUST_LOG"):
        import zenoh

        if not sys.stdout.isatty():
            os.environ.setdefault("NO_COLOR", "1")  # plain lines in a log file, not ANSI codes
        zenoh.try_init_log_from_env()
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter()
        if fmt == "json"
        else logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s", "%H:%M:%S")
    )
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=[handler], force=True)


class AppendOverEnv(argparse._AppendAction):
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


def source(flag: str, value: object) -> str:
    """How an error names where value came from: the flag, or ``NSRES_X (--x)`` when the
    flag's NSRES_* variable holds that value (``env_defaults`` made it the default)."""
    name = "NSRES_" + flag.lstrip("-").replace("-", "_").upper()
    if os.environ.get(name) == str(value):
        return f"{name} ({flag})"
    return flag


def error_line(err: Exception) -> str:
    """An error as one line that names its path: an OSError the system raised as 'PATH:
    reason' (a folder without permission, a name too long), any other as it says itself."""
    if isinstance(err, OSError) and err.errno is not None:
        where = f"{err.filename}: " if err.filename else ""
        return f"{where}{err.strerror or err}"
    return str(err)


def whole_number(value: object, flag: str, least: int) -> int:
    """A flag's (or its NSRES_* variable's) value as an integer >= least, else ConfigError."""
    text = str(value).strip()
    if not text.isdigit() or int(text) < least:
        raise ConfigError(f"{source(flag, value)} must be an integer >= {least}, got {value!r}")
    return int(text)


def checked_id(value: str | None, flag: str, run: bool = False) -> str:
    """A --worker-id or --replica (a --run with run=True) as the bus takes it, "" when not
    given; else ConfigError."""
    from common import wire

    if not value:
        return ""
    try:
        label = source(flag, value)
        return wire.check_run(value, label) if run else wire.check_id(value, label)
    except wire.WireError as err:
        raise ConfigError(str(err)) from None


def positive_seconds(value: object, flag: str) -> float:
    """A flag's value as a finite number of seconds > 0, else ConfigError."""
    try:
        seconds = float(str(value))
    except ValueError:
        seconds = float("nan")
    if not 0 < seconds < float("inf"):
        raise ConfigError(f"{source(flag, value)} must be a number of seconds > 0, got {value!r}")
    return seconds


def duration(text: str) -> float:
    """An argparse type: a finite number of seconds > 0 (not nan, not inf)."""
    try:
        return positive_seconds(text, "it")
    except ConfigError:
        raise argparse.ArgumentTypeError(
            f"must be a finite number of seconds > 0, got {text!r}"
        ) from None


def integer(least: int, most: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer >= least (and <= most, if given)."""

    def parse(text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            value = least - 1
        if value < least or (most is not None and value > most):
            span = f">= {least}" if most is None else f"in {least}..{most}"
            raise argparse.ArgumentTypeError(f"must be an integer {span}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


TRUE, FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")
"""The words an NSRES_* variable of an on/off flag may say."""

ENV_PROBLEM = "env_problem"
"""The namespace entry that holds what is wrong with an NSRES_* variable (``check_env_values``)."""


def env_defaults(parser: argparse.ArgumentParser) -> None:
    """Let NSRES_<DEST> environment variables provide every option's default.

    A value goes through the option's own type and choices, as on the command line; one that
    fails is left out and said by ``check_env_values``, naming the variable. An empty
    variable is as if unset (compose passes ``NSRES_RUN_ID=`` for "no id"), and a variable
    that is set stands for a required option.
    """
    problems: list[str] = []
    for action in parser._actions:
        if action.dest in ("help", argparse.SUPPRESS) or not action.option_strings:
            continue
        name = f"NSRES_{action.dest.upper()}"
        value = os.environ.get(name)
        if not value:
            continue
        action.required = False
        try:
            _env_default(parser, action, value)
        except argparse.ArgumentError as err:
            problems.append(f"{name}={value}: {action.option_strings[-1]}: {err.message}")
    if problems:
        parser.set_defaults(**{ENV_PROBLEM: problems[0]})


def _env_default(parser: argparse.ArgumentParser, action: argparse.Action, value: str) -> None:
    """Make value (an NSRES_* variable's) the action's default, or raise ArgumentError."""
    if isinstance(action, argparse._StoreTrueAction):
        if value.lower() not in TRUE + FALSE:
            raise argparse.ArgumentError(action, f"expected one of {', '.join(TRUE + FALSE)}")
        action.default = value.lower() in TRUE
    elif isinstance(action, argparse._AppendAction):
        action.default = [_checked(parser, action, v) for v in _items(action, value) if v]
        action.__class__ = AppendOverEnv  # a flag wins over the variable, not adds to it
    else:
        action.default = _checked(parser, action, value)


OVERRIDE_START = re.compile(r",(?=\s*[A-Za-z_]\w*\.[A-Za-z_]\w*\s*=)")
"""A comma that begins another SECTION.FIELD=VALUE in NSRES_OVERRIDES (a list value, such as
policy.hidden=8,8, keeps its own commas)."""


def _items(action: argparse.Action, value: str) -> list[str]:
    """A repeatable option's comma-separated variable as its items."""
    if action.dest == "overrides":
        return OVERRIDE_START.split(value)
    return value.split(",")


def _checked(parser: argparse.ArgumentParser, action: argparse.Action, text: str) -> Any:
    """text converted by the action's type and checked against its choices, as argparse
    does for a flag's value (ArgumentError if it fails)."""
    value = parser._get_value(action, text)
    parser._check_value(action, value)
    return value


def check_env_values(args: argparse.Namespace, command: str) -> None:
    """Exit 2 with one line if an NSRES_* variable of this command holds a bad value."""
    problem = getattr(args, ENV_PROBLEM, None)
    if problem is not None:
        print(f"{command}: {problem}", file=sys.stderr)
        raise SystemExit(2)


def common_options(parser: argparse.ArgumentParser, zenoh_args: bool = True) -> None:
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


def experiment_options(parser: argparse.ArgumentParser, default_preset: str | None) -> None:
    """Preset, config file and overrides."""
    parser.add_argument(
        "--preset",
        help=f"a preset name from configs/ or a TOML file (default: {default_preset})",
    )
    parser.set_defaults(default_preset=default_preset)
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


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    """The config fields the command line sets: --set, then its shortcuts."""
    overrides: dict[str, object] = dict(parse_overrides(args.overrides))
    for flag, key in (
        ("generations", "run.generations"),
        ("seed", "run.seed"),
        ("out_dir", "run.out_dir"),
        ("run_id", "run.run_id"),
    ):
        if getattr(args, flag, None) is not None:
            overrides[key] = getattr(args, flag)
    return overrides


def resolve_config(args: argparse.Namespace) -> Config:
    """Preset or config file, then overrides; the run id is filled in. With --resume, the
    run's own config.toml with the changes a resumed run may take (``resumed_config``)."""
    if getattr(args, "run_id", None) == "":
        raise ConfigError("--run-id is empty: give a run id, or leave it out for <preset>-<time>")
    args = argparse.Namespace(**{**vars(args), "preset": _preset_flag(args)})
    if getattr(args, "resume", False):
        return check_env(resumed_config(args))
    config = load_config(_fresh_source(args), _overrides(args))
    if not config.run.run_id:
        config = config.replace(**{"run.run_id": default_run_id(config.preset or "run")})
    return check_env(config)


def _fresh_source(args: argparse.Namespace) -> str:
    """What a fresh run's config is loaded from: --config's file, else the preset."""
    if not args.config:
        return _preset(args.preset or args.default_preset)
    if args.preset:
        raise ConfigError(
            f"--config {args.config} and --preset {args.preset} name two configs: give one"
        )
    path = config_file(Path(args.config), "--config")
    say_other_code(path)
    return str(path)


def _preset_flag(args: argparse.Namespace) -> str | None:
    """--preset, or None when it is only NSRES_PRESET's value and --config is given: the flag
    wins over the variable (the master that nsres run starts with --config inherits it)."""
    if args.config and args.preset == os.environ.get("NSRES_PRESET"):
        return None
    return args.preset


def _preset(preset: str) -> str:
    """A preset name as it is, or a preset file once ``config_file`` has checked it (and
    ``say_other_code`` has said whether other nsres code wrote it)."""
    if "/" in preset or (preset.endswith(".toml") and Path(preset).exists()):
        say_other_code(config_file(Path(preset), "--preset"))
    return preset


def config_file(path: Path, flag: str) -> Path:
    """path, once it is a readable TOML file whose name ends in .toml; else a ConfigError
    that says what it is instead."""
    if not path.exists():
        raise ConfigError(f"{flag} {path}: no such file")
    if path.is_dir():
        inside = path / "config.toml"
        hint = f"; the run's config is {inside}" if inside.is_file() else ""
        raise ConfigError(f"{flag} {path}: a directory, not a config file{hint}")
    if not path.is_file():
        raise ConfigError(f"{flag} {path}: not a regular file")
    try:
        tomllib.loads(path.read_text())
    except OSError as err:
        raise ConfigError(f"{flag} {path}: cannot read it: {err.strerror or err}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"{flag} {path}: not a TOML file ({err})") from None
    if path.suffix != ".toml":
        raise ConfigError(f"{flag} {path}: the name of a config file ends in .toml")
    return path


def id_part(name: str, room: int, fallback: str) -> str:
    """name made a valid part of a run id: any run of characters other than letters,
    digits, '_' and '-' becomes one '-', cut to room characters (fallback if none are left)."""
    part = re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-")[:room]
    return part.strip("-") or fallback


def default_run_id(preset: str) -> str:
    """'<preset>-<time>', the preset's name made a valid run id (``id_part``) of at most 64."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{id_part(preset, 64 - len(stamp) - 1, 'run')}-{stamp}"


def check_env(config: Config) -> Config:
    """The config, once this machine can build the env it names, that env can feed its
    policy and BC, and that policy's θ fits the wire and the noise table: else a ConfigError
    line, before any service starts or any run folder is made (the master would die on it)."""
    from common.episodes.bc import make_recorder
    from common.episodes.envs import env_of, policy_kind
    from common.episodes.layout import check_theta_size, theta_size

    try:
        env = env_of(config.env)
    except ValueError as err:
        raise ConfigError(f"env.id: {err}") from None
    novelty = config.novelty
    try:
        kind = policy_kind(config.policy.kind, env)
        make_recorder(novelty.bc, env, config.env.timestep_limit, novelty.trajectory_points,
                      novelty.bc_custom)  # fmt: skip
    except ValueError as err:
        raise ConfigError(f"env.id = {config.env.id!r}: {err}") from None
    hidden = config.policy.hidden  # counted without torch (setup.check_policy_size needs it)
    check_theta_size(config, theta_size(kind, env.observation_shape, env.num_actions, hidden))
    return config


RESUMABLE = ("preset", "run.generations", "run.out_dir", "run.run_id")
"""What --resume may set: how long the run goes on, and where its folder is."""


def resumed_config(args: argparse.Namespace) -> Config:
    """The config.toml of the run that --resume continues, with more generations if asked.

    The run is --config's run folder copy, or --run-id's under --out-dir, or the one the
    --preset line or the experiment file --config names (the same command again with
    --resume). Any other change is refused in one line: a resumed run keeps the config it
    started with.
    """
    fresh = _fresh_for_resume(args)
    path = _resumed_path(args, fresh)
    if not path.is_file():
        raise ConfigError(
            f"--resume: no run at {path.parent} (no config.toml); check --run-id and --out-dir,"
            " or start a new run without --resume"
        )
    stored = RunFiles(path.parent).load_config()
    asked = stored.replace(**_overrides(args)) if fresh is None else fresh
    asked = asked.replace(**{"run.out_dir": stored.run.out_dir, "run.run_id": stored.run.run_id})
    difference = config_difference(stored, asked, RESUMABLE, (f"in {path}", "asked"))
    if difference is not None:
        raise ConfigError(
            f"--resume: a resumed run keeps its config ({difference}); only run.generations"
            " may change"
        )
    check_generations(RunFiles(path.parent), asked.run.generations)
    return stored.replace(
        **{
            "run.generations": asked.run.generations,
            "run.out_dir": str(path.parent.parent),
            "run.run_id": path.parent.name,
        }
    )


def _fresh_for_resume(args: argparse.Namespace) -> Config | None:
    """The config the command line would start afresh, which --resume checks against the
    run's own: --preset's, or --config's when it names an experiment file rather than a run
    folder's config.toml. None for a run folder's copy (or no file), which is the run."""
    if args.config and args.preset:
        raise ConfigError("--resume: give --config runs/<id>/config.toml or --preset, not both")
    if args.preset:
        return load_config(_preset(args.preset), _overrides(args))
    path = Path(args.config) if args.config else None
    if path is None or not path.exists():
        return None
    config_file(path, "--config")
    if path.name == "config.toml":
        return None
    return load_config(_fresh_source(args), _overrides(args))  # as a fresh start reads it


def _resumed_path(args: argparse.Namespace, fresh: Config | None) -> Path:
    """runs/<id>/config.toml of the run --resume names (see ``resumed_config``)."""
    if args.config and fresh is None:
        return Path(args.config)
    run_id = args.run_id or (fresh.run.run_id if fresh is not None else "")
    if not run_id:
        raise ConfigError(
            "--resume needs --run-id (the run to continue) or --config runs/<id>/config.toml"
        )
    out_dir = args.out_dir or (fresh.run.out_dir if fresh is not None else "runs")
    return Path(out_dir) / run_id / "config.toml"


def add_resume_options(parser: argparse.ArgumentParser) -> None:
    """--resume and --tensorboard, which run and master share."""
    parser.add_argument(
        "--resume", action="store_true", help="continue runs/<run-id>/ from its last checkpoint"
    )
    parser.add_argument(
        "--tensorboard",
        action="store_true",
        help="also write TensorBoard scalars to runs/<run-id>/tensorboard/",
    )
