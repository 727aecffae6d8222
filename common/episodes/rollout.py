"""The unit of work: one episode of θ ± σε from a task, returning (return, length, BC).

A task (``common.tasks.Task``) names its perturbation by a noise-table index and a sign
(0 = the unperturbed θ for evaluation episodes) and its episode by a seed, so its result
depends only on the task. ``Evaluator`` holds everything a worker builds once per run (env,
policy, BC recorder, noise table, reference batch) and runs tasks; ``perturbed`` writes
θ + sign·σ·ε into a reused buffer. For the Atari CNN it plays with ``fast_rollout`` on
``common.fast_policy.AtariForward`` (the same actions, return and BC as ``rollout`` on the
torch module, which ``fast=False`` keeps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.algorithm.noise import NoiseTable
from common.algorithm.tasks import Task
from common.config import Config, PolicyKind
from common.episodes.bc import BCRecorder, make_recorder
from common.episodes.envs import AtariEnv, Env, env_of, policy_kind
from common.episodes.fast_policy import AtariForward
from common.episodes.policy import AtariNet, MlpNet, Policy
from common.threads import one_torch_thread

__all__ = [
    "EpisodeResult",
    "Evaluator",
    "collect_reference_batch",
    "env_from_config",
    "fast_rollout",
    "policy_from_config",
    "rollout",
]


@dataclass(frozen=True)
class EpisodeResult:
    """What an episode gives back: the return F, its length and its BC."""

    episode_return: float
    length: int
    bc: np.ndarray


def env_from_config(config: Config) -> AtariEnv | Env:
    """The environment a config names."""
    return env_of(config.env)


def policy_from_config(config: Config, env: Env, ref_batch: np.ndarray | None) -> Policy:
    """The policy a config names, for env's observation and action spaces."""
    if policy_kind(config.policy.kind, env) == PolicyKind.ATARI_CNN:
        return Policy(AtariNet(env.num_actions), True, ref_batch)
    net = MlpNet(env.observation_shape[0], env.num_actions, config.policy.hidden)
    return Policy(net, env.discrete)


def collect_reference_batch(env: Env, size: int, seed: int) -> np.ndarray:
    """size consecutive observations of random play for VBN (§4.3.1), determined by seed.

    As the published code's ``get_ref_batch``: the observation after each random step from
    a reset, a new episode when one ends.
    """
    rng = np.random.default_rng(seed)
    batch = np.zeros((size, *env.observation_shape), dtype=np.uint8)
    env.reset(int(rng.integers(2**63)))
    for kept in range(size):
        obs, _, done = env.step(int(rng.integers(env.num_actions)))
        batch[kept] = obs
        if done:
            env.reset(int(rng.integers(2**63)))
    return batch


def rollout(policy: Policy, env: Env, recorder: BCRecorder, limit: int, seed: int) -> EpisodeResult:
    """Play one episode of the loaded policy: greedy actions, at most limit agent steps."""
    obs = env.reset(seed)
    recorder.reset(env, obs)
    total, steps, done = 0.0, 0, False
    while not done and steps < limit:
        obs, reward, done = env.step(policy.act(obs))
        recorder.step(env, obs)
        total += reward
        steps += 1
    return EpisodeResult(float(total), steps, recorder.result())


def fast_rollout(
    forward: AtariForward, env: AtariEnv, recorder: BCRecorder, limit: int, seed: int
) -> EpisodeResult:
    """``rollout`` on the fast forward pass: the same actions, return and BC."""
    obs = env.reset(seed)
    recorder.reset(env, obs)
    forward.reset(obs)
    total, steps, done = 0.0, 0, False
    while not done and steps < limit:
        obs, reward, done = env.step(forward.act())
        forward.step(obs)
        recorder.step(env, obs)
        total += reward
        steps += 1
    return EpisodeResult(float(total), steps, recorder.result())


class Evaluator:
    """Runs tasks of one experiment: everything heavy is built once, θ is loaded per episode.

    ``fast`` (default) plays the Atari CNN through ``AtariForward``; False plays the plain
    path, the torch module step by step, which the fast path reproduces.
    """

    def __init__(
        self,
        config: Config,
        ref_batch: np.ndarray | None,
        noise: NoiseTable | None = None,
        fast: bool = True,
    ) -> None:
        self.config = config
        self.env = env_from_config(config)
        self.policy = policy_from_config(config, self.env, ref_batch)
        self.forward = (
            AtariForward(self.policy) if fast and isinstance(self.policy.net, AtariNet) else None
        )
        novelty, limit = config.novelty, config.env.timestep_limit
        self.recorder = make_recorder(
            novelty.bc, self.env, limit, novelty.trajectory_points, novelty.bc_custom
        )
        strategy = config.strategy
        self.noise = noise or NoiseTable(strategy.noise_seed, strategy.noise_table_size)
        self._theta = np.empty(self.policy.num_params, dtype=np.float32)

    def perturbed(self, theta: np.ndarray, task: Task, sigma: float) -> np.ndarray:
        """θ + sign·σ·ε written into a reused buffer (valid until the next call)."""
        if theta.shape != (self.policy.num_params,):
            raise ValueError(
                f"θ has length {theta.size}, the policy needs {self.policy.num_params}"
            )
        if task.sign not in (-1, 0, 1):
            raise ValueError(f"task sign must be -1, 0 or +1, got {task.sign}")
        if task.sign == 0:
            self._theta[:] = theta
            return self._theta
        eps = self.noise.get(task.noise_index, self.policy.num_params)
        np.multiply(eps, np.float32(task.sign * sigma), out=self._theta)
        self._theta += theta
        return self._theta

    def evaluate(
        self, theta: np.ndarray, task: Task, sigma: float, limit: int | None = None
    ) -> EpisodeResult:
        """Run one task: load θ ± σε, play one episode from the task's seed."""
        limit = limit or self.config.env.timestep_limit
        if not 0 < limit <= self.config.env.timestep_limit:
            raise ValueError(
                f"timestep limit {limit} outside 1..{self.config.env.timestep_limit}"
                " (env.timestep_limit of the run)"
            )
        with one_torch_thread():
            self.policy.load(self.perturbed(theta, task, sigma))
            if self.forward is None or not isinstance(self.env, AtariEnv):
                return rollout(self.policy, self.env, self.recorder, limit, task.episode_seed)
            self.forward.load()
            return fast_rollout(self.forward, self.env, self.recorder, limit, task.episode_seed)
