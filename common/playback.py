"""Episodes of a checkpoint's parent, as the run played them: ``nsres replay`` and ``nsres eval``.

The same env settings, VBN reference batch and greedy actions as the run; Atari screens can
be handed to a callback for a video.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.config import Config, ConfigError
from common.storage.runfiles import RESUMABLE, RunFiles

if TYPE_CHECKING:  # torch, ALE and OpenCV load only when a checkpoint is played
    from common.algorithm.strategy import State
    from common.episodes.envs import AtariEnv, GymEnv
    from common.episodes.rollout import EpisodeResult

__all__ = ["CheckpointPlayer", "StatePlayer", "config_change"]

log = logging.getLogger("nsres.playback")


def config_change(now: Config, started: Config) -> str | None:
    """The first field where a run's config.toml differs from the config it started with,
    as 'key: now, at start', or None; the fields a resumed run may change do not count."""
    a, b = _flat(now.to_dict()), _flat(started.to_dict())
    for key in sorted(set(a) | set(b)):
        if key not in RESUMABLE and a.get(key) != b.get(key):
            return f"{key}: {a.get(key)!r} in config.toml, {b.get(key)!r} at start"
    return None


def _flat(data: dict[str, Any]) -> dict[str, Any]:
    """A config's dict with one 'section.field' key per field."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat |= {f"{key}.{field}": v for field, v in value.items()}
        else:
            flat[key] = value
    return flat


class _FrameTap:
    """An env that passes everything through and hands each screen to a callback."""

    def __init__(
        self, env: AtariEnv | GymEnv, on_frame: Callable[[np.ndarray, float], None]
    ) -> None:
        self._env, self._on_frame, self._return = env, on_frame, 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, seed: int) -> np.ndarray:
        """Reset the env; the first screen goes to the callback."""
        obs = self._env.reset(seed)
        self._return = 0.0
        self._on_frame(self._env.screen(), self._return)
        return obs

    def step(self, action: np.ndarray | int) -> tuple[np.ndarray, float, bool]:
        """Step the env; the screen after the step goes to the callback."""
        obs, reward, done = self._env.step(action)
        self._return += reward
        self._on_frame(self._env.screen(), self._return)
        return obs, reward, done


class StatePlayer:
    """Plays the unperturbed θ of one parent of a state, as evaluation episodes do.

    The state of ``run_local``'s result, say (``Result.player()``); ``CheckpointPlayer``
    plays one from a run folder's checkpoint."""

    def __init__(
        self,
        config: Config,
        state: State,
        parent: int | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        from common.algorithm.noise import NoiseTable
        from common.algorithm.strategy import State
        from common.episodes.rollout import Evaluator, env_from_config
        from common.episodes.setup import reference_batch

        if not (isinstance(config, Config) and isinstance(state, State)):
            raise TypeError(
                "a player takes a Config and a State (run_local's result.config and"
                f" result.state), got {type(config).__name__} and {type(state).__name__}"
            )
        self.config, self.state, self.extra = config, state, extra or {}
        self.parent = self._choose_parent(parent)
        self.theta = self.state.parents[self.parent].theta
        env = env_from_config(self.config)
        # Sign-0 episodes never read the noise table: a minimal one spares building 128 MiB.
        noise = NoiseTable(self.config.strategy.noise_seed, 1024)
        self.evaluator = Evaluator(self.config, reference_batch(self.config, env), noise)
        have, need = self.theta.size, self.evaluator.policy.num_params
        if have != need:
            raise ValueError(self._wrong_theta(have, need))

    def _wrong_theta(self, have: int, need: int) -> str:
        """What is wrong when θ does not fit the config's policy."""
        return (
            f"the state's θ has {have} parameters, the policy of env {self.config.env.id}"
            f" needs {need}: the state is another run's"
        )

    def _choose_parent(self, parent: int | None) -> int:
        """The given parent, else the one with the best evaluation return (ties: extra's)."""
        count = len(self.state.parents)
        if parent is not None:
            if isinstance(parent, bool) or not isinstance(parent, (int, np.integer)):
                raise TypeError(f"parent is a parent's index (an int) or None, got {parent!r}")
            parent = int(parent)
            if not 0 <= parent < count:
                raise ValueError(f"parent {parent} out of range: {count} parents (0-{count - 1})")
            return parent
        returns = [p.eval_return for p in self.state.parents]
        best = max(returns)
        hinted = self.extra.get("parent")
        if isinstance(hinted, int) and 0 <= hinted < count and returns[hinted] == best:
            return hinted
        return int(np.argmax(returns))

    @property
    def env(self) -> AtariEnv | GymEnv:
        """The env the episodes play (an ALE game or a gymnasium env, as ``env_of`` makes)."""
        from common.episodes.envs import AtariEnv, GymEnv

        env = self.evaluator.env
        if not isinstance(env, (AtariEnv, GymEnv)):  # env_of makes one or the other
            raise TypeError(f"a player's env is an AtariEnv or a GymEnv, not {env!r}")
        return env

    @property
    def frame_rate(self) -> float:
        """Frames a second of a replay: 60 / frame_skip for Atari, else the env's render_fps."""
        return self.env.frame_rate

    def play(
        self, seed: int, on_frame: Callable[[np.ndarray, float], None] | None = None
    ) -> EpisodeResult:
        """One episode from seed; on_frame(rgb, return so far) gets the screen after the
        reset and after every step: the ALE screen, or the frame a gymnasium env draws (made
        with render_mode "rgb_array"; ValueError naming the env if it cannot draw one).

        The episode is exactly an evaluation episode (sign 0) of Evaluator.evaluate.
        """
        from common.algorithm.tasks import Task

        ev = self.evaluator
        task = Task(0, 0, 0, int(seed))
        if on_frame is None:
            return ev.evaluate(self.theta, task, self.config.strategy.sigma)
        env, drawing = ev.env, self.env.drawing()
        ev.env = _FrameTap(drawing, on_frame)  # the same evaluate(), watched from outside
        try:
            return ev.evaluate(self.theta, task, self.config.strategy.sigma)
        finally:
            ev.env = env
            if drawing is not env:
                drawing.close()


def _checkpoint_path(files: RunFiles, checkpoint: str | Path) -> Path:
    """The file a checkpoint argument names: the run's best.pt or latest.pt, or a file;
    ValueError listing what it may be if it is none of them (a typo, ``"bestt"``)."""
    named = {"best": files.best, "latest": files.latest}
    if isinstance(checkpoint, str) and checkpoint in named:
        return named[checkpoint]
    if isinstance(checkpoint, (str, os.PathLike)) and Path(checkpoint).is_file():
        return Path(checkpoint)
    raise ValueError(
        f"{files.root}: checkpoint {checkpoint!r} is not one: a checkpoint is 'best', 'latest'"
        " or a .pt file path"
    )


class CheckpointPlayer(StatePlayer):
    """Plays the unperturbed θ of one parent of a run's checkpoint, as evaluation episodes do."""

    def __init__(
        self, run: str | Path, checkpoint: str | Path = "best", parent: int | None = None
    ) -> None:
        from common.storage.checkpoint import load_checkpoint

        if not isinstance(run, (str, os.PathLike)):
            raise TypeError(f"a checkpoint player takes a run folder's path, got {run!r}")
        if not (Path(run) / "config.toml").is_file():
            raise ValueError(f"{run}: not a run folder (no config.toml in it)")
        files = RunFiles(run)
        self.config = files.load_config()
        path = _checkpoint_path(files, checkpoint)
        if checkpoint in ("best", "latest") and not files.checkpoints.is_dir():
            raise ValueError(
                f"{run} has no checkpoints/ folder (a copy of a run's config.toml and metrics,"
                f" as docs/results keeps?): `nsres run --config {files.config_path} --out-dir"
                " runs` plays that run again and writes its checkpoints (the same run only on"
                " the code its config.toml's [provenance] names)"
            )
        self.state, self.extra = load_checkpoint(path)
        self.checkpoint, self.files = path, files
        self._check_config(files)
        super().__init__(self.config, self.state, parent, self.extra)

    def _check_config(self, files: RunFiles) -> None:
        """Refuse a config.toml that is not the config the checkpoint was trained with."""
        started, source = self._started(files)
        if started is None:
            return  # written before checkpoints recorded their config: nothing to check
        try:
            difference = config_change(self.config, Config.from_dict(started))
        except ConfigError as err:
            log.warning("%s holds a config this nsres cannot read (%s): not checked", source, err)
            return
        if difference is None:
            return
        if self.checkpoint.resolve().parent != files.checkpoints.resolve():
            raise ValueError(
                f"{self.checkpoint} is another run's: {files.config_path} is not the config it"
                f" was trained with ({difference}, as {source} records); play it in its own"
                " run folder"
            )
        raise ValueError(
            f"{files.config_path} is not the config {self.checkpoint} was trained with"
            f" ({difference}, as {source} records); restore config.toml, or play the"
            " checkpoint in its own run folder"
        )

    def _started(self, files: RunFiles) -> tuple[dict[str, Any] | None, Path]:
        """The config the run started with, and the checkpoint that records it: this one,
        else the latest.pt beside it (best.pt does not keep it), which is the run folder's
        own unless --checkpoint names another run's file; None if neither says."""
        if isinstance(self.extra.get("config"), dict):
            return self.extra["config"], self.checkpoint
        latest = self.checkpoint.parent / files.latest.name
        if self.checkpoint == latest or not latest.is_file():
            return None, latest
        from common.storage.checkpoint import CheckpointError, load_checkpoint

        try:
            started = load_checkpoint(latest)[1].get("config")
        except CheckpointError as err:
            log.warning("%s: the run's config is not checked", err)
            return None, latest
        return (started if isinstance(started, dict) else None), latest

    def _wrong_theta(self, have: int, need: int) -> str:
        """A checkpoint of another run."""
        return (
            f"{self.checkpoint}: its θ has {have} parameters, the policy of"
            f" {self.files.config_path} (env {self.config.env.id}) needs {need}: the"
            " checkpoint is another run's"
        )
