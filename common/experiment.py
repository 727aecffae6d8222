"""Everything an experiment derives from its config and seed: reference batch, initial θ,
and an in-process run of Algorithm 1 (the reference the distributed services reproduce):
``LocalBackend`` is ``common.algorithm.Backend`` with every task played in this process.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.algorithm import Outcome, initialise, run_generation
from common.archive import Archive
from common.config import Config
from common.envs import AtariEnv, Env
from common.noise import NoiseTable
from common.policy import Policy
from common.rollout import Evaluator, collect_reference_batch, env_from_config, policy_from_config
from common.strategy import State
from common.tasks import Phase, Task

__all__ = ["LocalBackend", "initial_thetas", "num_params", "reference_batch", "run_local"]

REF_BATCH_STREAM, THETA_STREAM = 1, 2


def _seed(config: Config, stream: int, index: int = 0) -> int:
    """An independent 63-bit seed for (run seed, stream, index)."""
    seq = np.random.SeedSequence([config.run.seed, stream, index])
    return int(seq.generate_state(2, np.uint32).view(np.uint64)[0] >> np.uint64(1))


def reference_batch(config: Config, env: Env | None = None) -> np.ndarray | None:
    """The run's VBN reference batch (Atari only), collected once with random actions."""
    env = env if env is not None else env_from_config(config)
    if not isinstance(env, AtariEnv):
        return None
    return collect_reference_batch(
        env, config.policy.ref_batch_size, _seed(config, REF_BATCH_STREAM)
    )


def initial_thetas(config: Config, policy: Policy) -> list[np.ndarray]:
    """θ_1^0 … θ_M^0, each from the network's default initialisation under its own seed."""
    return [
        policy.initial_theta(_seed(config, THETA_STREAM, m))
        for m in range(config.strategy.meta_population)
    ]


def num_params(config: Config) -> int:
    """Length of θ for this config's policy."""
    env = env_from_config(config)
    ref = np.zeros((1, *env.observation_shape), np.uint8) if isinstance(env, AtariEnv) else None
    return policy_from_config(config, env, ref).num_params


class LocalBackend:
    """Runs every task in this process and keeps an in-memory (or on-disk) archive."""

    def __init__(
        self, config: Config, evaluator: Evaluator, archive: Archive | None = None
    ) -> None:
        self.config, self.evaluator = config, evaluator
        self.archive = archive if archive is not None else Archive()

    def evaluate(
        self,
        phase: Phase,
        generation: int,
        parent: int,
        theta: np.ndarray,
        tasks: list[Task],
        archive_version: int,
    ) -> list[Outcome]:
        """Play each task in order; train tasks get their novelty against the snapshot."""
        sigma = self.config.strategy.sigma
        results = [self.evaluator.evaluate(theta, task, sigma) for task in tasks]
        if phase != Phase.TRAIN:
            return [Outcome(r.episode_return, r.length, r.bc) for r in results]
        knn, lid = self.novelty([r.bc for r in results], archive_version, [])
        return [
            Outcome(r.episode_return, r.length, r.bc, float(a), float(b))
            for r, a, b in zip(results, knn, lid, strict=True)
        ]

    def novelty(
        self, bcs: list[np.ndarray], version: int, exclude: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Novelty against the first version archive entries."""
        return self.archive.novelty(bcs, self.config.novelty.k, version, exclude)

    def add_to_archive(self, index: int, bc: np.ndarray, generation: int, parent: int) -> None:
        """Append to the archive (idempotent by index)."""
        self.archive.add(index, bc)


def run_local(
    config: Config,
    on_generation: Callable[[State, dict], None] | None = None,
    archive: Archive | None = None,
) -> State:
    """Run the whole experiment in this process and return the final state."""
    env = env_from_config(config)
    ref = reference_batch(config, env)
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    evaluator = Evaluator(config, ref, noise)
    backend = LocalBackend(config, evaluator, archive)
    state = initialise(config, backend, initial_thetas(config, evaluator.policy))
    for _ in range(config.run.generations):
        state, metrics = run_generation(config, state, backend, noise)
        if on_generation is not None:
            on_generation(state, metrics)
    return state
