"""How often a provable certificate for an fp16 fc layer would stand on real Frostbite play
(docs/performance.md, "The worker: fp16 fc and fused preprocessing").

At every step of paper-settings episodes it computes the worker's fp32 fast logits z32 and
the logits z16 of the same step with the fc layer in fp16 (``embedding_bag`` on fp16 rows and
fp16 inputs; fbgemm accumulates in fp32 and rounds the sum to fp16), and a bound D_k on
|z16_k − z32_k| derived from the roundings alone (u = 2^-11, u32 = 2^-24, γ_n = n·u32/(1 − n·u32),
n = 3,872, S_j ≥ Σ_i |w_ij| a_i over the active inputs a of hidden unit j):

  fc, per hidden unit: e_j = (2u + 2γ_n + 4u²)·S_j + 2^-9·|y16_j| + 2^-23
                             + 2^-24·(Σ_i |w_ij| + Σ_i a_i + n)
      (weights and inputs rounded to fp16 with their subnormals, fp32 accumulation on both
      paths, the fp16 output rounded in any direction);
  bias and ReLU: e'_j = e_j + u32·(2·|y16_j + b_j| + e_j)  (ReLU is 1-Lipschitz);
  logits: D_k = (|W_out|·e')_k + γ_257·(2·(|W_out|·h16)_k + 2·max|b_out| + (|W_out|·e')_k).

The fp16 argmax stands when its lead minus 2·max D still clears the fp32 path's own margin
(``CERTIFY_MARGIN`` × its scale, the scale bounded from the fp16 side), so the step's action
is provably the one the fp32 path would certify. S_j is either the Cauchy–Schwarz bound
‖w_j‖·‖a‖ (cheap: one norm a step) or the exact Σ|w_ij|a_i (a second pass over the weights,
the very traffic fp16 is meant to save), to show that even an exact S does not help.

    python docs/results/worker/fp16_certificate.py [--episodes 6] [--steps 400]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from common.algorithm.noise import NoiseTable
from common.algorithm.tasks import Task
from common.config import load_config
from common.episodes.fast_policy import CERTIFY_MARGIN, AtariForward
from common.episodes.rollout import Evaluator
from common.episodes.setup import initial_thetas, reference_batch

U16, U32, N_FC = 2.0**-11, 2.0**-24, 3872


def gamma(n: int) -> float:
    """γ_n of float32 (Higham, eq. 3.8): the relative error bound of an n-term dot product."""
    return n * U32 / (1.0 - n * U32)


def fc_fp16(forward: AtariForward, rows16: torch.Tensor, active: np.ndarray) -> np.ndarray:
    """The fc layer's output (before its bias) on fp16 weights and inputs, as float64."""
    values = torch.from_numpy(forward._act2[active]).half()
    out = torch.embedding_bag(
        rows16, torch.from_numpy(active), forward._offsets, False, 0, False, values
    )
    return out[0].float().numpy()[0].astype(np.float64)


def logit_bound(forward: AtariForward, y16: np.ndarray, s: np.ndarray, extra: np.ndarray) -> tuple:
    """(D, h16, |W_out|·e'): the bound on |z16 − z32| per logit, from the fc bound per unit."""
    e = (2 * U16 + 2 * gamma(N_FC) + 4 * U16**2) * s + 2.0**-9 * np.abs(y16) + 2.0**-23 + extra
    pre = y16 + forward._b3
    e = e + U32 * (2 * np.abs(pre) + e)
    h16 = np.maximum(pre, 0.0)
    w_abs = forward._out_abs.astype(np.float64)
    spread = w_abs @ e
    d = spread + gamma(257) * (2 * (w_abs @ h16) + 2 * forward._b4_abs + spread)
    return d, h16, spread


def certified(forward: AtariForward, z16: np.ndarray, d: np.ndarray, h16, spread) -> bool:
    """Whether the fp16 argmax provably is the action the fp32 path would certify."""
    ordered = np.sort(z16)
    lead = ordered[-1] - ordered[-2]
    scale = float((forward._out_abs @ h16).max()) + forward._b4_abs + float(spread.max())
    return bool(lead - 2 * d.max() > (1 + 2.0**-10) * CERTIFY_MARGIN * scale)


def main() -> None:
    """Play paper-settings episodes on the fp32 path and tally the fp16 certificate."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = load_config("frostbite-lid", {"strategy.noise_table_size": 4_000_000})
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    evaluator = Evaluator(config, reference_batch(config), noise)
    forward, env = evaluator.forward, evaluator.env
    assert forward is not None
    theta = initial_thetas(config, evaluator.policy)[0]
    rng = np.random.default_rng(0)
    tally = {"steps": 0, "fp32": 0, "cs": 0, "exact": 0, "oracle": 0, "flips": 0}
    ratios: dict[str, list[float]] = {"D/scale cs": [], "D/scale exact": [], "|y|/|h|": []}
    for episode in range(args.episodes):
        task = Task(episode, noise.sample_index(rng, theta.size), 1, int(rng.integers(2**63)))
        evaluator.policy.load(evaluator.perturbed(theta, task, config.strategy.sigma))
        forward.load()
        weights = forward._fc.numpy().astype(np.float64)
        rows16 = forward._fc.half()
        column_norms, column_sums = np.sqrt((weights**2).sum(0)), np.abs(weights).sum(0)
        obs = env.reset(task.episode_seed)
        forward.reset(obs)
        for _ in range(args.steps):
            z32 = forward.logits().astype(np.float64)
            h32 = forward._hidden.astype(np.float64)
            active = np.flatnonzero(forward._act2 > 0)
            a = forward._act2[active].astype(np.float64)
            y16 = fc_fp16(forward, rows16, active)
            extra = 2.0**-24 * (column_sums + a.sum() + N_FC)
            order32 = np.sort(z32)
            lead32 = order32[-1] - order32[-2]
            scale32 = float((forward._out_abs @ h32).max()) + forward._b4_abs
            tally["fp32"] += lead32 > CERTIFY_MARGIN * scale32
            z16 = None
            for name, s in (
                ("cs", column_norms * np.sqrt(a @ a)),
                ("exact", np.abs(weights[active]).T @ a),
            ):
                d, h16, spread = logit_bound(forward, y16, s, extra)
                z16 = forward._out.astype(np.float64) @ h16 + forward._b4
                tally[name] += certified(forward, z16, d, h16, spread)
                scale16 = float((forward._out_abs @ h16).max()) + forward._b4_abs
                ratios[f"D/scale {name}"].append(float(d.max() / scale16))
            tally["oracle"] += lead32 > 2 * np.abs(z16 - z32).max()
            tally["flips"] += int(z16.argmax()) != int(z32.argmax())
            ratios["|y|/|h|"].append(float(np.median(np.abs(y16) / (np.abs(h32) + 1e-3))))
            tally["steps"] += 1
            obs, _, done = env.step(forward.act())
            if done:
                break
            forward.step(obs)
    steps = tally["steps"]
    print(f"{steps} steps of {args.episodes} episodes")
    print(f"fp32 path's own certificate stands: {tally['fp32'] / steps:.2%}")
    print(f"fp16 certificate stands, Cauchy–Schwarz S: {tally['cs'] / steps:.2%}")
    print(f"fp16 certificate stands, exact S: {tally['exact'] / steps:.2%}")
    print(
        "lead > 2 × the actual |z16 − z32| (an oracle, not computable):"
        f" {tally['oracle'] / steps:.2%}"
    )
    print(f"fp16 argmax differs from the fp32 argmax: {tally['flips'] / steps:.2%}")
    for name, values in ratios.items():
        print(f"median {name}: {np.median(values):.4g}")


if __name__ == "__main__":
    main()
