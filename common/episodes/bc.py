"""Behaviour characterisations (BCs): what an episode did, summarised for novelty (§3.3, §4.1).

A recorder is its own small interface, apart from env and policy: ``reset`` at the start of
an episode, ``step`` after every agent step, ``result`` at the end. For Atari the thesis' BC
is the sequence of 128-byte RAM states, one per agent step, in a preallocated buffer.
An env may also define its own BC: ``env-behaviour`` reads ``env.behaviour()`` when the
episode ends (the maze of ``common.episodes.maze`` gives its final (x, y), Lehman & Stanley
2011), and ``env-trajectory`` reads it after n evenly spaced steps of the timestep limit
(after steps 6, 12, …, 60 for n = 10 of 60), an episode that ends first holding its last.
Defaults: ``ram-sequence`` for Atari, ``env-behaviour`` for an env that offers one,
``final-obs`` (the last observation, float32) otherwise. Every float BC is a 1-D float32
vector, which the wire format and the archive take as they are.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from common.config import BCKind
from common.episodes.envs import AtariEnv
from common.limits import BC_DTYPES

__all__ = [
    "BCRecorder",
    "EnvBehaviour",
    "EnvTrajectory",
    "FinalObservation",
    "RamFinal",
    "RamSequence",
    "make_recorder",
    "register_bc",
]


class BCRecorder(Protocol):
    """Collects one episode's BC."""

    def reset(self, env: Any, obs: np.ndarray) -> None:
        """Start a new episode (env is the kind make_recorder matched it to)."""

    def step(self, env: Any, obs: np.ndarray) -> None:
        """Record the state after one agent step."""

    def result(self) -> np.ndarray:
        """The episode's BC (a registered recorder's is copied as it returns, so it may
        reuse its own buffer or the env's observation)."""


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


class EnvTrajectory:
    """The env's behaviour vector after steps T/n, 2T/n, …, T of limit T, concatenated."""

    def __init__(self, points: int, limit: int) -> None:
        if not 1 <= points <= limit:
            raise ValueError(
                f"novelty.trajectory_points = {points} must lie in [1, {limit}]"
                " (env.timestep_limit): each point is read after a step"
            )
        self.at = [i * limit // points for i in range(1, points + 1)]
        """The steps after which the behaviour is read, increasing."""
        self.env: Any = None
        self.steps = 0
        self.samples: list[np.ndarray] = []

    def reset(self, env: Any, obs: np.ndarray) -> None:
        """Start a new episode in env."""
        self.env, self.steps, self.samples = env, 0, []

    def step(self, env: Any, obs: np.ndarray) -> None:
        """Read the behaviour when this step is one of the sampled ones."""
        self.steps += 1
        if len(self.samples) < len(self.at) and self.steps == self.at[len(self.samples)]:
            self.samples.append(np.array(env.behaviour(), dtype=np.float32).reshape(-1))

    def result(self) -> np.ndarray:
        """The samples, the last behaviour standing in for those the episode did not reach."""
        if self.env is None:
            raise ValueError("EnvTrajectory.result() before reset()")
        last = np.array(self.env.behaviour(), dtype=np.float32).reshape(-1)
        held = [last] * (len(self.at) - len(self.samples))
        return np.concatenate([*self.samples, *held])


def _has_behaviour(env: object) -> bool:
    """Whether env offers its own BC (a callable ``behaviour``, as GymEnv exposes)."""
    return callable(getattr(env, "behaviour", None))


_CUSTOM: dict[str, Callable[[], BCRecorder]] = {}
"""BC recorders registered by name in this process (``register_bc``)."""


def register_bc(name: str, factory: Callable[[], BCRecorder]) -> None:
    """Make ``novelty.bc_custom = name`` build its recorder with ``factory()``."""
    if not isinstance(name, str) or not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"a BC name is letters, digits, - and _, got {name!r}")
    if not callable(factory):
        raise ValueError(
            f"register_bc({name!r}, factory): factory is a callable that returns a new"
            f" recorder, e.g. a class or a lambda; got {factory!r:.60}"
        )
    _CUSTOM[name] = factory


class _CheckedBC:
    """A registered recorder whose every result is checked: a 1-D vector or a (T, d)
    sequence of a BC dtype, finite, as wide as its first one; ValueError naming the BC."""

    def __init__(self, name: str, recorder: BCRecorder) -> None:
        missing = [m for m in ("reset", "step", "result") if not hasattr(recorder, m)]
        if missing:
            raise ValueError(
                f"novelty.bc_custom {name!r}: its recorder has no {', '.join(missing)}()"
                " (a BCRecorder has reset, step and result)"
            )
        self.name, self.recorder, self.width = name, recorder, -1

    def reset(self, env: Any, obs: np.ndarray) -> None:
        """The recorder's reset."""
        self.recorder.reset(env, obs)

    def step(self, env: Any, obs: np.ndarray) -> None:
        """The recorder's step."""
        self.recorder.step(env, obs)

    def result(self) -> np.ndarray:
        """A copy of the recorder's result, once it is known to be a BC: a recorder may
        reuse its buffer (or the env's observation) in the next episode, and the archive
        keeps every BC."""
        where = f"novelty.bc_custom {self.name!r}: result()"
        try:
            bc = np.array(self.recorder.result(), copy=True)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where} is not an array of numbers ({err})") from None
        if bc.dtype.name not in BC_DTYPES:
            allowed = ", ".join(sorted(BC_DTYPES))
            raise ValueError(f"{where} has dtype {bc.dtype}; a BC is one of {allowed}")
        if bc.ndim not in (1, 2) or bc.size == 0:
            raise ValueError(f"{where} has shape {bc.shape}; a BC is (d,) or (T, d), not empty")
        if bc.dtype != np.uint8 and not np.isfinite(bc).all():
            raise ValueError(f"{where} has NaN or inf (a float32 BC holds up to 3.4e38)")
        if self.width not in (-1, bc.shape[-1]):
            raise ValueError(f"{where} is {bc.shape[-1]} wide, its first was {self.width}")
        self.width = bc.shape[-1]
        return bc


def make_recorder(
    kind: BCKind, env: object, timestep_limit: int, points: int = 10, custom: str = ""
) -> BCRecorder:
    """The recorder for kind (or the registered BC named custom); RAM kinds need an Atari
    env, env-behaviour and env-trajectory (``points`` samples) an env that has a behaviour."""
    if custom:
        if custom not in _CUSTOM:
            known = ", ".join(sorted(_CUSTOM)) or "none"
            raise ValueError(f"novelty.bc_custom {custom!r} is not registered here ({known})")
        return _CheckedBC(custom, _CUSTOM[custom]())
    if kind == BCKind.AUTO:
        kind = BCKind.RAM_SEQUENCE if isinstance(env, AtariEnv) else BCKind.FINAL_OBS
        kind = BCKind.ENV_BEHAVIOUR if _has_behaviour(env) else kind
    if kind in (BCKind.RAM_SEQUENCE, BCKind.RAM_FINAL) and not isinstance(env, AtariEnv):
        raise ValueError(f"novelty.bc = {kind.value!r} needs an Atari env (it reads the RAM)")
    if kind in (BCKind.ENV_BEHAVIOUR, BCKind.ENV_TRAJECTORY):
        if not _has_behaviour(env):
            raise ValueError(
                f"novelty.bc = {kind.value!r} needs an env with a behaviour() method"
                " (e.g. nsres/HardMaze-v0)"
            )
        if kind == BCKind.ENV_TRAJECTORY:
            return EnvTrajectory(points, timestep_limit)
        return EnvBehaviour()
    if kind == BCKind.RAM_SEQUENCE and isinstance(env, AtariEnv):
        return RamSequence(timestep_limit, env.ram.size)
    if kind == BCKind.RAM_FINAL:
        return RamFinal()
    return FinalObservation()
