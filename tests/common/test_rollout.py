"""The unit of work: a task's episode depends only on the task (Frostbite and CartPole)."""

from __future__ import annotations

import numpy as np
import pytest

from common.algorithm.noise import NoiseTable
from common.algorithm.tasks import Task
from common.config import Config
from common.episodes.bc import make_recorder
from common.episodes.policy import Policy
from common.episodes.rollout import (
    EpisodeResult,
    Evaluator,
    collect_reference_batch,
    env_from_config,
    policy_from_config,
    rollout,
)
from common.episodes.setup import initial_thetas


@pytest.fixture(scope="module")
def frostbite_noise(frostbite_config: Config) -> NoiseTable:
    return NoiseTable(
        frostbite_config.strategy.noise_seed, frostbite_config.strategy.noise_table_size
    )


@pytest.fixture(scope="module")
def frostbite_evaluator(frostbite_config, frostbite_ref_batch, frostbite_noise) -> Evaluator:
    return Evaluator(frostbite_config, frostbite_ref_batch.copy(), frostbite_noise)


def same_result(a: EpisodeResult, b: EpisodeResult) -> bool:
    return (
        a.episode_return == b.episode_return
        and a.length == b.length
        and a.bc.dtype == b.bc.dtype
        and np.array_equal(a.bc, b.bc)
    )


def test_frostbite_task_gives_the_same_result_every_time(
    frostbite_config, frostbite_ref_batch, frostbite_noise, frostbite_evaluator
) -> None:
    theta = initial_thetas(frostbite_config, frostbite_evaluator.policy)[0]
    sigma = 0.02
    task_a, task_b = Task(0, 1000, +1, 42), Task(1, 5000, -1, 7)
    first = frostbite_evaluator.evaluate(theta, task_a, sigma)
    assert 0 < first.length <= 200
    assert first.bc.shape == (first.length, 128) and first.bc.dtype == np.uint8
    assert same_result(frostbite_evaluator.evaluate(theta, task_a, sigma), first)
    other = frostbite_evaluator.evaluate(theta, task_b, sigma)
    assert not np.array_equal(other.bc[:1], first.bc[:1])  # B really is another episode
    assert same_result(frostbite_evaluator.evaluate(theta, task_a, sigma), first)
    # A worker that never saw the earlier tasks gets the same result.
    fresh = Evaluator(frostbite_config, frostbite_ref_batch.copy(), frostbite_noise)
    assert same_result(fresh.evaluate(theta, task_a, sigma), first)


def test_reference_batch_is_seeded_random_play(frostbite_config, frostbite_ref_batch) -> None:
    env = env_from_config(frostbite_config)
    again = collect_reference_batch(env, 16, 1)
    assert again.shape == (16, 4, 84, 84) and again.dtype == np.uint8
    np.testing.assert_array_equal(collect_reference_batch(env, 16, 1), again)
    assert not np.array_equal(collect_reference_batch(env, 16, 2), again)
    assert len({frame.tobytes() for frame in again}) > 1  # the frames are not all the same
    assert frostbite_ref_batch.shape == (frostbite_config.policy.ref_batch_size, 4, 84, 84)


def test_perturbed_is_theta_plus_sign_sigma_eps(cartpole_config) -> None:
    cfg = cartpole_config()
    evaluator = Evaluator(cfg, None)
    n = evaluator.policy.num_params
    theta = np.linspace(-1, 1, n).astype(np.float32)
    eps = evaluator.noise.table[17 : 17 + n]
    for sign in (+1, -1):
        got = evaluator.perturbed(theta, Task(0, 17, sign, 0), 0.1).copy()
        np.testing.assert_allclose(got, theta + sign * np.float32(0.1) * eps, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(evaluator.perturbed(theta, Task(0, 17, 0, 0), 0.1), theta)
    with pytest.raises(ValueError, match="sign"):
        evaluator.perturbed(theta, Task(0, 17, 2, 0), 0.1)


@pytest.mark.parametrize("length_change", [-1, 1])
def test_theta_of_the_wrong_length_raises(
    cartpole_config, frostbite_evaluator, length_change: int
) -> None:
    for evaluator in (Evaluator(cartpole_config(), None), frostbite_evaluator):
        theta = np.zeros(evaluator.policy.num_params + length_change, np.float32)
        with pytest.raises(ValueError, match="θ has length"):
            evaluator.evaluate(theta, Task(0, 0, 1, 0), 0.02)


def test_cartpole_return_is_its_length_and_respects_the_limit(cartpole_config) -> None:
    cfg = cartpole_config(**{"env.timestep_limit": 30})
    evaluator = Evaluator(cfg, None)
    theta = initial_thetas(cfg, evaluator.policy)[0]
    for seed in range(5):
        result = evaluator.evaluate(theta, Task(0, seed * 3, 1, seed), 0.5)
        assert result.episode_return == float(result.length)  # CartPole pays 1 per step
        assert 1 <= result.length <= 30
    assert evaluator.evaluate(theta, Task(0, 0, 0, 0), 0.5, limit=3).length <= 3


def test_rollout_with_a_zero_limit_takes_no_step(cartpole_config) -> None:
    cfg = cartpole_config()
    env = env_from_config(cfg)
    policy = policy_from_config(cfg, env, None)
    policy.load(policy.initial_theta(0))
    result = rollout(policy, env, make_recorder(cfg.novelty.bc, env, 10), 0, seed=4)
    assert result.length == 0 and result.episode_return == 0.0
    np.testing.assert_array_equal(result.bc, env.reset(4))


def test_policy_from_config_chooses_by_env(
    cartpole_config, frostbite_config, frostbite_ref_batch
) -> None:
    cart = cartpole_config()
    env = env_from_config(cart)
    assert policy_from_config(cart, env, None).num_params == (4 * 8 + 8) + (8 * 2 + 2)
    with pytest.raises(ValueError, match="atari-cnn"):
        policy_from_config(cartpole_config(**{"policy.kind": "atari-cnn"}), env, None)
    atari = env_from_config(frostbite_config)
    assert isinstance(policy_from_config(frostbite_config, atari, frostbite_ref_batch), Policy)
    with pytest.raises(ValueError, match="vector observations"):
        policy_from_config(frostbite_config.replace(**{"policy.kind": "mlp"}), atari, None)


def test_unknown_env_id_in_the_config_raises_naming_it(cartpole_config) -> None:
    with pytest.raises(ValueError, match="NoSuchGame"):
        Evaluator(cartpole_config(**{"env.id": "NoSuchGame"}), None)
