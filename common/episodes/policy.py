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

from common.episodes.layout import CONV1_PAD, CONV1_SIZE, CONV2_PAD, CONV2_SIZE, VBN_EPSILON
from common.episodes.portable_policy import PortableAtari, PortableMlp, Statistics

__all__ = [
    "CERTIFY_MARGIN",
    "EXACT_MARGIN",
    "AtariNet",
    "MlpNet",
    "Policy",
    "ReferencePass",
    "VirtualBatchNorm",
    "certified",
]

CERTIFY_MARGIN = 1e-3
"""A float32 argmax stands when its lead is ≥ this × the logits' magnitude scale. The float32
difference between the fast path, the module and the portable network measures ≤ 1e-5 of
that scale (docs/performance.md)."""

EXACT_MARGIN = 1e-5
"""A float64 argmax under the float32-measured VBN statistics stands when its lead is ≥ this
× the scale. Those statistics differ from the portable ones by a kernel's rounding, which
moves the logits by ≤ 1e-7 of the scale (measured, docs/architecture.md); below the margin,
the portable statistics decide."""


def certified(logits: np.ndarray, scale: float, margin: float) -> int | None:
    """The argmax of logits if it leads the runner-up by more than margin × scale, else None."""
    best = int(np.argmax(logits))
    runner_up = np.partition(logits, -2)[-2] if logits.size > 1 else -np.inf  # a tie: the max
    return best if logits[best] - runner_up > margin * scale else None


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

    def hidden(self, frames: torch.Tensor) -> torch.Tensor:
        """The output layer's input (after fc, VBN and ReLU) for uint8 (N, 4, 84, 84) stacks."""
        x = frames.float() * (1.0 / 255.0)
        x = torch.relu(self.vbn1(self.conv1(x)))
        x = F.pad(x, (*CONV2_PAD, *CONV2_PAD))  # SAME: one row/column before, two after
        x = torch.relu(self.vbn2(self.conv2(x)))
        return torch.relu(self.vbn3(self.fc(x.flatten(1))))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Action logits for a batch of uint8 (N, 4, 84, 84) frame stacks."""
        return self.out(self.hidden(frames))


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
        self._portable_mlp: PortableMlp | None = None
        self._portable_cnn: PortableAtari | None = None
        self.exact_steps = 0
        """Steps ``exact_action`` decided (the float32 lead was too small to certify)."""
        self.portable_steps = 0
        """Of those, the steps the portable statistics decided."""

    def initial_theta(self, seed: int) -> np.ndarray:
        """A fresh θ drawn from seed by numpy's PCG64, the same on every CPU.

        The CNN's weights are Glorot-uniform with zero biases (the published code's); an
        MLP's weights and biases are U(−1/√fan_in, 1/√fan_in), torch's default for a linear
        layer. VBN's γ starts at 1 and β at 0.
        """
        rng = np.random.default_rng(int(seed))
        glorot = isinstance(self.net, AtariNet)
        parts = [
            _initial(module, name, param.shape, rng, glorot)
            for module in self.net.modules()
            for name, param in module.named_parameters(recurse=False)
        ]
        return np.concatenate([p.reshape(-1) for p in parts]).astype(np.float32)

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
        self._portable_cnn = None
        if isinstance(self.net, MlpNet):
            self._portable_mlp = PortableMlp(_dense_layers(self.net), self.discrete)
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
        """Greedy action, the same on every CPU: the MLP's portable forward pass; for the CNN
        the module's certified argmax, else ``exact_action``."""
        if self._portable_mlp is not None:
            return self._portable_mlp.act(obs)
        if not isinstance(self.net, AtariNet):
            raise TypeError(f"no portable forward pass for {type(self.net).__name__}")
        with torch.inference_mode():
            hidden = self.net.hidden(torch.from_numpy(obs).unsqueeze(0))
            logits = self.net.out(hidden)[0].numpy()
        out = self.net.out
        scale = float((out.weight.abs() @ hidden[0]).max() + out.bias.abs().max())
        best = certified(logits, scale, CERTIFY_MARGIN)
        return best if best is not None else self.exact_action(obs)

    def exact_action(self, stack: np.ndarray) -> int:
        """The CNN's action where float32 cannot certify it, decided the same on every CPU.

        First the float64 logits under the float32-measured VBN statistics, certified with
        ``EXACT_MARGIN``; else the argmax of the portable network, statistics and logits
        both computed with exact products (``PortableAtari``).
        """
        net = self._portable()
        measured: Statistics = [
            (v.mean.numpy().astype(np.float64), v.var.numpy().astype(np.float64)) for v in self.vbn
        ]
        logits, scale = net.logits(stack, measured, exact=False)
        best = certified(logits, scale, EXACT_MARGIN)
        self.exact_steps += 1
        if best is not None:
            return best
        self.portable_steps += 1
        logits, _ = net.logits(stack, net.statistics(), exact=True)
        return int(np.argmax(logits))

    def _portable(self) -> PortableAtari:
        """The portable twin of the loaded CNN, built once per θ."""
        if self._portable_cnn is None:
            if self.ref_batch is None:
                raise ValueError("the CNN's portable network needs the reference batch")
            weights = {n: p.detach().numpy() for n, p in self.net.named_parameters()}
            self._portable_cnn = PortableAtari(weights, self.ref_batch.numpy())
        return self._portable_cnn


def _initial(
    module: nn.Module, name: str, shape: torch.Size, rng: np.random.Generator, glorot: bool
) -> np.ndarray:
    """One parameter's initial values (``Policy.initial_theta``), as float64: Glorot-uniform
    weights and zero biases for the CNN, U(±1/√fan_in) for the MLP."""
    if isinstance(module, VirtualBatchNorm):
        return np.ones(shape) if name == "gamma" else np.zeros(shape)
    if name == "bias":
        if glorot:
            return np.zeros(shape)
        return _uniform(rng, shape, 1.0 / np.sqrt(shape_of(module, "weight")[1]))
    receptive = int(np.prod(shape[2:])) if len(shape) > 2 else 1
    fan_in, fan_out = shape[1] * receptive, shape[0] * receptive
    bound = np.sqrt(6.0 / (fan_in + fan_out)) if glorot else 1.0 / np.sqrt(fan_in)
    return _uniform(rng, shape, bound)


def shape_of(module: nn.Module, name: str) -> torch.Size:
    """The shape of one of module's own parameters."""
    return dict(module.named_parameters(recurse=False))[name].shape


def _uniform(rng: np.random.Generator, shape: torch.Size, bound: float) -> np.ndarray:
    """U(−bound, bound) from 53-bit draws, each scaled by exact float64 operations."""
    return (rng.random(tuple(shape)) * 2.0 - 1.0) * bound


def _dense_layers(net: MlpNet) -> list[tuple[np.ndarray, np.ndarray]]:
    """The MLP's (weight, bias) pairs in order, as float32 arrays."""
    return [
        (layer.weight.detach().numpy(), layer.bias.detach().numpy())
        for layer in net.body
        if isinstance(layer, nn.Linear)
    ]
