"""Whole in-process experiments: what a run derives from its seed, NSR-ES learning CartPole,
and ES / NS-ES / NSR-ES on the sparse-reward MountainCar."""

from __future__ import annotations

import numpy as np
import pytest

from common.algorithm.loop import initialise, run_generation
from common.algorithm.noise import NoiseTable
from common.config import ConfigError, load_config
from common.episodes.envs import GymEnv, policy_kind
from common.episodes.layout import theta_size
from common.episodes.rollout import Evaluator, env_from_config
from common.episodes.setup import initial_thetas, num_params, reference_batch
from common.local import LocalBackend, prepare, run_local


def test_initial_thetas_are_seeded_and_distinct(cartpole_config) -> None:
    cfg = cartpole_config(**{"strategy.meta_population": 3})
    policy = Evaluator(cfg, None).policy
    a, b = initial_thetas(cfg, policy), initial_thetas(cfg, policy)
    assert len(a) == 3
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert len({t.tobytes() for t in a}) == 3
    other = initial_thetas(
        cartpole_config(**{"strategy.meta_population": 3, "run.seed": 1}), policy
    )
    assert not any(np.array_equal(x, y) for x, y in zip(a, other, strict=True))


def test_reference_batch_only_for_atari(
    cartpole_config, frostbite_config, frostbite_ref_batch
) -> None:
    assert reference_batch(cartpole_config()) is None
    np.testing.assert_array_equal(reference_batch(frostbite_config), frostbite_ref_batch)
    assert frostbite_ref_batch.dtype == np.uint8


def test_num_params_of_the_mlp(cartpole_config) -> None:
    assert num_params(cartpole_config(**{"policy.hidden": [16, 4]})) == (4 * 16 + 16) + (
        16 * 4 + 4
    ) + (4 * 2 + 2)


@pytest.mark.parametrize(
    "overrides",
    [
        {"env.id": "CartPole-v1", "policy.hidden": [16, 4]},
        {"env.id": "CartPole-v1", "policy.hidden": []},
        {"env.id": "MountainCarContinuous-v0", "policy.hidden": [7]},
        {"env.id": "nsres/HardMaze-v0", "policy.hidden": [3, 5, 2]},
        {"env.id": "Frostbite"},
        {"env.id": "Pong"},
    ],
)
def test_theta_size_counts_what_the_built_policy_has(overrides: dict) -> None:
    """The count that names a θ no run can have before any network is built."""
    config = load_config(None, {"strategy.noise_table_size": 2_000_000} | overrides)
    env = env_from_config(config)
    kind = policy_kind(config.policy.kind, env)
    size = theta_size(kind, env.observation_shape, env.num_actions, config.policy.hidden)
    assert size == num_params(config)


def test_a_policy_no_run_can_have_is_named_before_it_is_built() -> None:
    """policy.hidden = [10**6, 10**6] was torch's `RuntimeError: [enforce fail at
    alloc_cpu.cpp:127] ... you tried to allocate 4000000000000 bytes` (and [20000, 20000]
    took 1.6 GB per parent before the θ size was checked)."""
    config = load_config("maze-es", {"policy.hidden": [10**6, 10**6]})
    huge = r"^the policy has 1,000,011,000,002 parameters .* at most 50,000,000$"
    with pytest.raises(ConfigError, match=huge):
        prepare(config)
    small = load_config("maze-es", {"policy.hidden": [64, 64], "strategy.noise_table_size": 1024})
    with pytest.raises(ConfigError, match=r"^strategy.noise_table_size \(1,024\) is smaller"):
        prepare(small)


LEARNING = {
    "env.id": "CartPole-v1",
    "strategy.population": 40,
    "strategy.noise_table_size": 100_000,
    "strategy.meta_population": 1,
    "policy.hidden": [16],
    "strategy.sigma": 0.1,
    "strategy.learning_rate": 0.05,
    "env.timestep_limit": 500,
    "run.generations": 10,
}


@pytest.mark.learning
@pytest.mark.parametrize("algorithm", ["nsr-es", "es"])
def test_cartpole_returns_rise_within_ten_generations(algorithm: str) -> None:
    """Mean training return of the last 3 generations > 2× the first generation's, pooled
    over four seeds.

    Per seed this is not robust: some initial MLPs push the cart one way whatever they see,
    every perturbation then scores the same 9–10 steps, and the ranks carry no signal (on 24
    seeds 21 of 24 NSR-ES runs at least doubled, the worst three stayed flat). Pooled over
    any four consecutive seeds of those 24 the ratio was 2.8–5.3 for NSR-ES and 3.6–6.8 for
    ES, so 2 is a safe bound.
    """
    first, last = [], []
    for seed in range(4):
        means: list[float] = []
        cfg = load_config(None, {**LEARNING, "strategy.algorithm": algorithm, "run.seed": seed})
        run_local(cfg, lambda _s, m, means=means: means.append(m["return_mean"]))
        first.append(means[0])
        last.append(float(np.mean(means[-3:])))
    assert np.mean(last) > 2 * np.mean(first), (first, last)


class MaxPosition:
    """Wraps MountainCar to remember the largest raw position any step reached."""

    def __init__(self, env: GymEnv) -> None:
        self.env, self.max_position = env, -np.inf
        self.observation_shape, self.num_actions = env.observation_shape, env.num_actions
        self.discrete = env.discrete

    def _track(self) -> None:
        self.max_position = max(self.max_position, float(self.env.env.unwrapped.state[0]))

    def reset(self, seed: int) -> np.ndarray:
        obs = self.env.reset(seed)
        self._track()
        return obs

    def step(self, action):
        obs, reward, done = self.env.step(action)
        self._track()
        return obs, reward, done


class Recording(LocalBackend):
    """A LocalBackend that keeps every training outcome."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.outcomes = []

    def evaluate(self, phase, *args):
        out = super().evaluate(phase, *args)
        if phase == "train":
            self.outcomes += out
        return out


MOUNTAINCAR = {
    "env.id": "MountainCar-v0",
    "env.timestep_limit": 200,
    "strategy.population": 20,
    "strategy.meta_population": 1,
    "policy.hidden": [16],
    "strategy.sigma": 0.3,
    "strategy.learning_rate": 0.05,
    "strategy.l2": 0.0,
    "novelty.kind": "knn",
    "strategy.noise_table_size": 100_000,
    "run.generations": 8,
}
"""The README's MountainCar budget: population 20, 8 generations, KNN on the final (x, v)."""


def mountaincar_run(algorithm: str, seed: int, scale: bool = True) -> dict:
    cfg = load_config(
        None,
        {
            **MOUNTAINCAR,
            "strategy.algorithm": algorithm,
            "run.seed": seed,
            "env.scale_observations": scale,
        },
    )
    noise = NoiseTable(cfg.strategy.noise_seed, cfg.strategy.noise_table_size)
    evaluator = Evaluator(cfg, None, noise)
    evaluator.env = tracker = MaxPosition(evaluator.env)
    backend = Recording(cfg, evaluator)
    state = initialise(cfg, backend, initial_thetas(cfg, evaluator.policy))
    metrics = []
    for _ in range(cfg.run.generations):
        state, m = run_generation(cfg, state, backend, noise)
        metrics.append(m)
    finals = np.array([o.bc for o in backend.outcomes])
    returns = [m["eval_return"] for m in metrics] + [o.episode_return for o in backend.outcomes]
    return {
        "metrics": metrics,
        "outcomes": backend.outcomes,
        "finals": finals,
        "archive": np.array(backend.archive.bcs),
        "max_position": tracker.max_position,
        "reached": max(returns) > -200.0,
    }


def check_mountaincar_facts(algorithm: str, run: dict) -> None:
    """What MountainCar's rules and the update's definition always give, whatever the seed."""
    for o in run["outcomes"]:
        assert o.episode_return == -float(o.length)  # −1 per step, nothing else
        assert 1 <= o.length <= 200
    finals, archive = run["finals"], run["archive"]
    assert finals.shape == (8 * 20, 2)
    assert np.all(np.abs(finals) <= 1.0 + 1e-6)  # (x, v) scaled onto [-1, 1]
    assert len(archive) == 1 + 8
    for generation, m in enumerate(run["metrics"]):
        outcomes = run["outcomes"][20 * generation : 20 * (generation + 1)]
        returns = np.array([o.episode_return for o in outcomes])
        knn = np.array([o.knn for o in outcomes])
        signal = {"es": returns, "ns-es": knn, "nsr-es": knn}[algorithm]
        if algorithm == "nsr-es" and returns.std() > 0:
            continue  # the return and novelty ranks could cancel within a pair
        # The update sees a mirrored pair only through the difference of its scores:
        # no pair differs in its signal ⇔ no gradient at all.
        pairs_differ = bool(np.any(signal[0::2] != signal[1::2]))
        assert (m["grad_norm"] > 0.0) == pairs_differ, (algorithm, generation)


@pytest.mark.learning
def test_mountaincar_with_scaled_inputs_every_algorithm_reaches_the_flag() -> None:
    """Sparse reward: −1 per step until the flag at x ≥ 0.5, 200 steps at most.

    With the observations scaled onto [-1, 1] (the default), ES, NS-ES and NSR-ES each reach
    the flag at this budget (docs/results/mountaincar: 10 of 10 seeds for each at σ 0.3).
    With raw observations none does: the velocity, ±0.07, moves no action of an MLP at its
    default initialisation, so every perturbation plays the same episode and neither the
    return nor the novelty has anything to rank. Run with -s to see the table.
    """
    rows = []
    for seed in (0, 1):
        for algorithm in ("es", "ns-es", "nsr-es"):
            run = mountaincar_run(algorithm, seed)
            check_mountaincar_facts(algorithm, run)
            rows.append((seed, algorithm, True, run["reached"], run["max_position"]))
        raw = mountaincar_run("ns-es", seed, scale=False)
        rows.append((seed, "ns-es", False, raw["reached"], raw["max_position"]))
    print("\nMountainCar-v0, population 20, 8 generations, MLP [16], σ 0.3, KNN on final (x, v)")
    print("seed  algorithm  scaled  reached-flag  max-x")
    for seed, alg, scaled, reached, max_x in rows:
        print(f"{seed:4d}  {alg:9s}  {scaled!s:6s}  {reached!s:12s}  {max_x:6.3f}")
    assert all(reached for _, _, scaled, reached, _ in rows if scaled)
    assert not any(reached for _, _, scaled, reached, _ in rows if not scaled)
