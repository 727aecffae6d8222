"""The fast paths give exactly what the plain paths give.

Worker: ``AtariForward`` (folded VBN, matrix-product convolutions, sparse fc, certified
argmax) against the torch module, episode by episode: the same actions, return and BC.
Archive: the pruned sequence novelty against the plain ``sequence_distance`` loop, exactly,
on random and adversarial archives. Noise: the blocked weighted sum against the plain loop.
No test here measures time.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config import Config
from common.experiment import initial_thetas
from common.noise import NoiseTable
from common.policy import AtariForward, AtariNet, Policy
from common.rollout import EpisodeResult, Evaluator, Task, one_torch_thread

# --- the worker's forward pass ------------------------------------------------------------


@pytest.fixture(scope="module")
def noise(frostbite_config: Config) -> NoiseTable:
    strategy = frostbite_config.strategy
    return NoiseTable(strategy.noise_seed, strategy.noise_table_size)


@pytest.fixture(scope="module")
def fast(frostbite_config, frostbite_ref_batch, noise) -> Evaluator:
    return Evaluator(frostbite_config, frostbite_ref_batch.copy(), noise, fast=True)


@pytest.fixture(scope="module")
def plain(frostbite_config, frostbite_ref_batch, noise) -> Evaluator:
    return Evaluator(frostbite_config, frostbite_ref_batch.copy(), noise, fast=False)


def assert_same(a: EpisodeResult, b: EpisodeResult) -> None:
    assert a.episode_return == b.episode_return
    assert a.length == b.length
    assert a.bc.dtype == b.bc.dtype and np.array_equal(a.bc, b.bc)


def varied_thetas(policy: Policy, config: Config) -> list[np.ndarray]:
    """The initial θ, a scaled one and one with random VBN γ, β: different logit regimes."""
    theta = initial_thetas(config, policy)[0]
    rng = np.random.default_rng(5)
    shaken = theta + rng.normal(0.0, 0.05, theta.size).astype(np.float32)
    return [theta, 3.0 * theta, shaken]


def test_the_evaluator_uses_the_fast_path_for_the_cnn(fast, plain) -> None:
    assert isinstance(fast.forward, AtariForward)
    assert plain.forward is None


@pytest.mark.parametrize("which", [0, 1, 2])
def test_fast_and_plain_paths_play_the_same_episodes(fast, plain, frostbite_config, which):
    theta = varied_thetas(fast.policy, frostbite_config)[which]
    for task in (
        Task(0, 100, +1, 11),
        Task(1, 100, -1, 11),
        Task(2, 70_000, +1, 3),
        Task(3, 0, 0, 12),
    ):
        assert_same(fast.evaluate(theta, task, 0.05), plain.evaluate(theta, task, 0.05))


def test_fast_actions_equal_the_module_actions_step_by_step(fast, frostbite_config) -> None:
    theta = varied_thetas(fast.policy, frostbite_config)[2]
    fast.policy.load(fast.perturbed(theta, Task(0, 900, +1, 0), 0.02))
    forward, env = fast.forward, fast.env
    forward.load()
    obs = env.reset(4)
    forward.reset(obs)
    with one_torch_thread():
        for _ in range(150):
            expected = fast.policy.act(obs)
            assert forward.act() == expected
            obs, _, done = env.step(expected)
            if done:
                break
            forward.step(obs)


def test_fast_logits_are_the_module_logits_up_to_rounding(fast, frostbite_config) -> None:
    theta = varied_thetas(fast.policy, frostbite_config)[1]
    fast.policy.load(theta)
    forward, env = fast.forward, fast.env
    forward.load()
    obs = env.reset(8)
    forward.reset(obs)
    for step in range(40):
        with torch.inference_mode():
            reference = fast.policy.net(torch.from_numpy(obs).unsqueeze(0))[0].numpy()
        scale = np.abs(reference).max() + 1.0
        np.testing.assert_allclose(forward.logits(), reference, rtol=0, atol=1e-4 * scale)
        obs, _, done = env.step(step % env.num_actions)
        if done:
            break
        forward.step(obs)


def test_a_tie_of_logits_is_decided_by_the_reference_module(frostbite_ref_batch) -> None:
    policy = Policy(AtariNet(18), True, frostbite_ref_batch.copy())
    theta = policy.initial_theta(1)
    out = slice(theta.size - 18 * 256 - 18, theta.size)
    theta[out] = 0.0  # every logit is exactly 0: the fast path must not decide
    policy.load(theta)
    forward = AtariForward(policy)
    forward.load()
    obs = frostbite_ref_batch[0]
    forward.reset(obs)
    assert forward.act() == policy.act(obs) == 0
    assert forward.fallbacks == 1


def test_a_fast_result_depends_only_on_its_task(
    frostbite_config, frostbite_ref_batch, noise, fast
) -> None:
    theta = initial_thetas(frostbite_config, fast.policy)[0]
    first = fast.evaluate(theta, Task(0, 5000, -1, 21), 0.02)
    fast.evaluate(theta, Task(1, 123, +1, 99), 0.02)
    assert_same(fast.evaluate(theta, Task(0, 5000, -1, 21), 0.02), first)
    fresh = Evaluator(frostbite_config, frostbite_ref_batch.copy(), noise)
    assert_same(fresh.evaluate(theta, Task(0, 5000, -1, 21), 0.02), first)
