"""Behaviour characterisations: RAM sequence and final RAM (Atari), final observation (others),
the env's own behaviour vector (the maze).

Each BC is checked against a replay of the same episode written out step by step here.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.algorithm.novelty import sequence_novelty
from common.algorithm.tasks import Task
from common.config import BCKind, load_config
from common.episodes.bc import EnvBehaviour, FinalObservation, RamFinal, RamSequence, make_recorder
from common.episodes.envs import AtariEnv, GymEnv
from common.episodes.rollout import Evaluator
from common.episodes.setup import initial_thetas
from common.storage.archive import Archive
from common.threads import one_torch_thread

TASK = Task(0, 321, -1, 2024)
SIGMA = 0.02


@pytest.fixture(scope="module")
def frostbite_runs(frostbite_config, frostbite_ref_batch):
    """The same task under each Atari BC kind: {kind: (evaluator, θ, result)}."""
    runs = {}
    for kind in ("ram-sequence", "ram-final"):
        cfg = frostbite_config.replace(**{"novelty.bc": kind})
        evaluator = Evaluator(cfg, frostbite_ref_batch.copy())
        theta = initial_thetas(cfg, evaluator.policy)[0]
        runs[kind] = (evaluator, theta, evaluator.evaluate(theta, TASK, SIGMA))
    return runs


def replay(evaluator: Evaluator, theta: np.ndarray, task: Task, limit: int, sigma: float = SIGMA):
    """The episode again by hand: every RAM (Atari) and observation after each agent step.

    On one torch thread, as the Evaluator plays: split over threads, the per-step forward
    pass of the plain module only waits on itself (common/threads.py).
    """
    evaluator.policy.load(evaluator.perturbed(theta, task, sigma))
    env = evaluator.env
    obs = env.reset(task.episode_seed)
    rams, observations, done = [], [], False
    with one_torch_thread():
        while not done and len(observations) < limit:
            obs, _, done = env.step(evaluator.policy.act(obs))
            rams.append(env.ram.copy() if isinstance(env, AtariEnv) else None)
            observations.append(obs.copy())
    return np.array(rams), np.array(observations)


def test_ram_sequence_has_one_row_per_agent_step(frostbite_runs, frostbite_config) -> None:
    evaluator, theta, result = frostbite_runs["ram-sequence"]
    assert isinstance(evaluator.recorder, RamSequence)
    assert result.bc.shape == (result.length, 128) and result.bc.dtype == np.uint8
    rams, _ = replay(evaluator, theta, TASK, frostbite_config.env.timestep_limit)
    np.testing.assert_array_equal(result.bc, rams)


def test_ram_final_is_the_last_row_of_the_sequence(frostbite_runs) -> None:
    sequence = frostbite_runs["ram-sequence"][2]
    evaluator, _, final = frostbite_runs["ram-final"]
    assert isinstance(evaluator.recorder, RamFinal)
    assert final.bc.shape == (128,) and final.bc.dtype == np.uint8
    np.testing.assert_array_equal(final.bc, sequence.bc[-1])
    assert (final.episode_return, final.length) == (sequence.episode_return, sequence.length)


def test_ram_final_bcs_have_a_novelty(frostbite_runs) -> None:
    """The archive scores ``ram-final`` BCs (one RAM state, no column that changes in
    time) as the plain reference does; its fast index once failed on them."""
    evaluator, theta, final = frostbite_runs["ram-final"]
    bcs = [final.bc] + [evaluator.evaluate(theta, Task(i, 50 + i, 1, 7), SIGMA).bc for i in (1, 2)]
    archive = Archive()
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    got = archive.novelty(bcs, 2, None, [0, 1, 2])
    want = sequence_novelty(bcs, bcs, 2, [0, 1, 2])
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


def test_bc_is_a_copy_not_a_view_of_env_buffers(frostbite_runs) -> None:
    evaluator, theta, result = frostbite_runs["ram-final"]
    kept = result.bc.copy()
    evaluator.evaluate(theta, Task(1, 999, 1, 1), SIGMA)  # the env's RAM buffer moves on
    np.testing.assert_array_equal(result.bc, kept)


def test_final_obs_for_cartpole(cartpole_config) -> None:
    cfg = cartpole_config(**{"env.timestep_limit": 40})
    evaluator = Evaluator(cfg, None)
    assert isinstance(evaluator.recorder, FinalObservation)  # auto → final-obs
    theta = initial_thetas(cfg, evaluator.policy)[0]
    for task in (Task(0, 10, 1, 3), Task(1, 10, -1, 3), Task(2, 0, 0, 4)):
        result = evaluator.evaluate(theta, task, 0.3)
        _, observations = replay(evaluator, theta, task, 40, sigma=0.3)
        assert result.bc.dtype == np.float32 and result.bc.shape == (4,)
        np.testing.assert_array_equal(result.bc, observations[-1])
        assert len(observations) == result.length


@pytest.mark.parametrize("kind", ["ram-sequence", "ram-final"])
def test_ram_bc_on_cartpole_raises(cartpole_config, kind: str) -> None:
    with pytest.raises(ValueError, match=f"{kind}.*Atari"):
        Evaluator(cartpole_config(**{"novelty.bc": kind}), None)
    with pytest.raises(ValueError, match="Atari"):
        make_recorder(BCKind(kind), GymEnv("CartPole-v1"), 10)


def test_auto_picks_ram_sequence_for_atari() -> None:
    env = AtariEnv("frostbite")
    assert isinstance(make_recorder(BCKind.AUTO, env, 10), RamSequence)
    assert isinstance(make_recorder(BCKind.FINAL_OBS, env, 10), FinalObservation)
    assert isinstance(make_recorder(BCKind.AUTO, GymEnv("CartPole-v1"), 10), FinalObservation)


def test_zero_step_ram_sequence_is_the_reset_ram() -> None:
    env = AtariEnv("frostbite")
    recorder = RamSequence(5)
    obs = env.reset(3)
    recorder.reset(env, obs)
    np.testing.assert_array_equal(recorder.result(), env.ram[None])
    env.step(0)
    recorder.step(env, obs)
    np.testing.assert_array_equal(recorder.result(), env.ram[None])
    recorder.reset(env, env.reset(3))  # a new episode forgets the old rows
    assert recorder.result().shape == (1, 128)


def test_env_behaviour_is_the_mazes_final_position() -> None:
    cfg = load_config("maze-nsr-es-knn", {"novelty.bc": "auto"})
    evaluator = Evaluator(cfg, None)
    assert isinstance(evaluator.recorder, EnvBehaviour)  # auto → env-behaviour
    theta = initial_thetas(cfg, evaluator.policy)[0]
    for task in (Task(0, 10, 1, 3), Task(1, 10, -1, 3), Task(2, 0, 0, 4)):
        result = evaluator.evaluate(theta, task, cfg.strategy.sigma)
        _, observations = replay(evaluator, theta, task, cfg.env.timestep_limit, cfg.strategy.sigma)
        assert result.bc.dtype == np.float32 and result.bc.shape == (2,)
        position = (observations[-1][:2].astype(np.float64) + 1.0) * 5.0  # obs scales to [-1, 1]
        np.testing.assert_allclose(result.bc, position, atol=1e-5)
        assert result.length == len(observations)
