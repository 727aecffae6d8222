"""Algorithm 1 through the same init → ask → evaluate → tell loop for every algorithm and
novelty, and the archive-snapshot rules of a generation (LocalBackend, CartPole)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from common.algorithm.loop import Outcome, initialise, run_generation
from common.algorithm.noise import NoiseTable
from common.algorithm.strategy import FIXED_REWARD_WEIGHT
from common.algorithm.tasks import Task
from common.config import Config
from common.episodes.rollout import Evaluator
from common.episodes.setup import initial_thetas
from common.local import LocalBackend, run_local
from common.storage.archive import Archive

ALGORITHMS = ["es", "ns-es", "nsr-es", "nsra-es"]
NOVELTIES = ["knn", "lid", "hybrid"]


@pytest.mark.parametrize("kind", NOVELTIES)
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_variant_runs_the_same_loop(
    cartpole_config: Callable[..., Config], algorithm: str, kind: str
) -> None:
    cfg = cartpole_config(
        **{
            "strategy.algorithm": algorithm,
            "novelty.kind": kind,
            "run.generations": 3,
            "strategy.patience": 1,
        }
    )
    archive = Archive()
    seen: list[dict] = []

    def on_generation(state, metrics) -> None:
        # The archive grows by exactly one BC (the new θ's evaluation) per generation.
        assert len(archive) == cfg.strategy.meta_population + len(seen) + 1
        assert state.archive_size == len(archive) == metrics["archive_size"]
        assert state.generation == len(seen) + 1
        seen.append(metrics)

    state = run_local(cfg, on_generation, archive)
    assert len(seen) == 3
    for metrics in seen:
        for name, value in metrics.items():
            assert math.isfinite(value), name
        assert metrics["episodes"] == cfg.strategy.population
        assert 0.0 < metrics["parent_probability"] <= 1.0
        assert metrics["parent"] in range(cfg.strategy.meta_population)
        assert metrics["return_min"] <= metrics["return_mean"] <= metrics["return_max"]
        assert metrics["timesteps"] >= cfg.strategy.population
        assert metrics["update_norm"] > 0.0
    if cfg.strategy.algorithm in FIXED_REWARD_WEIGHT:
        assert state.reward_weight == FIXED_REWARD_WEIGHT[cfg.strategy.algorithm]
    for parent in state.parents:
        assert np.isfinite(parent.theta).all()
        assert 0 <= parent.bc_index < len(archive)
        np.testing.assert_array_equal(archive.bcs[parent.bc_index], parent.bc)


class SpyBackend(LocalBackend):
    """A LocalBackend that records what Algorithm 1 asks of it."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.calls: list[tuple] = []

    def evaluate(self, phase, generation, parent, theta, tasks, archive_version):
        self.calls.append(("evaluate", phase, generation, parent, len(tasks), archive_version))
        return super().evaluate(phase, generation, parent, theta, tasks, archive_version)

    def novelty(self, bcs, version, exclude):
        self.calls.append(("novelty", len(bcs), version, list(exclude)))
        return super().novelty(bcs, version, exclude)

    def add_to_archive(self, index, bc, generation, parent):
        self.calls.append(("add", index, generation, parent))
        super().add_to_archive(index, bc, generation, parent)


def build(cfg: Config, backend_cls=LocalBackend):
    noise = NoiseTable(cfg.strategy.noise_seed, cfg.strategy.noise_table_size)
    evaluator = Evaluator(cfg, None, noise)
    backend = backend_cls(cfg, evaluator)
    return noise, evaluator, backend


def test_a_generation_reads_the_snapshot_from_its_start(cartpole_config) -> None:
    cfg = cartpole_config(**{"strategy.meta_population": 3, "strategy.population": 6})
    noise, evaluator, backend = build(cfg, SpyBackend)
    state = initialise(cfg, backend, initial_thetas(cfg, evaluator.policy))
    assert backend.calls == [
        c for m in range(3) for c in [("evaluate", "init", 0, m, 1, m), ("add", m, 0, m)]
    ]
    backend.calls.clear()
    parents_bc_index = [p.bc_index for p in state.parents]
    state, metrics = run_generation(cfg, state, backend, noise)
    m = metrics["parent"]
    assert backend.calls == [
        ("novelty", 3, 3, parents_bc_index),  # parents against A, each without its own BC
        ("evaluate", "train", 0, m, 6, 3),  # train tasks at the generation-start version
        ("novelty", 6, 3, []),  # (LocalBackend scores them against that same version)
        ("evaluate", "eval", 0, m, 1, 3),
        ("add", 3, 0, m),  # the new θ's BC becomes entry 3
    ]
    assert state.parents[m].bc_index == 3


def test_train_novelty_is_against_the_requested_version(cartpole_config) -> None:
    cfg = cartpole_config(**{"novelty.k": 2})
    _, evaluator, backend = build(cfg)
    rng = np.random.default_rng(0)
    for i in range(5):
        backend.add_to_archive(i, rng.standard_normal(4).astype(np.float32), 0, 0)
    theta = initial_thetas(cfg, evaluator.policy)[0]
    tasks = [Task(0, 10, 1, 5), Task(1, 10, -1, 5), Task(2, 0, 0, 6)]
    outcomes = backend.evaluate("train", 0, 0, theta, tasks, 3)
    bcs = [o.bc for o in outcomes]
    knn, lid = backend.archive.novelty(bcs, 2, 3)
    assert [o.knn for o in outcomes] == list(knn)
    assert [o.lid for o in outcomes] == list(lid)
    assert not np.allclose(knn, backend.archive.novelty(bcs, 2, 5)[0])  # the version matters
    evals = backend.evaluate("eval", 0, 0, theta, tasks[2:], 3)
    assert evals[0] == Outcome(evals[0].episode_return, evals[0].length, evals[0].bc)
    assert (evals[0].knn, evals[0].lid) == (0.0, 0.0)


def test_run_local_is_deterministic(cartpole_config) -> None:
    cfg = cartpole_config(**{"run.generations": 3, "novelty.kind": "lid"})
    a, b = run_local(cfg), run_local(cfg)
    for pa, pb in zip(a.parents, b.parents, strict=True):
        np.testing.assert_array_equal(pa.theta, pb.theta)
    assert a.rng == b.rng
    other = run_local(
        cartpole_config(**{"run.generations": 3, "novelty.kind": "lid", "run.seed": 1})
    )
    assert not np.array_equal(a.parents[0].theta, other.parents[0].theta)


def test_es_with_one_parent_always_picks_it(cartpole_config) -> None:
    cfg = cartpole_config(**{"strategy.algorithm": "es", "strategy.meta_population": 1})
    picks = []
    run_local(cfg, lambda s, m: picks.append((m["parent"], m["parent_probability"])))
    assert picks == [(0, 1.0)] * cfg.run.generations
