"""Episodes of a checkpoint's parent, as the run played them: ``nsres replay`` and ``nsres eval``.

The same env settings, VBN reference batch and greedy actions as the run; Atari screens can
be handed to a callback for a video.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.storage.runfiles import RunFiles

if TYPE_CHECKING:  # torch, ALE and OpenCV load only when a checkpoint is played
    from common.episodes.envs import AtariEnv
    from common.episodes.rollout import EpisodeResult

__all__ = ["CheckpointPlayer"]


class _FrameTap:
    """An env that passes everything through and hands each screen to a callback."""

    def __init__(self, env: AtariEnv, on_frame: Callable[[np.ndarray, float], None]) -> None:
        self._env, self._on_frame, self._return = env, on_frame, 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, seed: int) -> np.ndarray:
        """Reset the env; the first screen goes to the callback."""
        obs = self._env.reset(seed)
        self._return = 0.0
        self._on_frame(self._env.ale.getScreenRGB(), self._return)
        return obs

    def step(self, action: np.ndarray | int) -> tuple[np.ndarray, float, bool]:
        """Step the env; the screen after the step goes to the callback."""
        obs, reward, done = self._env.step(action)
        self._return += reward
        self._on_frame(self._env.ale.getScreenRGB(), self._return)
        return obs, reward, done


class CheckpointPlayer:
    """Plays the unperturbed θ of one parent of a run's checkpoint, as evaluation episodes do."""

    def __init__(
        self, run: str | Path, checkpoint: str = "best", parent: int | None = None
    ) -> None:
        from common.algorithm.noise import NoiseTable
        from common.episodes.rollout import Evaluator, env_from_config
        from common.episodes.setup import reference_batch
        from common.storage.checkpoint import load_checkpoint

        if not (Path(run) / "config.toml").is_file():
            raise ValueError(f"{run}: not a run folder (no config.toml in it)")
        files = RunFiles(run)
        self.config = files.load_config()
        path = {"best": files.best, "latest": files.latest}.get(checkpoint, Path(checkpoint))
        self.state, self.extra = load_checkpoint(path)
        self.checkpoint = path
        self.parent = self._choose_parent(parent)
        self.theta = self.state.parents[self.parent].theta
        env = env_from_config(self.config)
        # Sign-0 episodes never read the noise table: a minimal one spares building 128 MiB.
        noise = NoiseTable(self.config.strategy.noise_seed, 1024)
        self.evaluator = Evaluator(self.config, reference_batch(self.config, env), noise)

    def _choose_parent(self, parent: int | None) -> int:
        """The given parent, else the one with the best evaluation return (ties: extra's)."""
        count = len(self.state.parents)
        if parent is not None:
            if not 0 <= parent < count:
                raise ValueError(f"parent {parent} out of range: the checkpoint has {count}")
            return parent
        returns = [p.eval_return for p in self.state.parents]
        best = max(returns)
        hinted = self.extra.get("parent")
        if isinstance(hinted, int) and 0 <= hinted < count and returns[hinted] == best:
            return hinted
        return int(np.argmax(returns))

    @property
    def is_atari(self) -> bool:
        """Whether the env has an ALE screen to record."""
        from common.episodes.envs import AtariEnv

        return isinstance(self.evaluator.env, AtariEnv)

    def play(
        self, seed: int, on_frame: Callable[[np.ndarray, float], None] | None = None
    ) -> EpisodeResult:
        """One episode from seed; on_frame(rgb, return so far) gets every screen (Atari only).

        The episode is exactly an evaluation episode (sign 0) of Evaluator.evaluate.
        """
        from common.algorithm.tasks import Task

        ev = self.evaluator
        task = Task(0, 0, 0, int(seed))
        if on_frame is None:
            return ev.evaluate(self.theta, task, self.config.strategy.sigma)
        from common.episodes.envs import AtariEnv

        env = ev.env
        if not isinstance(env, AtariEnv):
            raise ValueError(
                f"replay records ALE screens; env {self.config.env.id!r} is not an Atari game"
            )
        ev.env = _FrameTap(env, on_frame)  # the very same evaluate(), watched from outside
        try:
            return ev.evaluate(self.theta, task, self.config.strategy.sigma)
        finally:
            ev.env = env
