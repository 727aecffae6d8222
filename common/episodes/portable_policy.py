"""The policies' networks in arithmetic that rounds the same on every CPU (``portable``).

An action decided by a float32 torch module depends on the kernels: the same θ and frame can
give another argmax where two logits nearly tie. These forward passes decide the action
the same way everywhere:

- ``PortableMlp``: the MLP (and the linear policy), tanh layers in float64 with fixed-order
  sums; the policy of every vector-observation env plays through it.
- ``PortableAtari``: the CNN of thesis §5.2.2 with its VBN statistics (§4.3.1), in float64
  with exact matrix products. The fast float32 path decides every step whose lead it can
  certify; this network decides the rest (``Policy.exact_action``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from common import portable
from common.episodes.layout import CONV1_PAD, CONV1_SIZE, CONV2_PAD, CONV2_SIZE, VBN_EPSILON

__all__ = ["PortableAtari", "PortableMlp", "Statistics"]

Layer = tuple[np.ndarray, np.ndarray]
"""A dense layer's float64 weight (out, in) and bias (out,)."""

Statistics = list[tuple[np.ndarray, np.ndarray]]
"""The (mean, biased variance) of the three VBN layers, float64."""

Matmul = Callable[[np.ndarray, Any], np.ndarray]

REFERENCE_CHUNK = 4
"""Reference frames per block of the portable statistics pass: bounds its window copies
(conv1's are 3.6 MB for 4 frames)."""


class PortableMlp:
    """tanh(W·h + b) layers, then the output layer: argmax or tanh of it."""

    def __init__(self, layers: Sequence[Layer], discrete: bool) -> None:
        self.layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in layers]
        self.discrete = discrete

    def outputs(self, obs: np.ndarray) -> np.ndarray:
        """The output layer's values for one observation."""
        h = np.asarray(obs, np.float64).reshape(1, -1)
        for w, b in self.layers[:-1]:
            h = portable.tanh(portable.dot(h, w) + b)
        w, b = self.layers[-1]
        return (portable.dot(h, w) + b)[0]

    def act(self, obs: np.ndarray) -> int | np.ndarray:
        """The greedy action: argmax of the logits, or tanh of the outputs (float32)."""
        out = self.outputs(obs)
        if self.discrete:
            return int(np.argmax(out))
        return portable.tanh(out).astype(np.float32)


def _windows1(frames: np.ndarray) -> np.ndarray:
    """conv1's 8×8 stride-4 windows of (n, 4, 84, 84) uint8 frames, as (n·21·21, 256) rows."""
    pad = (0, 0), (0, 0), CONV1_PAD, CONV1_PAD
    win = sliding_window_view(np.pad(frames, pad), (8, 8), axis=(2, 3))[:, :, ::4, ::4]
    rows = win.transpose(0, 2, 3, 1, 4, 5)  # (n, y, x, in, ky, kx): the weights' order
    return rows.reshape(-1, 4 * 64).astype(np.float64)


def _windows2(act1: np.ndarray) -> np.ndarray:
    """conv2's 4×4 stride-2 windows of (n, 21, 21, 16) activations, as (n·11·11, 256) rows."""
    padded = np.pad(act1, ((0, 0), CONV2_PAD, CONV2_PAD, (0, 0)))
    win = sliding_window_view(padded, (4, 4), axis=(1, 2))[:, ::2, ::2]  # (n, y, x, c, ky, kx)
    return win.transpose(0, 1, 2, 4, 5, 3).reshape(-1, 256)  # (ky, kx, c)


def _blocks(layer: Callable[[int, int], np.ndarray], n: int) -> np.ndarray:
    """A layer's outputs for frames [0, n), computed REFERENCE_CHUNK frames at a time into
    one array (the same rows a list of blocks and a concatenation would give)."""
    chunk = min(n, REFERENCE_CHUNK)
    first = layer(0, chunk)
    per_frame = first.shape[0] // chunk
    out = np.empty((n * per_frame, *first.shape[1:]), first.dtype)
    out[: len(first)] = first
    for i in range(chunk, n, chunk):
        j = min(n, i + chunk)
        out[i * per_frame : j * per_frame] = layer(i, j)
    return out


MOMENT_ENTRIES = 2**18
"""Entries of x whose moments ``_moments`` takes at a time (whole columns, at least one)."""


def _moments(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and biased variance of each column of x, with fixed-order sums; a few columns
    at a time (each column's sums are its own), so the copies stay near 2 MB."""
    n, columns = x.shape
    step = max(1, MOMENT_ENTRIES // max(1, n))
    mean, var = np.empty(columns), np.empty(columns)
    for start in range(0, columns, step):
        cols = slice(start, start + step)
        mean[cols] = portable.fixed_sum(x[:, cols], axis=0) / n
        centred = x[:, cols] - mean[cols]
        centred *= centred
        var[cols] = portable.fixed_sum(centred, axis=0) / n
    return mean, var


class PortableAtari:
    """The Atari CNN of one θ in float64: VBN statistics and logits, exact matrix products.

    ``weights`` are the module's float32 tensors as arrays: conv1 (16, 4, 8, 8) and its bias,
    the three VBN γ and β, conv2 (32, 16, 4, 4), fc (256, 3872) and out (actions, 256), each
    with its bias. The input is the frame's pixels p, and conv1 computes (Σ w·p) / 255 + b.
    """

    def __init__(self, weights: dict[str, np.ndarray], ref_batch: np.ndarray) -> None:
        w = {name: np.asarray(v, np.float64) for name, v in weights.items()}
        self.w1 = w["conv1.weight"].reshape(16, 256).T
        self.w2 = w["conv2.weight"].transpose(0, 2, 3, 1).reshape(32, 256).T
        self.wfc, self.wout = w["fc.weight"].T, w["out.weight"].T
        self.bias = [w["conv1.bias"], w["conv2.bias"], w["fc.bias"], w["out.bias"]]
        self.gamma = [w[f"vbn{i}.gamma"] for i in (1, 2, 3)]
        self.beta = [w[f"vbn{i}.beta"] for i in (1, 2, 3)]
        self.ref_batch = ref_batch
        self._statistics: Statistics | None = None
        self._sliced: list[portable.Sliced] | None = None

    def _affine(self, layer: int, stats: Statistics) -> tuple[np.ndarray, np.ndarray]:
        """VBN's scale γ/√(var + ε) and shift β − mean·scale for layer 0, 1 or 2."""
        mean, var = stats[layer]
        scale = self.gamma[layer] / np.sqrt(var + VBN_EPSILON)
        return scale, self.beta[layer] - mean * scale

    def _products(self, exact: bool) -> tuple[Matmul, list]:
        """The matrix product and the four weight matrices it takes: BLAS on the arrays,
        or ``exact_matmul`` on their slices (split once per θ)."""
        weights = [self.w1, self.w2, self.wfc, self.wout]
        if not exact:
            return np.matmul, weights
        if self._sliced is None:
            self._sliced = [portable.slice_columns(w) for w in weights]
        return portable.exact_matmul, self._sliced

    def _conv1(self, frames: np.ndarray, exact: bool) -> np.ndarray:
        """conv1's outputs (n·21·21, 16) for uint8 frames: (Σ w·p) / 255 + b."""
        windows = _windows1(frames)
        if exact:
            _, (w1, *_) = self._products(True)
            raw = portable.exact_matmul(windows, w1, integer_a=True)
        else:
            raw = windows @ self.w1
        return raw / 255.0 + self.bias[0]

    def statistics(self) -> Statistics:
        """The VBN statistics of the reference batch, computed once per θ (§4.3.1).

        Each layer's products go REFERENCE_CHUNK frames at a time: an exact product splits its
        rows on a grid of their own, so a block's rows come out as they would in one product,
        and the windows and slices held at once stay a few MB instead of hundreds."""
        if self._statistics is None:
            frames, n = self.ref_batch, len(self.ref_batch)
            _, (_, w2, wfc, _) = self._products(True)
            y1 = _blocks(lambda i, j: self._conv1(frames[i:j], exact=True), n)
            stats: Statistics = [_moments(y1)]
            rows = CONV1_SIZE * CONV1_SIZE  # conv1's rows per frame

            def conv2(i: int, j: int) -> np.ndarray:
                act1 = self._act(y1[i * rows : j * rows], 0, stats)
                return self._conv2(act1.reshape(j - i, CONV1_SIZE, CONV1_SIZE, 16),
                                   portable.exact_matmul, w2)  # fmt: skip

            y2 = _blocks(conv2, n)
            del y1  # each layer's arrays go once the next one's are made: the pass's peak
            stats.append(_moments(y2))
            flat = self._flat(self._act(y2, 1, stats), n)
            del y2
            y3 = _blocks(lambda i, j: portable.exact_matmul(flat[i:j], wfc), n) + self.bias[2]
            del flat
            stats.append(_moments(y3))
            self._statistics = stats
        return self._statistics

    def _act(self, y: np.ndarray, layer: int, stats: Statistics) -> np.ndarray:
        """ReLU of VBN ``layer``'s affine map of y under stats."""
        scale, shift = self._affine(layer, stats)
        return np.maximum(y * scale + shift, 0.0)

    def _conv2(self, act1: np.ndarray, matmul: Matmul, w2: Any) -> np.ndarray:
        """conv2's outputs (n·11·11, 32) for (n, 21, 21, 16) activations."""
        return matmul(_windows2(act1), w2) + self.bias[1]

    @staticmethod
    def _flat(act2: np.ndarray, n: int) -> np.ndarray:
        """(n·11·11, 32) activations as the module's NCHW flatten, (n, 3872)."""
        return act2.reshape(n, CONV2_SIZE, CONV2_SIZE, 32).transpose(0, 3, 1, 2).reshape(n, -1)

    def _after_conv1(self, y1: np.ndarray, n: int, stats: Statistics, exact: bool) -> np.ndarray:
        """From conv1's outputs to the fc layer's activations under stats."""
        matmul, (_, w2, wfc, _) = self._products(exact)
        act1 = self._act(y1, 0, stats).reshape(n, CONV1_SIZE, CONV1_SIZE, 16)
        flat = self._flat(self._act(self._conv2(act1, matmul, w2), 1, stats), n)
        return self._act(matmul(flat, wfc) + self.bias[2], 2, stats)

    def logits(
        self, stack: np.ndarray, stats: Statistics, exact: bool = True
    ) -> tuple[np.ndarray, float]:
        """The logits of one (4, 84, 84) observation and their magnitude scale
        max_a Σ|W_a|·h + max|b|, under stats; ``exact=False`` uses BLAS products."""
        matmul, (*_, wout) = self._products(exact)
        y1 = self._conv1(stack[None], exact)
        hidden = self._after_conv1(y1, 1, stats, exact)
        logits = matmul(hidden, wout)[0] + self.bias[3]
        scale = float((np.abs(self.wout).T @ hidden[0]).max() + np.abs(self.bias[3]).max())
        return logits, scale
