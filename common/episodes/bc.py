"""Behaviour characterisations (BCs): what an episode did, summarised for novelty (§3.3, §4.1).

A recorder is its own small interface, apart from env and policy: ``reset`` at the start of
an episode, ``step`` after every agent step, ``result`` at the end. For Atari the thesis' BC
is the sequence of 128-byte RAM states, one per agent step, in a preallocated buffer.
An env may also define its own BC: ``env-behaviour`` reads ``env.behaviour()`` when the
episode ends (the maze of ``common.episodes.maze`` gives its final (x, y), Lehman & Stanley 2011).
Defaults: ``ram-sequence`` for Atari, ``env-behaviour`` for an env that offers one,
``final-obs`` (the last observation, float32) otherwise. Every float BC is a 1-D float32
vector, which the wire format and the archive take as they are.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from common.config import BCKind
from common.episodes.envs import AtariEnv

__all__ = [
    "BCRecorder",
    "EnvBehaviour",
    "FinalObservation",
    "RamFinal",
    "RamSequence",
    "make_recorder",
]


class BCRecorder(Protocol):
    """Collects one episode's BC."""

    def reset(self, env: Any, obs: np.ndarray) -> None:
        """Start a new episode (env is the kind make_recorder matched it to)."""

    def step(self, env: Any, obs: np.ndarray) -> None:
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


class EnvBehaviour:
    """The env's own behaviour vector at the end of the episode, as float32 (e.g. final x, y)."""

    def __init__(self) -> None:
        self.env: object | None = None

    def reset(self, env: object, obs: np.ndarray) -> None:
        """Remember the env whose behaviour() is read at the end."""
        self.env = env

    def step(self, env: object, obs: np.ndarray) -> None:
        """Nothing to store per step: the env holds its current behaviour."""

    def result(self) -> np.ndarray:
        """A float32 copy of env.behaviour(), flattened."""
        behaviour = getattr(self.env, "behaviour", None)
        if behaviour is None:
            raise ValueError("EnvBehaviour.result() before reset() with an env that has one")
        return np.array(behaviour(), dtype=np.float32).reshape(-1)


def _has_behaviour(env: object) -> bool:
    """Whether env offers its own BC (a callable ``behaviour``, as GymEnv exposes)."""
    return callable(getattr(env, "behaviour", None))


def make_recorder(kind: BCKind, env: object, timestep_limit: int) -> BCRecorder:
    """The recorder for kind; RAM kinds need an Atari env, env-behaviour an env that has one."""
    if kind == BCKind.AUTO:
        kind = BCKind.RAM_SEQUENCE if isinstance(env, AtariEnv) else BCKind.FINAL_OBS
        kind = BCKind.ENV_BEHAVIOUR if _has_behaviour(env) else kind
    if kind in (BCKind.RAM_SEQUENCE, BCKind.RAM_FINAL) and not isinstance(env, AtariEnv):
        raise ValueError(f"novelty.bc = {kind.value!r} needs an Atari env (it reads the RAM)")
    if kind == BCKind.ENV_BEHAVIOUR:
        if not _has_behaviour(env):
            raise ValueError(
                "novelty.bc = 'env-behaviour' needs an env with a behaviour() method"
                " (e.g. nsres/HardMaze-v0)"
            )
        return EnvBehaviour()
    if kind == BCKind.RAM_SEQUENCE and isinstance(env, AtariEnv):
        return RamSequence(timestep_limit, env.ram.size)
    if kind == BCKind.RAM_FINAL:
        return RamFinal()
    return FinalObservation()
