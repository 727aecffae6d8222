"""Speed of the maze env under random actions, alone and through gym.make and GymEnv."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from common.episodes.maze import ENV_ID, HardMazeEnv

__all__ = ["benchmark"]


def benchmark(steps: int = 200_000, seed: int = 0, wrapped: bool = False) -> float:
    """Steps per second of the env under random actions (``wrapped``: via gym.make/GymEnv)."""
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 2)).astype(np.float32)
    if wrapped:
        from common.episodes.envs import GymEnv

        env: Any = GymEnv(ENV_ID)
        reset, step = (lambda: env.reset(seed)), env.step
    else:
        env = HardMazeEnv()
        reset, step = (lambda: env.reset(seed=seed)), env.step
    reset()
    start = time.perf_counter()
    for action in actions:
        if step(action)[2]:
            reset()
    return steps / (time.perf_counter() - start)
