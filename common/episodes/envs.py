"""Environments: Atari through ale-py with DeepMind preprocessing, and any gymnasium env.

Atari follows the published NSR-ES setup (its ``wrap_deepmind``): sticky actions off, 1 to
``noop_max`` random no-op frames at reset, then, where the game has FIRE, FIRE and action 2
each held for a whole frame skip, frame skip 4 with the max over the last two frames,
grayscale, 84×84, a stack of 4. Preprocessing writes into preallocated
buffers straight from ALE, so a step costs the emulator plus one resize. An episode is fully
determined by its seed: the seed draws the no-ops, and with sticky actions on it also seeds
ALE (which then reloads the ROM).
"""

from __future__ import annotations

import math
import os
import re
import traceback
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np

from common.config import EnvConfig, PolicyKind

if TYPE_CHECKING:
    import ale_py

__all__ = [
    "AtariEnv",
    "CannotDraw",
    "Env",
    "GymEnv",
    "atari_game",
    "env_of",
    "make_env",
    "policy_kind",
]

OBS_SIZE = 84
STACK = 4


class CannotDraw(ValueError):
    """An env that cannot draw its frames for a replay (no rgb_array mode, pygame missing)."""


class Env(Protocol):
    """What a rollout needs from an environment."""

    observation_shape: tuple[int, ...]
    num_actions: int
    discrete: bool

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode determined by seed; return the first observation."""

    def step(self, action: np.ndarray | int) -> tuple[np.ndarray, float, bool]:
        """Apply an action; return (observation, reward, done)."""


def atari_game(env_id: str) -> str | None:
    """The ALE ROM id for an env id like ``Frostbite`` or ``ALE/Frostbite-v5``, else None."""
    from ale_py import roms

    name = re.sub(r"^ALE/|NoFrameskip|-v\d+$|Deterministic", "", env_id)
    snake = re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()
    ids = set(roms.get_all_rom_ids())
    for candidate in (snake, name.lower()):
        if candidate in ids:
            return candidate
    return None


class AtariEnv:
    """An ALE game with DeepMind preprocessing; ``ram`` is the 128-byte RAM after each step."""

    discrete = True

    def __init__(
        self,
        game: str,
        frame_skip: int = 4,
        noop_max: int = 30,
        sticky_actions: float = 0.0,
        fire_reset: bool = True,
    ) -> None:
        import ale_py
        from ale_py import roms

        self.game, self.frame_skip, self.noop_max = game, frame_skip, noop_max
        self.sticky_actions = sticky_actions
        ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # before: no banner
        self.ale = ale_py.ALEInterface()
        self.ale.setFloat("repeat_action_probability", sticky_actions)
        self.ale.setInt("frame_skip", 1)
        rom = roms.get_rom_path(game)
        if rom is None:
            raise ValueError(f"ale-py ships no ROM for {game!r}")
        self.rom = rom
        self.ale.loadROM(self.rom)
        # reset_game alone leaves emulator state from earlier episodes behind (the reset RAM
        # differs), so every reset starts from this snapshot of the freshly loaded ROM.
        self._loaded = self.ale.cloneState(include_rng=True)
        self.actions = list(self.ale.getMinimalActionSet())
        self.num_actions = len(self.actions)
        self.fire = (
            ale_py.Action.FIRE if fire_reset and ale_py.Action.FIRE in self.actions else None
        )
        self.observation_shape: tuple[int, ...] = (STACK, OBS_SIZE, OBS_SIZE)
        height, width = self.ale.getScreenDims()
        self._screens = np.zeros((2, height, width), dtype=np.uint8)
        self._pooled = np.zeros((height, width), dtype=np.uint8)
        self._stack = np.zeros(self.observation_shape, dtype=np.uint8)
        self.ram = np.zeros(self.ale.getRAMSize(), dtype=np.uint8)

    def reset(self, seed: int) -> np.ndarray:
        """Reset, the seed's no-ops, then FIRE; the stack starts filled with the first frame.

        As the published wrappers: 1..noop_max raw no-op frames (``NoopResetEnv``), then
        FIRE and action 2 as two agent steps of frame_skip frames each (``FireResetEnv``
        over ``MaxAndSkipEnv``); their rewards are dropped.
        """
        if self.sticky_actions > 0.0:
            self.ale.setInt("random_seed", int(seed % 2**31))
            self.ale.loadROM(self.rom)
        else:
            self.ale.restoreState(self._loaded)
        self.ale.reset_game()
        rng = np.random.default_rng(seed)
        for _ in range(int(rng.integers(1, self.noop_max + 1)) if self.noop_max else 0):
            self._act_frame(0)
        self.ale.getScreenGrayscale(self._screens[1])
        self._screens[0] = self._screens[1]
        if self.fire is not None:
            presses = [self.actions.index(self.fire), 2][: len(self.actions) - 1]
            for action in presses:
                if self._skip(self.actions[action])[1]:
                    self._reset_after_game_over()
        np.maximum(self._screens[0], self._screens[1], out=self._pooled)
        self._stack[:] = self._resize(self._pooled)
        self.ale.getRAM(self.ram)
        return self._stack

    def _reset_after_game_over(self) -> None:
        """The wrappers' ``if done: env.reset()`` inside a reset: a new game, its first frame."""
        self.ale.reset_game()
        self.ale.getScreenGrayscale(self._screens[1])
        self._screens[0] = self._screens[1]

    def _act_frame(self, action: int) -> None:
        """One raw emulator frame of a no-op, resetting if the game ends during the no-ops."""
        self.ale.act(self.actions[action])
        if self.ale.game_over():
            self.ale.reset_game()

    def _resize(self, frame: np.ndarray) -> np.ndarray:
        """Area-interpolated 84×84 grayscale frame (as gymnasium's AtariPreprocessing)."""
        return cv2.resize(frame, (OBS_SIZE, OBS_SIZE), interpolation=cv2.INTER_AREA)

    def _skip(self, ale_action: ale_py.Action) -> tuple[float, bool]:
        """frame_skip frames of one action, the last two screens kept; (reward, done)."""
        reward = 0.0
        done = False
        for frame in range(self.frame_skip):
            reward += self.ale.act(ale_action)
            if frame >= self.frame_skip - 2:
                self.ale.getScreenGrayscale(self._screens[frame - self.frame_skip + 2])
            done = self.ale.game_over() or self.ale.game_truncated()
            if done:
                break
        if self.frame_skip == 1 or done:
            self.ale.getScreenGrayscale(self._screens[1])
            self._screens[0] = self._screens[1] if self.frame_skip == 1 else self._screens[0]
        return reward, done

    def step(self, action: np.ndarray | int) -> tuple[np.ndarray, float, bool]:
        """frame_skip emulator frames; observation = max of the last two, stacked."""
        reward, done = self._skip(self.actions[int(action)])
        np.maximum(self._screens[0], self._screens[1], out=self._pooled)
        self._stack[:-1] = self._stack[1:]
        self._stack[-1] = self._resize(self._pooled)
        self.ale.getRAM(self.ram)
        return self._stack, reward, done

    def drawing(self) -> AtariEnv:
        """The env a replay records: this one, whose ALE screen is always there."""
        return self

    def close(self) -> None:
        """Nothing to free before the process ends (the emulator goes with the object)."""

    def screen(self) -> np.ndarray:
        """The ALE screen now, RGB (210 × 160 × 3), before any preprocessing."""
        return self.ale.getScreenRGB()

    @property
    def frame_rate(self) -> float:
        """Frames a second a replay of one frame per agent step plays at: 60 / frame_skip."""
        return 60.0 / self.frame_skip


class GymEnv:
    """A gymnasium env with vector observations; discrete or box actions.

    ``behaviour`` is the env's own BC callable (``env.unwrapped.behaviour``, e.g. the maze's
    final (x, y)) or None; the ``env-behaviour`` BC reads it. With ``scale`` (the default),
    every observation dimension with finite bounds is mapped linearly onto [-1, 1] (a
    dimension already in [-1, 1] is left exactly as it is); unbounded ones are kept. An MLP
    at its default initialisation then sees every input on one scale: MountainCar's velocity
    (±0.07) otherwise moves no action, and every episode of every perturbation is the same.
    """

    def __init__(self, env_id: str, scale: bool = True, render_mode: str | None = None) -> None:
        import gymnasium as gym

        import common.episodes.maze  # noqa: F401 - registers nsres/HardMaze-v0 before gym.make

        self.env_id = env_id
        try:
            self.env = gym.make(env_id)
        except (gym.error.Error, ModuleNotFoundError) as err:  # or a "module:Id" with no module
            raise ValueError(
                f"unknown env id {env_id!r}: not an ALE game nor a gymnasium id ({err})"
            ) from None
        self.scale = scale
        if render_mode is not None:
            rendering = self._rendering(render_mode)
            self.env.close()
            self.env = rendering
        space = self.env.action_space
        self.discrete = isinstance(space, gym.spaces.Discrete)
        self.first_action = 0
        """A discrete action space's first action (its ``start``): the policy's action 0."""
        self.low: np.ndarray = np.zeros(0, np.float32)
        self.high: np.ndarray = np.zeros(0, np.float32)
        """A Box action space's bounds (empty for a discrete one)."""
        if isinstance(space, gym.spaces.Discrete):
            self.num_actions, self.first_action = int(space.n), int(space.start)
        elif isinstance(space, gym.spaces.Box):
            self.num_actions = int(np.prod(space.shape))
            self.low, self.high = _bounded_actions(env_id, space)
        else:
            raise ValueError(f"env {env_id!r}: unsupported action space {space}")
        self.observation_shape = tuple(self.env.observation_space.shape or ())
        self.behaviour = getattr(self.env.unwrapped, "behaviour", None)
        scaling = observation_scaling(self.env.observation_space, scale)
        self.centre: np.ndarray | None = scaling[0]
        self.half_range: np.ndarray | None = scaling[1]

    @property
    def unwrapped(self) -> Any:
        """The gymnasium env itself, under its wrappers (a BC recorder reads it)."""
        return self.env.unwrapped

    def _rendering(self, mode: str) -> Any:
        """The env made again for render mode, which its metadata must list (a replay's)."""
        import gymnasium as gym

        modes = self.env.metadata.get("render_modes") or []
        if mode not in modes:
            raise CannotDraw(
                f"env {self.env_id!r} cannot draw its frames: its metadata lists render modes"
                f" {list(modes)}, not {mode!r}"
            )
        try:
            return gym.make(self.env_id, render_mode=mode)
        except (gym.error.Error, TypeError, ValueError) as err:
            raise CannotDraw(f"env {self.env_id!r} cannot draw its frames: {err}") from None

    def drawing(self) -> GymEnv:
        """The same env made to draw its frames (render mode "rgb_array"), for a replay."""
        return GymEnv(self.env_id, self.scale, "rgb_array")

    def close(self) -> None:
        """Close the gymnasium env (a drawing one frees what its renderer holds)."""
        self.env.close()

    def screen(self) -> np.ndarray:
        """The frame the env draws now (made with render_mode "rgb_array"), as RGB uint8;
        ValueError naming the env if it draws none or cannot (a missing pygame, say)."""
        import gymnasium as gym

        try:
            rgb = self.env.render()
        except gym.error.DependencyNotInstalled as err:
            raise CannotDraw(f"env {self.env_id!r} cannot draw its frames: {err}") from None
        if not (isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3):
            raise CannotDraw(
                f"env {self.env_id!r} cannot draw its frames: render() gave {type(rgb).__name__}"
                f"{getattr(rgb, 'shape', '')}, not an RGB frame (height, width, 3)"
            )
        return np.ascontiguousarray(rgb, dtype=np.uint8)

    @property
    def frame_rate(self) -> float:
        """Frames a second a replay plays at: the env's render_fps, else 30."""
        fps = self.env.metadata.get("render_fps")
        return float(fps) if isinstance(fps, (int, float)) and fps > 0 else 30.0

    def _observe(self, obs: object) -> np.ndarray:
        """The observation as float32, scaled onto [-1, 1] where its bounds are finite;
        ValueError naming the env if it is not of its space's shape or not finite."""
        try:
            out = np.asarray(obs, dtype=np.float32)
        except (TypeError, ValueError):
            raise ValueError(f"env {self.env_id!r}: an observation that is not an array of"
                             f" numbers: {obs!r:.80}") from None  # fmt: skip
        if out.shape != self.observation_shape:
            raise ValueError(
                f"env {self.env_id!r}: an observation of shape {out.shape}, where its"
                f" observation_space says {self.observation_shape}"
            )
        if not np.isfinite(out).all():
            raise ValueError(f"env {self.env_id!r}: an observation with NaN or inf: {out!r:.80}")
        if self.centre is None or self.half_range is None:
            return out
        return (out - self.centre) / self.half_range

    def reset(self, seed: int) -> np.ndarray:
        """Reset with the episode seed (gymnasium seeds its own RNG from it)."""
        reset = self.env.reset(seed=int(seed % 2**32))
        if not (isinstance(reset, tuple) and len(reset) == 2):
            raise ValueError(f"env {self.env_id!r}: reset() must return (observation, info),"
                             f" as gymnasium's API says; it returned {reset!r:.80}")  # fmt: skip
        self.env.action_space.seed(int(seed % 2**32))
        return self._observe(reset[0])

    def step(self, action: np.ndarray | int) -> tuple[np.ndarray, float, bool]:
        """One env step; terminated or truncated ends the episode. The policy's action
        i of a discrete space is the space's ``start + i``; a Box action in [-1, 1] is
        mapped linearly onto [low, high]."""
        if self.discrete:
            action = self.first_action + int(action)
        else:
            action = self.low + (np.asarray(action) + 1.0) * 0.5 * (self.high - self.low)
        try:
            step = self.env.step(action)
        except ValueError as err:  # a 4-tuple (gym < 0.26) that a wrapper could not unpack
            if _unpacked_by_gymnasium(err):
                raise ValueError(self._old_step(f"gymnasium could not unpack it ({err})")) from None
            raise
        if not (isinstance(step, tuple) and len(step) == 5):
            raise ValueError(self._old_step(f"it returned {step!r:.80}"))
        obs, reward, terminated, truncated, _ = step
        return self._observe(obs), self._reward(reward), bool(terminated or truncated)

    def _old_step(self, what: str) -> str:
        """What is wrong with a step() that does not return gymnasium's 5 values."""
        return (
            f"env {self.env_id!r}: step() must return (observation, reward, terminated,"
            f" truncated, info), the 5 values gymnasium >= 0.26 expects; {what}"
        )

    def _reward(self, reward: Any) -> float:
        """The step's reward as a float; ValueError naming the env if it is not a finite
        number (a NaN would reach the ranks of eq. 3 as an error far from its cause)."""
        try:
            if reward is None or isinstance(reward, (str, bytes)):
                raise TypeError
            value = float(reward)
        except (TypeError, ValueError):
            raise ValueError(
                f"env {self.env_id!r}: a reward that is not a number: {reward!r:.80}"
            ) from None
        if not math.isfinite(value):
            raise ValueError(f"env {self.env_id!r}: a reward of {value}")
        return value


def _bounded_actions(env_id: str, space: Any) -> tuple[np.ndarray, np.ndarray]:
    """A Box action space's (low, high); ValueError naming the env if a bound is not
    finite: the policy's [-1, 1] is mapped onto [low, high], which would be NaN."""
    low, high = np.asarray(space.low), np.asarray(space.high)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(
            f"env {env_id!r}: its action space {space} is unbounded; nsres maps the policy's"
            " actions in [-1, 1] onto [low, high], so give the Box finite bounds (the range"
            " of actions the env should get)"
        )
    return low, high


def _unpacked_by_gymnasium(err: ValueError) -> bool:
    """Whether err is a gymnasium wrapper failing to unpack an env's step() into its 5
    values (the env returned another number of them)."""
    frames = traceback.extract_tb(err.__traceback__)
    return (
        "values to unpack (expected 5" in str(err)
        and bool(frames)
        and f"{os.sep}gymnasium{os.sep}" in frames[-1].filename
    )


def observation_scaling(
    space: object, scale: bool = True
) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """(centre, half range) that map a Box's finite bounds onto [-1, 1], or (None, None).

    Unbounded dimensions get (0, 1), so they pass unchanged; so does a space already in
    [-1, 1], which needs no scaling at all.
    """
    import gymnasium as gym

    if not scale or not isinstance(space, gym.spaces.Box):
        return None, None
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    finite = np.isfinite(low) & np.isfinite(high) & (high > low)
    centre, half = np.zeros(low.shape, np.float32), np.ones(low.shape, np.float32)
    centre[finite] = (high[finite] + low[finite]) / 2.0
    half[finite] = (high[finite] - low[finite]) / 2.0
    if not centre.any() and np.all(half == 1.0):
        return None, None
    return centre, half


def make_env(
    env_id: str,
    frame_skip: int = 4,
    noop_max: int = 30,
    sticky_actions: float = 0.0,
    fire_reset: bool = True,
    scale_observations: bool = True,
) -> AtariEnv | GymEnv:
    """An AtariEnv if env_id names an ALE game, else a GymEnv; unknown ids raise ValueError."""
    game = atari_game(env_id)
    if game is not None:
        return AtariEnv(game, frame_skip, noop_max, sticky_actions, fire_reset)
    return GymEnv(env_id, scale_observations)


def env_of(env: EnvConfig) -> AtariEnv | GymEnv:
    """The environment of a config's [env] section; unknown ids raise ValueError."""
    return make_env(
        env.id, env.frame_skip, env.noop_max, env.sticky_actions, env.fire_reset,
        env.scale_observations,
    )  # fmt: skip


def policy_kind(kind: PolicyKind, env: Env) -> PolicyKind:
    """The network ``policy.kind`` means for env (auto: the CNN for Atari, else the MLP);
    ValueError when env cannot feed it."""
    if kind == PolicyKind.AUTO:
        kind = PolicyKind.ATARI_CNN if isinstance(env, AtariEnv) else PolicyKind.MLP
    if kind == PolicyKind.ATARI_CNN and not isinstance(env, AtariEnv):
        raise ValueError("policy.kind = 'atari-cnn' needs an Atari env")
    if kind == PolicyKind.MLP and len(env.observation_shape) != 1:
        raise ValueError(
            f"policy.kind = 'mlp' needs vector observations, got {env.observation_shape}"
        )
    return kind
