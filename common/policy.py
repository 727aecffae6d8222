"""Policies: the Atari CNN of thesis §5.2.2 with virtual batch normalisation, and an MLP.

A policy is a torch module plus one flat float32 vector θ (``num_params`` long). ``load``
moves a θ into the module once per episode (no copy per step) and, for the CNN, runs the
reference batch through the new parameters so that every later forward pass of the episode
is normalised by those fixed statistics (VBN, §4.3.1; Salimans et al. 2016).

The module's forward pass is the reference. The CNN's fast paths, the per-step
``AtariForward`` and the VBN statistics pass ``ReferencePass`` (which ``Policy.load`` runs),
are in ``common.fast_policy``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from common.fast_policy import ReferencePass

__all__ = ["AtariNet", "MlpNet", "Policy", "VirtualBatchNorm"]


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


class VirtualBatchNorm(nn.Module):
    """Batch norm whose statistics come from a fixed reference batch, not the current batch."""

    def __init__(self, features: int, eps: float = VBN_EPSILON) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(features))
        self.beta = nn.Parameter(torch.zeros(features))
        self.eps = eps
        self.calibrating = False
        self.register_buffer("mean", torch.zeros(features))
        self.register_buffer("var", torch.ones(features))
        self.register_buffer("scale", torch.ones(features))
        self.register_buffer("shift", torch.zeros(features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise with the reference statistics (measuring them first when calibrating)."""
        shape = (1, -1, 1, 1) if x.dim() == 4 else (1, -1)
        if self.calibrating:
            dims = (0, 2, 3) if x.dim() == 4 else (0,)
            self.set_statistics(x.mean(dims), x.var(dims, unbiased=False))
        return x * self.scale.view(shape) + self.shift.view(shape)

    def set_statistics(self, mean: torch.Tensor, var: torch.Tensor) -> None:
        """Fix the reference mean and (biased) variance, and the affine map they give."""
        self.mean = mean.float()
        self.var = var.float()
        self.scale = self.gamma / torch.sqrt(self.var + self.eps)
        self.shift = self.beta - self.mean * self.scale


class AtariNet(nn.Module):
    """conv 16@8×8/4 → VBN → ReLU → conv 32@4×4/2 → VBN → ReLU → fc 256 → VBN → ReLU → out.

    The layers of the published NSR-ES code (``ESAtariPolicy``, ``tf.contrib.layers``): SAME
    padding, so 84×84 → 21×21 → 11×11 and the fc layer sees 11·11·32 = 3,872 inputs, and
    Glorot-uniform weights with zero biases (``reset_parameters``).
    """

    def __init__(self, num_actions: int, in_channels: int = 4) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 16, kernel_size=8, stride=4, padding=CONV1_PAD[0])
        self.vbn1 = VirtualBatchNorm(16)
        self.conv2 = nn.Conv2d(16, 32, kernel_size=4, stride=2)
        self.vbn2 = VirtualBatchNorm(32)
        self.fc = nn.Linear(32 * CONV2_SIZE * CONV2_SIZE, 256)
        self.vbn3 = VirtualBatchNorm(256)
        self.out = nn.Linear(256, num_actions)

    def reset_parameters(self) -> None:
        """Glorot/Xavier-uniform weights and zero biases (TensorFlow's layer defaults)."""
        for layer in (self.conv1, self.conv2, self.fc, self.out):
            nn.init.xavier_uniform_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Action logits for a batch of uint8 (N, 4, 84, 84) frame stacks."""
        x = frames.float() * (1.0 / 255.0)
        x = torch.relu(self.vbn1(self.conv1(x)))
        x = F.pad(x, (*CONV2_PAD, *CONV2_PAD))  # SAME: one row/column before, two after
        x = torch.relu(self.vbn2(self.conv2(x)))
        x = torch.relu(self.vbn3(self.fc(x.flatten(1))))
        return self.out(x)


class MlpNet(nn.Module):
    """tanh MLP for vector observations."""

    def __init__(self, obs_dim: int, num_actions: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.Tanh()]
            width = size
        layers.append(nn.Linear(width, num_actions))
        self.body = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Action logits (or pre-tanh actions) for a batch of observations."""
        return self.body(obs.float())


class Policy:
    """A network and its flat θ: load θ once per episode, then one forward pass per step."""

    def __init__(
        self, net: nn.Module, discrete: bool = True, ref_batch: np.ndarray | None = None
    ) -> None:
        self.net = net.eval().requires_grad_(False)
        self.discrete = discrete
        self.params = list(self.net.parameters())
        self.num_params = sum(p.numel() for p in self.params)
        self.vbn = [m for m in self.net.modules() if isinstance(m, VirtualBatchNorm)]
        self.ref_batch = (
            None if ref_batch is None else torch.from_numpy(np.ascontiguousarray(ref_batch))
        )
        if self.vbn and self.ref_batch is None:
            raise ValueError("a policy with virtual batch norm needs a reference batch")
        self._reference_pass: ReferencePass | None = None
        if isinstance(self.net, AtariNet) and self.ref_batch is not None:
            from common.fast_policy import ReferencePass  # it builds on this module

            self._reference_pass = ReferencePass(self.ref_batch)

    def initial_theta(self, seed: int) -> np.ndarray:
        """A fresh θ from the network's initialisation under a fixed torch seed.

        The CNN has its own (the published code's Glorot-uniform); other networks take each
        layer's torch default.
        """
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed) % 2**63)
            if isinstance(self.net, AtariNet):
                self.net.reset_parameters()
            else:
                for module in self.net.modules():
                    reset = getattr(module, "reset_parameters", None)
                    if callable(reset):
                        reset()
        for vbn in self.vbn:
            vbn.gamma.fill_(1.0)
            vbn.beta.zero_()
        return nn.utils.parameters_to_vector(self.params).numpy().astype(np.float32)

    def load(self, theta: np.ndarray) -> None:
        """Point the network at θ and recompute the VBN statistics on the reference batch.

        The parameters become views of θ (no copy); θ must not change until the next load.
        """
        theta = np.asarray(theta)
        if theta.shape != (self.num_params,):
            raise ValueError(f"θ has shape {theta.shape}, this policy needs ({self.num_params},)")
        if theta.dtype != np.float32:
            theta = theta.astype(np.float32)
        nn.utils.vector_to_parameters(torch.from_numpy(theta), self.params)
        if self.vbn:
            self._calibrate()

    def _calibrate(self) -> None:
        """One pass of the reference batch through the current parameters (VBN, §4.3.1)."""
        if self._reference_pass is not None and isinstance(self.net, AtariNet):
            with torch.inference_mode():
                self._reference_pass(self.net)
            return
        for vbn in self.vbn:
            vbn.calibrating = True
        try:
            with torch.inference_mode():
                self.net(self.ref_batch)
        finally:
            for vbn in self.vbn:
                vbn.calibrating = False

    def act(self, obs: np.ndarray) -> int | np.ndarray:
        """Greedy action: argmax of the logits, or tanh of the outputs for box actions."""
        with torch.inference_mode():
            out = self.net(torch.from_numpy(obs).unsqueeze(0))[0]
        return int(out.argmax()) if self.discrete else torch.tanh(out).numpy()
