"""The Atari CNN's geometry (thesis §5.2.2, the published layers), shared by its float32
module, its fast path and its portable float64 twin; and the length of θ each policy has,
counted without torch, so that a θ no run can have is named before any network is built."""

from __future__ import annotations

from itertools import pairwise

from common.config import Config, ConfigError, PolicyKind
from common.limits import MAX_THETA

__all__ = [
    "CONV1_PAD",
    "CONV1_SIZE",
    "CONV2_PAD",
    "CONV2_SIZE",
    "VBN_EPSILON",
    "check_theta_size",
    "same_padding",
    "theta_size",
]

VBN_EPSILON = 1e-3
"""ε of the published code's ``tf.contrib.layers.batch_norm(..., epsilon=1e-3)``."""


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow's SAME padding (before, after) of one spatial axis; the odd pixel goes after."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


CONV1_PAD = same_padding(84, 8, 4)
"""(2, 2): 84 → 21."""
CONV2_PAD = same_padding(21, 4, 2)
"""(1, 2): 21 → 11."""
CONV1_SIZE, CONV2_SIZE = 21, 11


def theta_size(
    kind: PolicyKind, observation_shape: tuple[int, ...], num_actions: int, hidden: tuple[int, ...]
) -> int:
    """Length of θ of the network ``kind`` (``atari-cnn`` or ``mlp``, as ``policy_kind``
    resolves it) for these observations and actions: what ``Policy.num_params`` counts."""
    if kind == PolicyKind.ATARI_CNN:
        vbn = 2 * (16 + 32 + 256)  # γ and β of each virtual batch norm
        conv = (16 * 4 * 8 * 8 + 16) + (32 * 16 * 4 * 4 + 32)
        return conv + vbn + (256 * 32 * CONV2_SIZE**2 + 256) + (num_actions * 256 + num_actions)
    widths = [observation_shape[0], *hidden, num_actions]
    return sum((into + 1) * out for into, out in pairwise(widths))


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
