"""A custom gymnasium env and a custom BC, searched with NS-ES in this process.

    python examples/custom_env.py [GENERATIONS]

The env is a corridor: the agent steers a point along [-10, 10] and each step is rewarded
with its distance from the start (/ 100), so the return is largest for an agent that runs
to either end and stays there; following the reward leads one way, and novelty both.
The BC is the final position; the run's metrics come back as rows.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import nsres


class Corridor(gym.Env):
    """A point on [-10, 10] moved by up to 1 a step; each step's reward: |x| / 100."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.x = 0.0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.x = float(np.clip(self.x + float(action[0]), -10.0, 10.0))
        return np.array([self.x / 10.0], np.float32), abs(self.x) / 100.0, False, False, {}


def main(generations: int = 5) -> list[dict[str, float]]:
    """Register the env and the BC, run NS-ES, and return the metrics rows."""
    nsres.register_env("examples/Corridor-v0", Corridor, max_episode_steps=30)
    nsres.register_bc("final-x", lambda: nsres.FinalBC(lambda env, obs: obs))
    config = nsres.load_config(
        None,
        {
            "env.id": "examples/Corridor-v0",
            "env.timestep_limit": 30,
            "novelty.bc_custom": "final-x",
            "policy.hidden": [],
            "strategy.algorithm": "ns-es",
            "strategy.population": 10,
            "strategy.noise_table_size": 100_000,
            "strategy.sigma": 0.3,
            "strategy.learning_rate": 0.1,
            "run.generations": generations,
        },
    )
    result = nsres.run_local(config, progress=True)
    return result.metrics


if __name__ == "__main__":
    rows = main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
    print(f"{len(rows)} generations; archive size {rows[-1]['archive_size']:.0f}")
