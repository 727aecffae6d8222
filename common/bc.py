"""Behaviour characterisations (BCs): what an episode did, summarised for novelty (§3.3, §4.1).

A recorder is its own small interface, apart from env and policy: ``reset`` at the start of
an episode, ``step`` after every agent step, ``result`` at the end. For Atari the thesis' BC
is the sequence of 128-byte RAM states, one per agent step, in a preallocated buffer.
Defaults: ``ram-sequence`` for Atari, ``final-obs`` (the last observation, float32) otherwise.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from common.config import BCKind
from common.envs import AtariEnv

__all__ = ["BCRecorder", "FinalObservation", "RamFinal", "RamSequence", "make_recorder"]


class BCRecorder(Protocol):
    """Collects one episode's BC."""

    def reset(self, env: object, obs: np.ndarray) -> None:
        """Start a new episode."""

    def step(self, env: object, obs: np.ndarray) -> None:
        """Record the state after one agent step."""

    def result(self) -> np.ndarray:
        """The episode's BC, a fresh array."""


class RamSequence:
    """The (T, 128) uint8 sequence of RAM states after each agent step (§4.1)."""

    def __init__(self, limit: int, ram_size: int = 128) -> None:
        self.buffer = np.zeros((limit, ram_size), dtype=np.uint8)
        self.steps = 0
        self.first = np.zeros(ram_size, dtype=np.uint8)

    def reset(self, env: AtariEnv, obs: np.ndarray) -> None:
        """Forget the previous episode; keep the reset RAM for zero-step episodes."""
        self.steps = 0
        self.first[:] = env.ram

    def step(self, env: AtariEnv, obs: np.ndarray) -> None:
        """Copy the current RAM into the next row."""
        self.buffer[self.steps] = env.ram
        self.steps += 1

    def result(self) -> np.ndarray:
        """RAM rows of this episode; an episode with no step gives its reset RAM."""
        return self.buffer[: self.steps].copy() if self.steps else self.first[None].copy()


class RamFinal:
    """The last RAM state only (128 uint8)."""

    def __init__(self) -> None:
        self.ram: np.ndarray | None = None

    def reset(self, env: AtariEnv, obs: np.ndarray) -> None:
        """Start from the reset RAM."""
        self.ram = env.ram

    def step(self, env: AtariEnv, obs: np.ndarray) -> None:
        """Nothing to store per step: the env's RAM buffer always holds the latest state."""
        self.ram = env.ram

    def result(self) -> np.ndarray:
        """A copy of the final RAM."""
        return np.array(self.ram, dtype=np.uint8)


class FinalObservation:
    """The final observation as float32 (default BC for non-Atari envs)."""

    def __init__(self) -> None:
        self.obs: np.ndarray | None = None

    def reset(self, env: object, obs: np.ndarray) -> None:
        """Start from the reset observation."""
        self.obs = obs

    def step(self, env: object, obs: np.ndarray) -> None:
        """Keep a reference to the newest observation."""
        self.obs = obs

    def result(self) -> np.ndarray:
        """A float32 copy of the final observation, flattened."""
        return np.array(self.obs, dtype=np.float32).reshape(-1)


def make_recorder(kind: BCKind, env: object, timestep_limit: int) -> BCRecorder:
    """The recorder for kind; RAM kinds need an Atari env."""
    if kind == BCKind.AUTO:
        kind = BCKind.RAM_SEQUENCE if isinstance(env, AtariEnv) else BCKind.FINAL_OBS
    if kind in (BCKind.RAM_SEQUENCE, BCKind.RAM_FINAL) and not isinstance(env, AtariEnv):
        raise ValueError(f"novelty.bc = {kind.value!r} needs an Atari env (it reads the RAM)")
    if kind == BCKind.RAM_SEQUENCE:
        return RamSequence(timestep_limit, env.ram.size)
    if kind == BCKind.RAM_FINAL:
        return RamFinal()
    return FinalObservation()
