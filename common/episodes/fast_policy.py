"""The fast paths of the Atari CNN (thesis §5.2.2): its VBN statistics pass and its
per-step forward pass, each giving what ``common.episodes.policy``'s reference module gives.

(``ReferencePass``, the VBN statistics pass that ``Policy.load`` runs for every
``AtariNet``, sits beside ``Policy`` in ``common.episodes.policy``.)

``AtariForward`` is the per-step path the workers use: the VBN affine (fixed for an episode)
folded into the layer weights, the convolutions as three matrix products on preallocated
buffers, a ring of frames instead of a re-stacked observation, and the ReLU sparsity of the
fc input used. Its argmax is checked: when the two best logits are closer than a margin
far above the float32 difference measured between the paths, the step is decided by
``Policy.exact_action``, whose answer is the same on every CPU. The margin is measured, not a
proven bound (docs/performance.md), and tests compare the paths' actions step by step.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.lib.stride_tricks import as_strided

from common.episodes.policy import (
    CERTIFY_MARGIN,
    CONV1_PAD,
    CONV1_SIZE,
    CONV2_PAD,
    CONV2_SIZE,
    AtariNet,
    Policy,
    certified,
    conv_bias,
)

__all__ = ["AtariForward"]


SPARSE_FC_FILL = 0.7
"""Below this fraction of non-zero fc inputs, the fc layer sums only the rows it needs."""


def _blocks(frame: np.ndarray) -> np.ndarray:
    """The (n, n, 4, 4) view of a 4n×4n frame as 4×4 pixel blocks (no copy)."""
    n = frame.shape[0] // 4
    return frame.reshape(n, 4, n, 4).transpose(0, 2, 1, 3)


class AtariForward:
    """AtariNet's forward pass for one episode at a time, on folded weights and fixed buffers.

    ``load`` takes a policy whose θ and VBN statistics are loaded and folds the per-episode
    constants into the weights: conv1 with the 1/255 input scale and VBN1, conv2 with VBN2,
    the fc rows permuted to the channels-last layout with VBN3's scale. conv1 (8×8, stride 4)
    is one matrix product over 2×2 windows of 4×4 pixel blocks of the zero-padded 88×88
    frame (SAME): each new frame's blocks are written once into its ring slot of the window
    matrix, and the weight rows are rotated instead of the frames. conv2 reads its 4×4
    windows from a zero-bordered copy of conv1's output. The fc layer sums only the rows of
    its non-zero inputs while they are few. ``act`` is the certified greedy action (module
    docstring).
    """

    def __init__(self, policy: Policy) -> None:
        if not isinstance(policy.net, AtariNet):
            raise ValueError("AtariForward needs a policy with an AtariNet")
        self.policy = policy
        self.net: AtariNet = policy.net
        self.num_actions = policy.net.out.out_features
        self.fallbacks = 0
        """Steps whose action came from the reference module (a near tie of two logits)."""
        self._oldest = 0
        self._stack: np.ndarray | None = None
        n1, n2, pad1, pad2 = CONV1_SIZE, CONV2_SIZE, CONV1_PAD[0], CONV2_PAD[0]
        self._padded = np.zeros((4 * (n1 + 1),) * 2, np.uint8)  # the frame inside a zero border
        self._padded_frame = self._padded[pad1 : pad1 + 84, pad1 : pad1 + 84]
        self._frame = np.zeros((n1 + 1, n1 + 1, 16), np.float32)
        s0, s1, s2 = self._frame.strides
        self._frame_windows = as_strided(self._frame, (n1, n1, 2, 2, 16), (s0, s1, s0, s1, s2))
        # conv1 windows: rows (y, x), columns (sy, sx, ring slot, dy, dx)
        self._windows1 = np.zeros((n1 * n1, 256), np.float32)
        self._slots = self._windows1.reshape(n1, n1, 2, 2, 4, 16)
        self._act1 = np.zeros((n1 * n1, 16), np.float32)
        side = n1 + sum(CONV2_PAD)
        self._relu1 = np.zeros((side, side, 16), np.float32)  # ReLU(conv1), zero border
        self._relu1_interior = self._relu1[pad2 : pad2 + n1, pad2 : pad2 + n1]
        r0 = self._relu1.strides[1]
        self._relu1_windows = as_strided(
            self._relu1, (n2, n2, 4, 4, 16), (2 * side * r0, 2 * r0, side * r0, r0, 4)
        )
        self._windows2 = np.zeros((n2 * n2, 256), np.float32)  # rows (y, x), cols (ky, kx, c)
        self._windows2_blocks = self._windows2.reshape(n2, n2, 4, 4, 16)
        self._act2 = np.zeros(n2 * n2 * 32, np.float32)  # (y, x, c)
        self._positive = np.zeros(n2 * n2 * 32, bool)
        self._hidden = np.zeros(256, np.float32)
        self._logits = np.zeros(self.num_actions, np.float32)
        self._windows1_t = torch.from_numpy(self._windows1)
        self._act1_t = torch.from_numpy(self._act1)
        self._windows2_t = torch.from_numpy(self._windows2)
        self._act2_t = torch.from_numpy(self._act2).view(n2 * n2, 32)
        self._act2_flat_t = torch.from_numpy(self._act2)
        self._hidden_t = torch.from_numpy(self._hidden)
        self._offsets = torch.zeros(1, dtype=torch.long)
        self._fc = torch.empty(n2 * n2 * 32, 256)  # this episode's fc rows, VBN3's scale in
        self._fc_dense = self._fc.t()

    def load(self) -> None:
        """Fold the loaded policy's θ and VBN statistics into this episode's weights."""
        net = self.net
        s1, t1 = net.vbn1.scale.numpy(), net.vbn1.shift.numpy()
        s2, t2 = net.vbn2.scale.numpy(), net.vbn2.shift.numpy()
        s3, t3 = net.vbn3.scale.numpy(), net.vbn3.shift.numpy()
        w1 = net.conv1.weight.numpy().reshape(16, 4, 2, 4, 2, 4)  # o, c, sy, dy, sx, dx
        base = w1.transpose(2, 4, 1, 3, 5, 0) * (s1 / np.float32(255.0))
        self._w1 = [
            torch.from_numpy(np.ascontiguousarray(np.roll(base, r, axis=2).reshape(256, 16)))
            for r in range(4)
        ]
        self._b1 = torch.from_numpy(conv_bias(net.conv1).numpy() * s1 + t1)
        w2 = net.conv2.weight.numpy().transpose(2, 3, 1, 0).reshape(256, 32) * s2
        self._w2 = torch.from_numpy(np.ascontiguousarray(w2))
        self._b2 = torch.from_numpy(conv_bias(net.conv2).numpy() * s2 + t2)
        cells = CONV2_SIZE * CONV2_SIZE
        fc = net.fc.weight.view(256, 32, cells).permute(2, 1, 0)  # rows (y, x, c)
        torch.mul(fc, net.vbn3.scale, out=self._fc.view(cells, 32, 256))
        self._b3 = net.fc.bias.numpy() * s3 + t3
        self._out = net.out.weight.numpy().copy()
        self._out_abs = np.abs(self._out)
        self._b4 = net.out.bias.numpy().copy()
        self._b4_abs = float(np.abs(self._b4).max())

    def reset(self, stack: np.ndarray) -> None:
        """Start an episode from its first (4, 84, 84) observation."""
        for slot in range(4):
            self._push(stack[slot], slot)
        self._oldest = 0
        self._stack = stack

    def _push(self, frame: np.ndarray, slot: int) -> None:
        """Write a frame's 4×4 blocks into its ring slot of every conv1 window."""
        self._padded_frame[...] = frame
        side = CONV1_SIZE + 1
        np.copyto(self._frame.reshape(side, side, 4, 4), _blocks(self._padded), casting="unsafe")
        self._slots[:, :, :, :, slot, :] = self._frame_windows

    def step(self, stack: np.ndarray) -> None:
        """Take in the observation after a step: its newest frame replaces the oldest."""
        self._push(stack[-1], self._oldest)
        self._oldest = (self._oldest + 1) % 4
        self._stack = stack

    def logits(self) -> np.ndarray:
        """The fast logits of the current observation (a reused buffer)."""
        torch.addmm(self._b1, self._windows1_t, self._w1[self._oldest], out=self._act1_t)
        side = CONV1_SIZE
        np.maximum(self._act1.reshape(side, side, 16), 0.0, out=self._relu1_interior)
        np.copyto(self._windows2_blocks, self._relu1_windows)
        torch.addmm(self._b2, self._windows2_t, self._w2, out=self._act2_t)
        np.greater(self._act2, 0.0, out=self._positive)
        (active,) = self._positive.nonzero()
        if active.size < SPARSE_FC_FILL * self._act2.size:
            hidden = torch.embedding_bag(
                self._fc,
                torch.from_numpy(active),
                self._offsets,
                False,
                0,
                False,
                torch.from_numpy(self._act2[active]),
            )[0].numpy()[0]
        else:
            np.maximum(self._act2, 0.0, out=self._act2)
            hidden = torch.mv(self._fc_dense, self._act2_flat_t).numpy()
        np.add(hidden, self._b3, out=self._hidden)
        np.maximum(self._hidden, 0.0, out=self._hidden)
        np.dot(self._out, self._hidden, out=self._logits)
        self._logits += self._b4
        return self._logits

    def act(self) -> int:
        """The greedy action: the fast argmax where its lead is certified, else the one
        ``Policy.exact_action`` decides the same on every CPU (module docstring)."""
        logits = self.logits()
        scale = float(np.dot(self._out_abs, self._hidden).max()) + self._b4_abs
        best = certified(logits, scale, CERTIFY_MARGIN)
        if best is not None:
            return best
        self.fallbacks += 1
        if self._stack is None:
            raise RuntimeError("AtariForward.act() before reset()")
        return self.policy.exact_action(self._stack)
