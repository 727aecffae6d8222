"""Policies: the Atari CNN of thesis §5.2.2 with virtual batch normalisation, and an MLP.

A policy is a torch module plus one flat float32 vector θ (``num_params`` long). ``load``
moves a θ into the module once per episode (no copy per step) and, for the CNN, runs the
reference batch through the new parameters so that every later forward pass of the episode
is normalised by those fixed statistics (VBN, §4.3.1; Salimans et al. 2016).

The module's forward pass is the reference. ``ReferencePass`` is the CNN's VBN statistics
pass on buffers kept per run, which ``Policy.load`` runs; the per-step fast path
``AtariForward`` is in ``common.episodes.fast_policy``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["AtariNet", "MlpNet", "Policy", "ReferencePass", "VirtualBatchNorm"]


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


def _statistics(
    x: torch.Tensor, dims: tuple[int, ...], scratch: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and biased variance of x over dims (float32, cascaded sums), centred in scratch."""
    mean = x.mean(dims, keepdim=True)
    centred = torch.sub(x, mean, out=scratch)
    return mean.flatten(), centred.mul_(centred).mean(dims)


REFERENCE_CHUNK = 32
"""Reference frames per conv2 product of the VBN pass: bounds its window copies."""


def conv_bias(conv: torch.nn.Conv2d) -> torch.Tensor:
    """A conv layer's bias (AtariNet's always have one)."""
    if conv.bias is None:
        raise ValueError("AtariNet's conv layers have biases")
    return conv.bias


class ReferencePass:
    """The CNN's VBN statistics pass over a fixed reference batch, on buffers kept per run.

    The same pass as a calibrating forward (§4.3.1) with the statistics taken where their
    reductions are cheapest: conv1's in its NCHW output, the others as column means of a
    channels-last layout in which conv2 is a matrix product over 4×4 windows of conv1's
    output, zero-padded as SAME asks (its border is written once and stays zero).
    """

    def __init__(self, ref_batch: torch.Tensor) -> None:
        self.frames = ref_batch.float() * (1.0 / 255.0)  # the CNN's input scaling, once
        n = self.frames.shape[0]
        side = CONV1_SIZE + sum(CONV2_PAD)
        self.act1 = torch.zeros(n, side, side, 16)
        self.interior = self.act1[
            :, CONV2_PAD[0] : CONV2_PAD[0] + CONV1_SIZE, CONV2_PAD[0] : CONV2_PAD[0] + CONV1_SIZE
        ]
        self.act2 = torch.empty(n * CONV2_SIZE**2, 32)
        self.flat2 = torch.empty(n, 32 * CONV2_SIZE**2)
        self.act3 = torch.empty(n, 256)
        self.scratch = torch.empty(n * CONV1_SIZE**2 * 16)

    def _scratch(self, x: torch.Tensor) -> torch.Tensor:
        """The scratch buffer's first x.numel() floats, shaped like x."""
        return self.scratch[: x.numel()].view(x.shape)

    def __call__(self, net: AtariNet) -> None:
        """Fix net's three VBN statistics from the reference batch."""
        n, cells = self.frames.shape[0], CONV2_SIZE**2
        conv1 = F.conv2d(
            self.frames, net.conv1.weight, net.conv1.bias, stride=4, padding=CONV1_PAD[0]
        )
        channels = conv1.view(n, 16, CONV1_SIZE**2)
        net.vbn1.set_statistics(*_statistics(channels, (0, 2), self._scratch(channels)))
        channels.mul_(net.vbn1.scale.view(1, 16, 1)).add_(net.vbn1.shift.view(1, 16, 1)).relu_()
        self.interior.copy_(conv1.permute(0, 2, 3, 1))
        weight2 = net.conv2.weight.permute(0, 2, 3, 1).reshape(32, 256).t()  # (ky, kx, in)
        side = self.act1.shape[1]
        for start in range(0, n, REFERENCE_CHUNK):
            stop = min(n, start + REFERENCE_CHUNK)
            block = self.act1[start:stop]
            windows = block.as_strided(
                (stop - start, CONV2_SIZE, CONV2_SIZE, 4, 4, 16),
                (side * side * 16, 2 * side * 16, 32, side * 16, 16, 1),
                block.storage_offset(),
            )
            rows = self.act2[start * cells : stop * cells]
            torch.addmm(conv_bias(net.conv2), windows.reshape(-1, 256), weight2, out=rows)
        net.vbn2.set_statistics(*_statistics(self.act2, (0,), self._scratch(self.act2)))
        self.act2.mul_(net.vbn2.scale).add_(net.vbn2.shift).relu_()
        self.flat2.view(n, 32, CONV2_SIZE, CONV2_SIZE).copy_(
            self.act2.view(n, CONV2_SIZE, CONV2_SIZE, 32).permute(0, 3, 1, 2)
        )
        torch.addmm(net.fc.bias, self.flat2, net.fc.weight.t(), out=self.act3)
        net.vbn3.set_statistics(*_statistics(self.act3, (0,), self._scratch(self.act3)))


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
