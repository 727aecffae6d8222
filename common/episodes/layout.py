"""The Atari CNN's geometry (thesis §5.2.2, the published layers), shared by its float32
module, its fast path and its portable float64 twin."""

from __future__ import annotations

__all__ = ["CONV1_PAD", "CONV1_SIZE", "CONV2_PAD", "CONV2_SIZE", "VBN_EPSILON", "same_padding"]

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
