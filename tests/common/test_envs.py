"""Environments: Atari through ALE with DeepMind preprocessing, gymnasium envs, and env ids."""

from __future__ import annotations

import ale_py
import gymnasium as gym
import numpy as np
import pytest

from common.episodes.envs import AtariEnv, GymEnv, atari_game, make_env


@pytest.fixture(scope="module")
def frostbite() -> AtariEnv:
    return AtariEnv("frostbite")


@pytest.mark.parametrize(
    ("env_id", "game"),
    [
        ("Frostbite", "frostbite"),
        ("ALE/Frostbite-v5", "frostbite"),
        ("FrostbiteNoFrameskip-v4", "frostbite"),
        ("SpaceInvaders", "space_invaders"),
        ("MontezumaRevenge", "montezuma_revenge"),
        ("CartPole-v1", None),
        ("NoSuchGame", None),
    ],
)
def test_atari_game_maps_env_ids_to_roms(env_id: str, game: str | None) -> None:
    assert atari_game(env_id) == game


@pytest.mark.parametrize("env_id", ["NoSuchGame", "ALE/NoSuchGame-v5", "NoSuchEnv-v0", "Frostbyte"])
def test_unknown_env_id_raises_value_error_naming_it(env_id: str) -> None:
    with pytest.raises(ValueError, match=f"unknown env id '{env_id}'"):
        make_env(env_id)


def test_frostbite_spaces(frostbite: AtariEnv) -> None:
    assert frostbite.observation_shape == (4, 84, 84)
    assert frostbite.discrete is True
    minimal = ale_py.ALEInterface()
    minimal.setLoggerMode(ale_py.LoggerMode.Error)
    minimal.loadROM(frostbite.rom)
    assert frostbite.num_actions == len(minimal.getMinimalActionSet()) == 18
    obs = frostbite.reset(0)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert frostbite.ram.shape == (128,) and frostbite.ram.dtype == np.uint8
    # The stack starts as four copies of the first frame.
    assert all(np.array_equal(obs[0], obs[i]) for i in range(4))
    obs, reward, done = frostbite.step(1)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert isinstance(reward, float) and isinstance(done, bool)
    assert frostbite.ram.shape == (128,)


def test_make_env_builds_atari_for_games() -> None:
    env = make_env("Frostbite", frame_skip=2, noop_max=0)
    assert isinstance(env, AtariEnv) and env.frame_skip == 2 and env.noop_max == 0


def episode(env: AtariEnv, seed: int, actions: np.ndarray) -> tuple:
    """(reset obs, reset RAM, per-step rewards, per-step RAM) of a fixed action sequence."""
    obs = env.reset(seed).copy()
    ram0 = env.ram.copy()
    rewards, rams = [], []
    for action in actions:
        _, reward, done = env.step(int(action))
        rewards.append(reward)
        rams.append(env.ram.copy())
        if done:
            break
    return obs, ram0, np.array(rewards), np.array(rams)


def assert_same_episode(a: tuple, b: tuple) -> None:
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_an_episode_is_determined_by_its_seed_whatever_came_before(frostbite: AtariEnv) -> None:
    actions = np.random.default_rng(0).integers(0, 18, 150)
    other = np.random.default_rng(1).integers(0, 18, 150)
    first = episode(frostbite, 42, actions)
    assert_same_episode(episode(frostbite, 42, actions), first)
    episode(frostbite, 7, other)  # another episode in between
    assert_same_episode(episode(frostbite, 42, actions), first)
    assert_same_episode(episode(AtariEnv("frostbite"), 42, actions), first)  # a fresh env


def test_with_sticky_actions_an_episode_is_still_determined_by_its_seed() -> None:
    env = AtariEnv("frostbite", sticky_actions=0.25)
    actions = np.random.default_rng(2).integers(0, 18, 100)
    first = episode(env, 3, actions)
    episode(env, 4, actions)
    assert_same_episode(episode(env, 3, actions), first)


def noops(seed: int, noop_max: int = 30) -> int:
    """The no-op frames the docs say a seed draws: rng(seed).integers(1, max + 1), as the
    published ``NoopResetEnv`` (1..30, never 0)."""
    return int(np.random.default_rng(seed).integers(1, noop_max + 1))


def test_a_reset_plays_the_noops_then_fire_and_action_2_for_a_frame_skip_each(
    frostbite: AtariEnv,
) -> None:
    # FireResetEnv over MaxAndSkipEnv: FIRE for 4 frames, then action 2 for 4 frames.
    assert frostbite.fire is not None and frostbite.frame_skip == 4
    counts = set()
    for seed in range(6):
        frostbite.reset(seed)
        assert frostbite.ale.getEpisodeFrameNumber() == noops(seed) + 2 * 4
        counts.add(noops(seed))
    assert min(counts) >= 1
    env = AtariEnv("frostbite", noop_max=0)
    env.reset(0)
    assert env.ale.getEpisodeFrameNumber() == 8
    quiet = AtariEnv("frostbite", noop_max=0, fire_reset=False)
    quiet.reset(0)
    assert quiet.ale.getEpisodeFrameNumber() == 0


def test_seeds_with_equal_noop_counts_start_alike_and_others_differ(frostbite: AtariEnv) -> None:
    starts = {}
    for seed in range(12):
        frostbite.reset(seed)
        starts.setdefault(noops(seed), []).append(frostbite.ram.copy())
    for rams in starts.values():  # same number of no-ops → the same start
        assert all(np.array_equal(rams[0], r) for r in rams)
    distinct = {r[0].tobytes() for r in starts.values()}
    assert len(starts) > 1 and len(distinct) > 1  # different seeds, different starts (sometimes)


def test_without_noops_every_seed_starts_alike() -> None:
    env = AtariEnv("frostbite", noop_max=0)
    env.reset(0)
    ram = env.ram.copy()
    for seed in (1, 2, 3):
        env.reset(seed)
        np.testing.assert_array_equal(env.ram, ram)


def test_cartpole_env() -> None:
    env = make_env("CartPole-v1")
    assert isinstance(env, GymEnv)
    assert env.observation_shape == (4,) and env.num_actions == 2 and env.discrete
    a = env.reset(5)
    b = env.reset(5)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float32
    assert not np.array_equal(env.reset(6), a)
    obs, reward, done = env.step(1)
    assert obs.shape == (4,) and reward == 1.0 and done is False


def test_box_actions_are_scaled_from_unit_interval() -> None:
    # Pendulum's torque lies in [-2, 2]; our action +1 must be the torque 2, -1 the torque -2.
    env = GymEnv("Pendulum-v1", scale=False)  # raw observations, to compare with gymnasium's
    assert not env.discrete and env.num_actions == 1
    reference = gym.make("Pendulum-v1")
    for ours, theirs in [(1.0, 2.0), (-1.0, -2.0), (0.0, 0.0)]:
        env.reset(3)
        reference.reset(seed=3)
        obs, reward, _ = env.step(np.array([ours]))
        ref_obs, ref_reward, *_ = reference.step(np.array([theirs], dtype=np.float32))
        np.testing.assert_allclose(obs, ref_obs, rtol=1e-6)
        assert reward == pytest.approx(float(ref_reward))


def test_observations_with_finite_bounds_are_scaled_onto_the_unit_interval() -> None:
    raw = gym.make("MountainCar-v0")
    env = GymEnv("MountainCar-v0")
    x, v = raw.reset(seed=4)[0]
    np.testing.assert_allclose(env.reset(4), [(x + 0.3) / 0.9, v / 0.07], rtol=1e-6)
    obs, _, _ = env.step(2)
    x, v = raw.step(2)[0]
    np.testing.assert_allclose(obs, [(x + 0.3) / 0.9, v / 0.07], rtol=1e-5, atol=1e-7)
    assert np.all(np.abs(obs) <= 1.0)
    # CartPole's velocities are unbounded: kept; its position and angle are scaled.
    cart = GymEnv("CartPole-v1")
    raw_cart = gym.make("CartPole-v1").reset(seed=1)[0]
    np.testing.assert_allclose(cart.reset(1), raw_cart / [4.8, 1.0, 0.41887903, 1.0], rtol=1e-6)
    # Already in [-1, 1] (the maze): nothing is done at all.
    assert GymEnv("nsres/HardMaze-v0").centre is None
    assert GymEnv("MountainCar-v0", scale=False).centre is None


class Recorded(gym.Env):
    """A one-step env that keeps the actions it is given; its action space is the test's."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(3, start=-1)

    def __init__(self) -> None:
        self.actions: list = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        assert self.action_space.contains(action), f"{action!r} is not in {self.action_space}"
        self.actions.append(action)
        return np.zeros(1, np.float32), 0.0, True, False, {}


class Unbounded(Recorded):
    action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)


class HalfBounded(Recorded):
    action_space = gym.spaces.Box(np.array([-1.0, 0.0]), np.array([1.0, np.inf]), dtype=np.float32)


gym.register("tests/Recorded-v0", Recorded)
gym.register("tests/Unbounded-v0", Unbounded)
gym.register("tests/HalfBounded-v0", HalfBounded)


def test_a_discrete_space_that_starts_elsewhere_gets_its_own_actions() -> None:
    """Discrete(3, start=-1): the policy's actions 0, 1, 2 are the env's -1, 0, 1 (it got
    0, 1, 2, and 2 is none of its actions)."""
    env = GymEnv("tests/Recorded-v0")
    assert env.discrete and env.num_actions == 3
    for action in (0, 1, 2):
        env.reset(0)
        env.step(action)
    assert env.unwrapped.actions == [-1, 0, 1]


@pytest.mark.parametrize("env_id", ["tests/Unbounded-v0", "tests/HalfBounded-v0"])
def test_an_unbounded_box_action_space_is_refused_naming_the_env(env_id: str) -> None:
    """The policy's [-1, 1] is mapped onto [low, high]: an infinite bound made NaN actions."""
    message = f"env '{env_id}': its action space Box.* is unbounded;.* give the Box finite bounds"
    with pytest.raises(ValueError, match=message):
        GymEnv(env_id)
