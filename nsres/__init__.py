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
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config, ConfigError
from common.config import load_config as _load_config
from common.episodes.bc import BCRecorder, register_bc
from common.version import describe

__all__ = [
    "BCRecorder",
    "Config",
    "ConfigError",
    "FinalBC",
    "Result",
    "RunData",
    "describe",
    "load_config",
    "read_run",
    "register_bc",
    "register_env",
    "run_local",
]

Progress = bool | Callable[[dict[str, float]], None] | None


def load_config(
    preset: str | None = "quickstart", overrides: Mapping[str, Any] | None = None
) -> Config:
    """A preset (a name in configs/, a TOML file, or None for the defaults) with dotted
    overrides, e.g. ``{"run.generations": 5}``; ConfigError names a bad field."""
    return _load_config(preset, dict(overrides or {}))


@dataclass(frozen=True)
class Result:
    """What ``run_local`` returns: the metrics of every generation, and the final state."""

    config: Config
    metrics: list[dict[str, float]]
    """One dict per generation, with the columns of metrics.csv."""
    state: Any
    """The final ``common.algorithm.strategy.State`` (parents, Adam moments, RNG)."""

    def column(self, name: str) -> np.ndarray:
        """One metrics column over the generations."""
        return np.array([row[name] for row in self.metrics], dtype=np.float64)

    def to_frame(self) -> Any:
        """The metrics as a pandas DataFrame (pandas is not a dependency of nsres)."""
        return _frame(self.metrics)


def run_local(
    config: Config, progress: Progress = None, out_dir: str | Path | None = None
) -> Result:
    """Run the experiment in this process and return its metrics.

    ``progress``: True prints one line per generation, a callable gets each generation's
    metrics. ``out_dir``: also write the run folder there (config.toml, metrics.csv, the
    archive), as ``nsres run`` does, so ``nsres report`` and ``read_run`` can read it.
    """
    from common.local import run_local as _run_local
    from common.storage.archive import Archive
    from common.storage.runfiles import RunFiles
    from common.storage.runlock import run_lock

    metrics: list[dict[str, float]] = []
    files = archive = None
    with contextlib.ExitStack() as held:
        if out_dir is not None:
            if not config.run.run_id:
                raise ConfigError("run_local(out_dir=...) needs run.run_id: the folder's name")
            config = config.replace(**{"run.out_dir": str(out_dir)})
            files = RunFiles(Path(out_dir) / config.run.run_id)
            held.enter_context(run_lock(files.root, config.run.run_id))  # as nsres run does
            if files.holds_run():
                raise ConfigError(f"{files.root} already holds a run; choose another run.run_id")
            files.create(config)
            archive = Archive(files.archive_dir)
            held.callback(archive.close)

        def on_generation(_state: Any, row: dict[str, float]) -> None:
            metrics.append(dict(row))
            if files is not None:
                files.append_metrics(row)
            if callable(progress):
                progress(dict(row))
            elif progress:
                print(f"generation {int(row['generation'])}: eval {row['eval_return']:.4g}, "
                      f"best {row['best_eval_return']:.4g}", flush=True)  # fmt: skip

        state = _run_local(config, on_generation, archive)
    return Result(config, metrics, state)


@dataclass(frozen=True)
class RunData:
    """A run folder read back: its config and its metrics rows."""

    path: Path
    config: Config
    rows: list[dict[str, float]] = field(default_factory=list)
    """One dict per generation, every cell a float (NaN where a cell was empty)."""

    def column(self, name: str) -> np.ndarray:
        """One metrics column over the generations."""
        return np.array([row.get(name, math.nan) for row in self.rows], dtype=np.float64)

    def to_frame(self) -> Any:
        """The metrics as a pandas DataFrame (pandas is not a dependency of nsres)."""
        return _frame(self.rows)


def read_run(path: str | Path) -> RunData:
    """The config and metrics of one run folder (FileNotFoundError if it is not one)."""
    from common.analysis.runs import load_run

    run = load_run(path)
    names = list(run.metrics)
    rows = [{n: float(run.metrics[n][i]) for n in names} for i in range(run.generations)]
    return RunData(Path(path), run.config, rows)


def register_env(env_id: str, entry_point: str | Callable[..., Any], **kwargs: Any) -> str:
    """Register a gymnasium env (``gymnasium.register``) so ``env.id = env_id`` plays it."""
    import gymnasium as gym

    gym.register(env_id, entry_point=entry_point, **kwargs)
    return env_id


class FinalBC:
    """A BC recorder from a function of the env and the final observation (a 1-D array)."""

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
        """The summary of the final observation, as a float32 vector."""
        if self.obs is None:
            raise ValueError("FinalBC.result() before reset()")
        return np.asarray(self.summary(self.env, self.obs), dtype=np.float32).reshape(-1)


def _frame(rows: list[dict[str, float]]) -> Any:
    """rows as a pandas DataFrame, or ImportError saying how to get pandas."""
    try:
        import pandas as pd
    except ImportError:
        raise ImportError("to_frame() needs pandas: pip install pandas") from None
    return pd.DataFrame(rows)
