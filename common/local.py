"""Algorithm 1 with every episode played in this process: the reference the distributed
services reproduce. ``LocalBackend`` is :class:`common.algorithm.loop.Backend` with every
task played here and an in-memory (or on-disk) archive; ``prepare`` builds and checks what a
run needs before its first episode, and ``LocalRun.run`` runs it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.algorithm.loop import Outcome, initialise, run_generation
from common.algorithm.noise import NoiseTable
from common.algorithm.strategy import State
from common.algorithm.tasks import Phase, Task
from common.config import Config
from common.episodes.rollout import Evaluator, env_from_config
from common.episodes.setup import check_policy_size, initial_thetas, reference_batch
from common.storage.archive import Archive

__all__ = ["LocalBackend", "LocalRun", "prepare", "run_local"]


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
        novelty = self.config.novelty
        return self.archive.novelty(bcs, novelty.k, version, exclude, novelty.lid_clip)

    def add_to_archive(self, index: int, bc: np.ndarray, generation: int, parent: int) -> None:
        """Append to the archive (idempotent by index)."""
        self.archive.add(index, bc)


@dataclass(frozen=True)
class LocalRun:
    """An experiment ready to run in this process: its env, policy and BC recorder built
    (in the evaluator), its noise table drawn and its initial θ checked."""

    config: Config
    evaluator: Evaluator
    noise: NoiseTable
    thetas: list[np.ndarray]

    def run(
        self,
        on_generation: Callable[[State, dict], None] | None = None,
        archive: Archive | None = None,
        start: State | None = None,
    ) -> State:
        """Run the whole experiment and return the final state; from start (a checkpoint's
        state, with the archive it was taken with) when given, as a resumed master does,
        else from a fresh initialised state."""
        config = self.config
        backend = LocalBackend(config, self.evaluator, archive)
        state = start or initialise(config, backend, self.thetas)
        while state.generation < config.run.generations:
            state, metrics = run_generation(config, state, backend, self.noise)
            if on_generation is not None:
                on_generation(state, metrics)
        return state


def prepare(config: Config) -> LocalRun:
    """Everything the run is built from, before any episode (and before a caller makes a
    run folder): an unknown env, a policy or BC it cannot feed and a θ the noise table
    cannot perturb are a ValueError or ConfigError here."""
    env = env_from_config(config)
    check_policy_size(config, env)
    ref = reference_batch(config, env)
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    evaluator = Evaluator(config, ref, noise)
    thetas = initial_thetas(config, evaluator.policy)
    return LocalRun(config, evaluator, noise, thetas)


def run_local(
    config: Config,
    on_generation: Callable[[State, dict], None] | None = None,
    archive: Archive | None = None,
    start: State | None = None,
) -> State:
    """Run the whole experiment in this process and return the final state (``prepare``,
    then ``LocalRun.run``)."""
    return prepare(config).run(on_generation, archive, start)
