"""Algorithm 1 (NSR-ES) as a loop over a backend that evaluates tasks and keeps the archive.

The loop is transport-free: the master plugs in a backend that dispatches tasks to workers
over the bus and queries the archive service, ``common.local.LocalBackend`` runs
everything in-process. Both run exactly the same code here, so a distributed run reproduces
a local one; and this module needs neither torch nor an environment.

A generation: parent novelties against the archive → eq. 4 selection → mirrored tasks →
episodes and their novelty against the snapshot taken at generation start → eq. 3 update →
evaluation episodes of the new θ → its BC joins the archive.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from common import portable
from common.algorithm import strategy
from common.algorithm.noise import NoiseTable
from common.algorithm.strategy import State
from common.algorithm.tasks import Phase, Task
from common.config import Config

__all__ = ["Backend", "Outcome", "initialise", "run_generation"]


@dataclass(frozen=True)
class Outcome:
    """A task's result as the algorithm needs it: return, length, BC and its novelty."""

    episode_return: float
    length: int
    bc: np.ndarray | None
    knn: float = 0.0
    lid: float = 0.0


class Backend(Protocol):
    """What Algorithm 1 needs from the world around it."""

    def evaluate(
        self,
        phase: Phase,
        generation: int,
        parent: int,
        theta: np.ndarray,
        tasks: list[Task],
        archive_version: int,
    ) -> list[Outcome]:
        """Run tasks on θ; for Phase.TRAIN also give each BC's novelty at archive_version."""

    def novelty(
        self, bcs: list[np.ndarray], version: int, exclude: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(KNN, LID) of bcs against the archive snapshot, leaving out entry exclude[i]."""

    def add_to_archive(self, index: int, bc: np.ndarray, generation: int, parent: int) -> None:
        """Durably record bc as archive entry index (idempotent)."""


def _evaluate_parent(
    config: Config,
    state: State,
    backend: Backend,
    m: int,
    generation: int,
    phase: Phase,
    adapt: bool,
) -> tuple[State, float]:
    """Evaluation episodes of θ_m; the first episode's BC joins the archive."""
    tasks, state = strategy.eval_tasks(config, state)
    outcomes = backend.evaluate(
        phase, generation, m, state.parents[m].theta, tasks, state.archive_size
    )
    eval_return = float(portable.mean(np.array([o.episode_return for o in outcomes])))
    bc = outcomes[0].bc
    if bc is None:
        raise ValueError(f"{phase.value} episode of parent {m} came back without its BC")
    backend.add_to_archive(state.archive_size, bc, generation, m)
    return strategy.record_eval(config, state, m, eval_return, bc, adapt), eval_return


def initialise(config: Config, backend: Backend, thetas: list[np.ndarray]) -> State:
    """Algorithm 1, first loop: every initial θ_m plays an episode and its BC joins A."""
    state = strategy.init(config, thetas, config.run.seed)
    for m in range(len(thetas)):
        state, _ = _evaluate_parent(config, state, backend, m, 0, Phase.INIT, adapt=False)
    return state


def run_generation(
    config: Config, state: State, backend: Backend, noise: NoiseTable
) -> tuple[State, dict[str, float]]:
    """One generation of Algorithm 1; returns the new state and its metrics."""
    start, version = time.perf_counter(), state.archive_size
    bcs = [p.bc for p in state.parents if p.bc is not None]
    if len(bcs) < len(state.parents):
        raise ValueError("run_generation needs every parent's BC: initialise the state first")
    knn, lid = backend.novelty(bcs, version, [p.bc_index for p in state.parents])
    probs = strategy.parent_probabilities(config, state, knn, lid)
    m, state = strategy.select_parent(state, probs)
    tasks, state = strategy.ask(config, state, noise)
    outcomes = backend.evaluate(
        Phase.TRAIN, state.generation, m, state.parents[m].theta, tasks, version
    )
    returns = np.array([o.episode_return for o in outcomes])
    knn_t, lid_t = (np.array([getattr(o, f) for o in outcomes]) for f in ("knn", "lid"))
    state, metrics = strategy.tell(config, state, m, tasks, returns, knn_t, lid_t, noise)
    state, eval_return = _evaluate_parent(
        config, state, backend, m, state.generation, Phase.EVAL, True
    )
    metrics |= {
        "generation": state.generation,
        "eval_return": eval_return,
        "best_eval_return": state.best_return,
        "archive_size": state.archive_size,
        "episodes": len(tasks),
        "timesteps": int(sum(o.length for o in outcomes)),
        "parent_probability": float(probs[m]),
        "wall_s": time.perf_counter() - start,
    }
    return _next(state), metrics


def _next(state: State) -> State:
    """The state after a finished generation."""
    return replace(state, generation=state.generation + 1)
