"""nsres from Python: configs, an experiment run in this process, and run folders read back.

    import nsres

    config = nsres.load_config("maze-nsr-es-knn", {"run.generations": 5})
    result = nsres.run_local(config, progress=True)
    result.metrics[-1]["eval_return"]      # one dict per generation, as metrics.csv has it
    run = nsres.read_run("runs/quickstart-20261220-093457")
    run.column("eval_return")              # or run.to_frame() with pandas installed

``run_local`` plays every episode in this process with the same algorithm code as the
services (``common.algorithm``): the same config and seed give the same metrics as
``nsres run`` on any number of workers. Your own environment and BC plug in by name:

    nsres.register_env("my/Corridor-v0", "my_package.envs:Corridor", max_episode_steps=200)
    nsres.register_bc("end-x", lambda: nsres.FinalBC(lambda env, obs: obs[:1]))
    config = nsres.load_config(None, {"env.id": "my/Corridor-v0", "novelty.bc_custom": "end-x"})

Both registries are this process's: to play such a run on the services, every worker must
register them too (and a worker imports an env's module only with ``--allow-entry-points``).
"""

from __future__ import annotations

import contextlib
import inspect
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.algorithm.strategy import Parent, State
from common.config import Config, ConfigError, config_difference
from common.config import load_config as _load_config
from common.episodes.bc import BCRecorder, register_bc
from common.playback import CheckpointPlayer as Player
from common.playback import StatePlayer
from common.storage.runfiles import (
    FAULT_FIELDS,
    METRIC_FIELDS,
    RESUMABLE,
    RunFiles,
    say_other_code,
)
from common.storage.runfolder import RunFlags
from common.version import describe, version

__version__ = version()

if TYPE_CHECKING:
    from common.storage.archive import Archive

__all__ = [
    "BCRecorder",
    "Config",
    "ConfigError",
    "FinalBC",
    "Parent",
    "Player",
    "Result",
    "RunData",
    "State",
    "StatePlayer",
    "Stop",
    "describe",
    "load_config",
    "read_run",
    "read_runs",
    "register_bc",
    "register_env",
    "run_local",
]

Progress = bool | Callable[[dict[str, float]], None] | None
OnGeneration = Callable[[State, dict[str, float]], None] | None
_API_FLAGS = RunFlags("resume=True", "run.run_id", "out_dir", "run.generations = ")
"""run_local's words for what the run folder's checks ask for (``common.storage.runfolder``)."""
PathOrPaths = (
    str | os.PathLike[str] | list[str | os.PathLike[str]] | tuple[str | os.PathLike[str], ...]
)


def load_config(
    preset: str | os.PathLike[str] | None = "quickstart",
    overrides: Mapping[str, Any] | None = None,
) -> Config:
    """A preset (a name in configs/, a TOML file, or None for the code's defaults, which
    are the thesis' Table 1; with no argument, ``quickstart``) with overrides: dotted keys,
    e.g. ``{"run.generations": 5}``, or a table for a section, ``{"strategy":
    {"population": 8}}``, which sets only the fields it names. ConfigError names a bad
    field."""
    if preset is not None and not isinstance(preset, (str, os.PathLike)):
        raise ConfigError(f"load_config: a preset is a name or a path, got {preset!r}")
    if overrides is not None and not isinstance(overrides, Mapping):
        raise ConfigError(
            "load_config: overrides are a dict of 'section.field' keys, e.g."
            f" {{'run.generations': 5}}; got {overrides!r}"
        )
    source = None if preset is None else os.fspath(preset)
    if source == "":  # common.config.load_config would take it for None: the defaults
        raise ConfigError(
            "load_config: the preset is empty; give a name in configs/, a TOML file's path,"
            " or None for the code's defaults"
        )
    if source is not None:
        say_other_code(source)
    return _load_config(source, dict(overrides or {}))


@dataclass(frozen=True)
class Result:
    """What ``run_local`` returns: the metrics of every generation, and the final state."""

    config: Config
    metrics: list[dict[str, float]]
    """One dict per generation, with the columns of metrics.csv (a resumed run's earlier
    generations included)."""
    state: State
    """The final state: every parent's θ (``state.parents[m].theta``), Adam moments and
    BC, the RNG, the generation; ``player()`` plays a parent's θ."""

    def column(self, name: str) -> np.ndarray:
        """One metrics column over the generations (KeyError naming the columns if unknown)."""
        return _column(self.metrics, name)

    def to_frame(self) -> Any:
        """The metrics as a pandas DataFrame (pandas is not a dependency of nsres)."""
        return _frame(self.metrics)

    def player(self, parent: int | None = None) -> StatePlayer:
        """A player of a final parent's θ (by default the one with the best evaluation
        return): ``play(seed)`` plays one evaluation episode, as ``Player`` does for a
        run folder's checkpoint."""
        return StatePlayer(self.config, self.state, parent)


class Stop(Exception):
    """Raise it in ``on_generation`` (or ``progress``) to end the run there: ``run_local``
    returns the Result so far, and a run folder stays resumable from that generation."""


def run_local(
    config: Config,
    progress: Progress = None,
    out_dir: str | os.PathLike[str] | None = None,
    resume: bool = False,
    *,
    on_generation: OnGeneration = None,
) -> Result:
    """Run the experiment in this process and return its metrics.

    ``progress``: True prints one line per generation, a callable gets each generation's
    metrics. ``on_generation(state, row)`` gets the State after each generation (every θ,
    its Adam moments and BC) with that generation's metrics; raising ``nsres.Stop`` in it
    ends the run with the Result so far, any other exception propagates; either stops the
    run after the generation's checkpoint when there is an out_dir. ``out_dir``: also write
    the run folder ``out_dir/<run.run_id>`` (config.toml, metrics.csv, the archive and the
    latest and best checkpoints), as ``nsres run`` does, so ``nsres report``, ``nsres
    replay``, ``read_run`` and ``Player`` can read it; ``run.run_id`` must be set. The env,
    policy, BC and θ are checked before the folder is made. ``resume``: go on with the run
    in that folder from its latest checkpoint (one stopped by ``Stop``, an error or
    Ctrl-C), up to ``run.generations``; the config must be the one it started with but for
    ``run.generations``, which may not be fewer than the generations done. A resumed run
    gives the same metrics and θ as one never stopped. A run stopped before its first
    checkpoint has none to resume: run it again without ``resume``.
    """
    from common.local import prepare

    config = _checked(config, progress, out_dir, resume, on_generation)
    if out_dir is not None:
        config = _in_folder(config, Path(out_dir))
    local = prepare(config)
    with contextlib.ExitStack() as held:
        files, archive, start = None, None, None
        if out_dir is not None:
            files, archive, start = _open_run_folder(config, resume, held)
        generations = _Generations(config, files, progress, on_generation)
        try:
            state = local.run(generations, archive, start)
        except Stop:
            if generations.state is None:
                raise
            state = generations.state
    return Result(config, generations.metrics, state)


@dataclass
class _Generations:
    """What run_local does after each generation: keep its metrics row (after the rows a
    resumed folder already holds), write it and the checkpoints to the run folder, and tell
    ``progress`` and ``on_generation``."""

    config: Config
    files: RunFiles | None
    progress: Progress
    on_generation: OnGeneration
    metrics: list[dict[str, float]] = field(default_factory=list)
    state: State | None = None
    """The state after the latest generation (None before the first ends)."""

    def __post_init__(self) -> None:
        if self.files is not None:
            self.metrics = [_row(row) for row in self.files.read_metrics()]

    def __call__(self, state: State, row: dict[str, float]) -> None:
        row = dict.fromkeys(FAULT_FIELDS, 0) | row  # no faults in one process
        row = {key: row[key] for key in METRIC_FIELDS if key in row} | row  # csv's order
        self.metrics.append(row)
        self.state = state
        if self.files is not None:
            from common.storage.checkpoint import save_generation

            self.files.append_metrics(row)
            extra = {"run": self.config.run.run_id, "config": self.config.to_dict()}
            save_generation(self.files, state, row, extra)
        if callable(self.progress):
            self.progress(dict(row))
        elif self.progress:
            print(f"generation {int(row['generation'])}: eval {row['eval_return']:.4g}, "
                  f"best {row['best_eval_return']:.4g}", flush=True)  # fmt: skip
        if self.on_generation is not None:
            self.on_generation(state, dict(row))


def _checked(config: Any, progress: Any, out_dir: Any, resume: bool, on_generation: Any) -> Config:
    """run_local's arguments, each checked up front; the config validated again (one built
    with ``dataclasses.replace`` skipped the checks ``load_config`` makes)."""
    if not isinstance(config, Config):
        raise ConfigError(
            f"run_local takes a Config (nsres.load_config(...)), got {type(config).__name__}"
        )
    if progress is not None and not isinstance(progress, bool) and not callable(progress):
        raise ConfigError(f"run_local: progress is True, False or a callable, got {progress!r}")
    if on_generation is not None and not callable(on_generation):
        raise ConfigError(f"run_local: on_generation is a callable, got {on_generation!r}")
    _check_call(progress, "progress(row)", 1)
    _check_call(on_generation, "on_generation(state, row)", 2)
    if out_dir is not None and not isinstance(out_dir, (str, os.PathLike)):
        raise ConfigError(f"run_local: out_dir is a folder path, got {out_dir!r}")
    if not isinstance(resume, bool):
        raise ConfigError(f"run_local: resume is True or False, got {resume!r}")
    if resume and out_dir is None:
        raise ConfigError("run_local(resume=True) needs out_dir: the folder the run is in")
    return Config.from_dict(config.to_dict())


def _check_call(hook: Any, call: str, arguments: int) -> None:
    """ConfigError now, not after the first generation, if a callable hook cannot be
    called with that many positional arguments (one whose signature Python cannot read
    passes)."""
    if not callable(hook):
        return
    try:
        signature = inspect.signature(hook)
    except (TypeError, ValueError):
        return
    try:
        signature.bind(*[None] * arguments)
    except TypeError as err:
        name = getattr(hook, "__name__", repr(hook))
        raise ConfigError(f"run_local calls {call}, and {name} cannot take that: {err}") from None


def _in_folder(config: Config, out_dir: Path) -> Config:
    """The config of a run written to out_dir, which names its folder by ``run.run_id``."""
    if not config.run.run_id:
        raise ConfigError("run_local(out_dir=...) needs run.run_id: the folder's name")
    return config.replace(**{"run.out_dir": str(out_dir)})


def _open_run_folder(
    config: Config, resume: bool, held: contextlib.ExitStack
) -> tuple[RunFiles, Archive, State | None]:
    """The run folder, locked for this run as ``nsres run`` locks it, its archive and, when
    resuming, the latest checkpoint's state (its metrics cut back to that generation). Each
    check ``nsres run`` makes comes before anything in the folder changes."""
    from common.storage.archive import Archive
    from common.storage.runfolder import check_start
    from common.storage.runlock import run_lock

    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    held.enter_context(run_lock(files.root, config.run.run_id))
    check_start(files, config, resume, _API_FLAGS)
    start = _resumed(config, files) if resume else None
    files.create(config, resume)
    archive = Archive(files.archive_dir)
    held.callback(archive.close)
    if start is not None:
        files.truncate_metrics(start.generation)
    return files, archive, start


def _resumed(config: Config, files: RunFiles) -> State:
    """The latest checkpoint's state, once its config is known to be this one, its
    generations no more than ``run.generations`` and its metrics rows and archive in the
    folder."""
    from common.storage.checkpoint import CheckpointError, load_checkpoint
    from common.storage.runfolder import check_archive, check_generations, check_metrics

    try:
        state, extra = load_checkpoint(files.latest)
    except CheckpointError as err:
        raise ConfigError(f"resume: {err}") from None
    started = Config.from_dict(extra["config"]) if "config" in extra else config
    difference = config_difference(config, started, RESUMABLE, ("now", "at start"))
    if difference is not None:
        raise ConfigError(f"resume: not the config run {config.run.run_id!r} started with:"
                          f" {difference}")  # fmt: skip
    check_generations(files, config.run.generations, state.generation, _API_FLAGS)
    check_metrics(files, state.generation, _API_FLAGS)
    check_archive(files, state.archive_size, state.generation, _API_FLAGS)
    return state


def _row(row: dict[str, str]) -> dict[str, float]:
    """A metrics.csv row as the numbers it was written from: an int where the cell is one
    (``generation``, ``parent``, counts, as in the rows a run makes), else a float (NaN where
    the cell is empty), so a resumed run's rows read as an uninterrupted run's."""
    return {key: _number(value) for key, value in row.items()}


def _number(cell: str) -> float:
    """A cell's int, or its float (floats are written with a point or an exponent)."""
    try:
        return int(cell)
    except ValueError:
        return float(cell) if cell != "" else math.nan


def _column(rows: list[dict[str, float]], name: str) -> np.ndarray:
    """One column of metrics rows, or KeyError naming the columns there are."""
    if rows and name not in rows[0]:
        raise KeyError(f"no metrics column {name!r}; the columns: {', '.join(rows[0])}")
    return np.array([row.get(name, math.nan) for row in rows], dtype=np.float64)


@dataclass(frozen=True)
class RunData:
    """A run folder read back: its config and its metrics rows."""

    path: Path
    config: Config
    rows: list[dict[str, float]] = field(default_factory=list)
    """One dict per generation, every cell a float (NaN where a cell was empty)."""

    def column(self, name: str) -> np.ndarray:
        """One metrics column over the generations (KeyError naming the columns if unknown)."""
        return _column(self.rows, name)

    def to_frame(self) -> Any:
        """The metrics as a pandas DataFrame (pandas is not a dependency of nsres)."""
        return _frame(self.rows)


def read_runs(*paths: PathOrPaths) -> list[RunData]:
    """Every run under paths, each a run folder or a folder of run folders (as ``nsres
    report`` takes them), or a list of them (``glob.glob``'s); FileNotFoundError naming a
    path that holds none, TypeError naming one that is not a path."""
    from common.analysis.runs import find_runs

    return [_run_data(run) for run in find_runs(_flat_paths(paths))]


def _flat_paths(paths: tuple[Any, ...]) -> list[Path]:
    """read_runs' arguments as one list of paths, a list or tuple given among them flattened."""
    flat: list[Path] = []
    for given in paths:
        for path in given if isinstance(given, (list, tuple)) else [given]:
            if not isinstance(path, (str, os.PathLike)):
                raise TypeError(f"read_runs takes run folders' paths (or lists of them), got"
                                f" {path!r:.80}")  # fmt: skip
            flat.append(Path(path))
    return flat


def read_run(path: str | Path) -> RunData:
    """The config and metrics of one run folder (``nsres run``'s or ``run_local``'s):
    FileNotFoundError if it is not one, ValueError if its metrics.csv is not one nsres
    wrote, ConfigError if its config.toml is bad."""
    from common.analysis.runs import load_run

    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"read_run takes a run folder's path, got {path!r}")
    return _run_data(load_run(path))


def _run_data(run: Any) -> RunData:
    """A ``common.analysis.runs.Run`` as the API's RunData."""
    names = list(run.metrics)
    rows = [{n: float(run.metrics[n][i]) for n in names} for i in range(run.generations)]
    return RunData(run.path, run.config, rows)


def register_env(env_id: str, entry_point: str | Callable[..., Any], **kwargs: Any) -> str:
    """Register a gymnasium env (``gymnasium.register``) so ``env.id = env_id`` plays it.

    ``entry_point`` is the env's class (or a function that makes it) or a ``"module:Name"``
    string; ``kwargs`` are gymnasium's (``max_episode_steps=...``). An id that names an ALE
    game (``Pong-v1``) is refused: ``env.id`` would play the game. Give it a namespace.
    """
    import gymnasium as gym

    from common.episodes.envs import atari_game

    if not isinstance(env_id, str) or not re.fullmatch(r"([\w:-]+/)?[\w:.-]+?(-v\d+)?", env_id):
        raise ConfigError(f"register_env: an env id is like 'my/Corridor-v0', got {env_id!r}")
    if not callable(entry_point) and not (
        isinstance(entry_point, str) and re.fullmatch(r"[\w.]+:[\w.]+", entry_point)
    ):
        raise ConfigError(
            "register_env: entry_point is the env's class, a function that makes it, or"
            f" 'module:Name'; got {entry_point!r:.60}"
        )
    if (game := atari_game(env_id)) is not None:
        raise ConfigError(
            f"register_env: {env_id!r} names the ALE game {game!r}, which env.id would play;"
            f" register it under a namespace, e.g. 'my/{env_id}'"
        )
    gym.register(env_id, entry_point=entry_point, **kwargs)
    return env_id


class FinalBC:
    """A BC recorder from ``summary(env, obs)`` at the episode's end: ``env`` is nsres's
    wrapper of your env (your env itself is ``env.unwrapped``), ``obs`` the last
    observation as the policy saw it (float32, scaled onto [-1, 1] where the observation
    space is bounded). The summary is the BC: a 1-D array of finite numbers, as wide in
    every episode; it is kept as float32."""

    def __init__(self, summary: Callable[[Any, np.ndarray], np.ndarray]) -> None:
        self.summary = summary
        self.env: Any = None
        self.obs: np.ndarray | None = None

    def reset(self, env: Any, obs: np.ndarray) -> None:
        """Start an episode."""
        self.env, self.obs = env, obs

    def step(self, env: Any, obs: np.ndarray) -> None:
        """Keep the newest observation."""
        self.obs = obs

    def result(self) -> np.ndarray:
        """The summary of the final observation, as a new float32 vector (never the
        observation's own buffer, which an env may reuse in the next episode)."""
        if self.obs is None:
            raise ValueError("FinalBC.result() before reset()")
        with np.errstate(over="ignore"):  # beyond float32: inf, which the BC check names
            summary = self.summary(self.env, self.obs)
            return np.array(summary, dtype=np.float32, copy=True).reshape(-1)


def _frame(rows: list[dict[str, float]]) -> Any:
    """rows as a pandas DataFrame, or ImportError saying how to get pandas."""
    try:
        import pandas as pd
    except ImportError:
        raise ImportError("to_frame() needs pandas: pip install pandas") from None
    return pd.DataFrame(rows)
