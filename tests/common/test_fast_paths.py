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

from common.algorithm.noise import NoiseTable
from common.algorithm.novelty import sequence_novelty
from common.algorithm.tasks import Task
from common.config import Config
from common.episodes.fast_policy import AtariForward
from common.episodes.policy import AtariNet, Policy
from common.episodes.rollout import EpisodeResult, Evaluator
from common.episodes.setup import initial_thetas
from common.storage.archive import Archive
from common.storage.sequence_index import SequenceIndex
from common.threads import one_torch_thread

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


PLAYED = 100
"""Agent steps of each episode both paths play: every (θ, task) pair is still a whole
(truncated) episode of the fast path's incremental state, at half the config's 200."""


@pytest.mark.parametrize("which", [0, 1, 2])
def test_fast_and_plain_paths_play_the_same_episodes(fast, plain, frostbite_config, which):
    theta = varied_thetas(fast.policy, frostbite_config)[which]
    for task in (
        Task(0, 100, +1, 11),
        Task(1, 100, -1, 11),
        Task(2, 70_000, +1, 3),
        Task(3, 0, 0, 12),
    ):
        played = fast.evaluate(theta, task, 0.05, PLAYED)
        assert_same(played, plain.evaluate(theta, task, 0.05, PLAYED))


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
        with torch.inference_mode(), one_torch_thread():  # as an episode runs the module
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


# --- the archive's novelty ------------------------------------------------------------------


def plain_and_fast(queries, archive, k, size=None, exclude=None, **index_args):
    index = SequenceIndex(**index_args)
    for bc in archive:
        index.add(bc)
    size = len(archive) if size is None else size
    return sequence_novelty(queries, archive[:size], k, exclude), index.novelty(
        queries, k, size, exclude
    )


def assert_identical(plain, fast) -> None:
    for a, b in zip(plain, fast, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b), (a, b)  # bit for bit, not approximately


def ram_like(rng: np.random.Generator, length: int, width: int = 128) -> np.ndarray:
    """A BC with RAM's structure: constant bytes, slow bytes, a fast counter."""
    bc = np.repeat(rng.integers(0, 256, (1, width), dtype=np.uint8), length, axis=0)
    slow = rng.integers(0, width, 6)
    bc[:, slow] = np.cumsum(rng.integers(-1, 2, (length, slow.size)), axis=0) % 256
    bc[:, 0] = (np.arange(length) * 4 + rng.integers(0, 256)) % 256
    return bc


@pytest.mark.parametrize("seed", range(12))
def test_fast_archive_novelty_equals_the_plain_reference_on_random_archives(seed) -> None:
    rng = np.random.default_rng(seed)
    width = int(rng.choice([1, 3, 128]))
    k = int(rng.integers(1, 12))

    def bc() -> np.ndarray:
        length = int(rng.integers(1, 400))
        kind = rng.integers(3)
        if kind == 0:
            return rng.integers(0, 256, (length, width), dtype=np.uint8)
        if kind == 1:
            return rng.integers(0, 3, (length, width), dtype=np.uint8)
        return ram_like(rng, length, width)

    archive = [bc() for _ in range(int(rng.integers(1, 40)))]
    queries = [bc() for _ in range(3)] + [archive[0].copy()]
    block = {"fine_block": int(rng.choice([1, 3, 50])), "coarse_blocks": int(rng.choice([1, 5]))}
    assert_identical(*plain_and_fast(queries, archive, k, **block))


def test_fast_archive_novelty_on_adversarial_cases() -> None:
    rng = np.random.default_rng(0)
    base = ram_like(rng, 300)
    archive = [
        base.copy(),
        base.copy(),  # duplicates: distance 0 to a copy of base
        base[:1].copy(),  # length 1
        base[:299].copy(),  # one step shorter: the padding differs by one row
        np.concatenate([base, np.repeat(base[-1:], 700, axis=0)]),  # same after padding
        base[::-1].copy(),
        np.zeros((1000, 128), np.uint8),
        np.full((5, 128), 255, np.uint8),
    ]
    archive += [ram_like(rng, int(rng.integers(1, 1200))) for _ in range(30)]
    twin = base.copy()
    twin[10, 5] ^= 1
    archive += [twin, twin.copy()]  # ties at the k-th distance
    queries = [base, base[:1], np.zeros((1, 128), np.uint8), twin, archive[-5]]
    for k in (1, 2, 3, 10, 50):
        assert_identical(*plain_and_fast(queries, archive, k))
        for size in (1, 2, 7, len(archive)):  # version snapshots
            exclude = [0, 1, size - 1, -1, 10**6][: len(queries)]
            assert_identical(*plain_and_fast(queries, archive, k, size, exclude))


def test_fast_archive_novelty_on_long_sequences() -> None:
    rng = np.random.default_rng(3)
    archive = [ram_like(rng, int(rng.integers(1, 5001))) for _ in range(25)]
    queries = [ram_like(rng, 5000), archive[3][:4000].copy(), ram_like(rng, 7)]
    assert_identical(*plain_and_fast(queries, archive, 10))
    assert_identical(*plain_and_fast(queries, archive, 10, exclude=[3, 3, 3]))


def test_the_archive_answers_through_the_index_and_matches_the_plain_reference(tmp_path):
    rng = np.random.default_rng(7)
    archive = Archive(tmp_path)
    bcs = [ram_like(rng, int(rng.integers(1, 600))) for _ in range(20)]
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    assert len(archive.index) == len(bcs)
    queries = [ram_like(rng, 500), bcs[4]]
    for version in (0, 1, 5, 20):
        got = archive.novelty(queries, 10, version, [4, 4])
        assert_identical(sequence_novelty(queries, bcs[:version], 10, [4, 4]), got)
    archive.close()
    reopened = Archive(tmp_path)  # the index is rebuilt from the file
    assert len(reopened.index) == len(bcs)
    assert_identical(sequence_novelty(queries, bcs, 10), reopened.novelty(queries, 10))
    reopened.close()


def test_float_bcs_take_the_plain_path() -> None:
    archive = Archive()
    rng = np.random.default_rng(1)
    bcs = [rng.normal(size=4).astype(np.float32) for _ in range(6)]
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    assert len(archive.index) == 0
    assert_identical(sequence_novelty(bcs[:2], bcs, 3), archive.novelty(bcs[:2], 3))


# --- the master's gradient ------------------------------------------------------------------


def test_blocked_weighted_sum_is_bit_identical_to_the_plain_loop() -> None:
    noise = NoiseTable(11, 400_000)
    rng = np.random.default_rng(2)
    dim = 150_000  # several blocks, so the threaded path runs
    indices = rng.integers(0, noise.size - dim, 40)
    weights = rng.normal(size=40)
    weights[::7] = 0.0
    expected = np.zeros(dim)
    for index, weight in zip(indices, weights, strict=True):
        if weight != 0.0:
            expected += np.float64(weight) * noise.get(int(index), dim)
    got = noise.weighted_sum(indices, weights, dim)
    assert got.dtype == np.float64
    assert np.array_equal(got.view(np.int64), expected.view(np.int64))
