"""What a run derives from its config and seed: the VBN reference batch, the initial θ and
the length of θ. Every process of a run (master, workers, ``run_local``) derives the same
values from the same config.
"""

from __future__ import annotations

import numpy as np

from common.config import Config
from common.episodes.envs import AtariEnv, Env, policy_kind
from common.episodes.layout import check_theta_size, theta_size
from common.episodes.policy import Policy
from common.episodes.rollout import collect_reference_batch, env_from_config, policy_from_config

__all__ = [
    "check_policy_size",
    "check_theta_size",
    "initial_thetas",
    "num_params",
    "reference_batch",
]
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


def check_policy_size(config: Config, env: Env) -> None:
    """``check_theta_size`` of the policy the config builds for env, counted before it is
    built (a ``policy.hidden`` of a million units is named, not allocated)."""
    kind = policy_kind(config.policy.kind, env)
    hidden = config.policy.hidden
    check_theta_size(config, theta_size(kind, env.observation_shape, env.num_actions, hidden))
