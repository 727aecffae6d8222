"""What a run derives from its config and seed: the VBN reference batch, the initial θ and
the length of θ. Every process of a run (master, workers, ``run_local``) derives the same
values from the same config.
"""

from __future__ import annotations

import numpy as np

from common.config import Config, ConfigError
from common.episodes.envs import AtariEnv, Env
from common.episodes.policy import Policy
from common.episodes.rollout import collect_reference_batch, env_from_config, policy_from_config
from common.limits import MAX_THETA

__all__ = ["check_theta_size", "initial_thetas", "num_params", "reference_batch"]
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


def check_theta_size(config: Config, params: int) -> None:
    """A ConfigError, before any episode or run folder, for a θ no run can have: longer than
    the wire carries (``MAX_THETA``) or than the noise table its perturbations are cut from."""
    hidden = f"policy.hidden = {list(config.policy.hidden)}"
    if params > MAX_THETA:
        raise ConfigError(f"the policy has {params:,} parameters ({hidden}); a run may have"
                          f" at most {MAX_THETA:,}")  # fmt: skip
    if params > config.strategy.noise_table_size:
        raise ConfigError(
            f"strategy.noise_table_size ({config.strategy.noise_table_size:,}) is smaller than"
            f" θ ({params:,} parameters, {hidden})"
        )
