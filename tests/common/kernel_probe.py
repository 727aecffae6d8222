"""Plays fixed tasks and prints a digest of everything they produced, one line per env.

tests/common/test_cross_kernel.py runs it under every kernel choice the machine offers
(torch's ATEN_CPU_CAPABILITY, numpy's SIMD, OpenCV's optimisations, MKL's and oneDNN's
instruction sets, glibc's FMA variants of libm) and requires the same lines from each.
Setting NSRES_PROBE_CV2_UNOPTIMIZED=1 turns OpenCV's optimised code off first.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import cv2
import numpy as np

if os.environ.get("NSRES_PROBE_CV2_UNOPTIMIZED") == "1":
    cv2.setUseOptimized(False)

from common.algorithm.tasks import Task
from common.config import load_config
from common.episodes import fast_policy, policy
from common.episodes.rollout import Evaluator
from common.episodes.setup import initial_thetas, reference_batch
from common.local import run_local

ENVS = {
    "maze": ("maze-nsr-es-knn", {"run.generations": 3}),
    "cartpole": (
        None,
        {
            "env.id": "CartPole-v1",
            "env.timestep_limit": 120,
            "policy.hidden": [16, 16],
            "strategy.population": 8,
            "strategy.noise_table_size": 100_000,
            "run.generations": 2,
        },
    ),
    "frostbite": (
        "frostbite-lid",
        {
            "env.timestep_limit": 120,
            "policy.ref_batch_size": 8,
            "strategy.population": 4,
            "strategy.noise_table_size": 2_000_000,
        },
    ),
}


def digest(*parts: object) -> str:
    """A short hash of arrays and JSON-able values."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(json.dumps(part, sort_keys=True, default=float).encode())
    return h.hexdigest()[:16]


def play(name: str) -> str:
    """The digest of a few tasks of env name, and of a tiny whole run for the vector envs."""
    preset, overrides = ENVS[name]
    config = load_config(preset, overrides)
    ref = reference_batch(config)
    evaluator = Evaluator(config, ref)
    theta = initial_thetas(config, evaluator.policy)[0]
    tasks = [Task(i, 1000 * i + 7, 1 - 2 * (i % 2), 11 + i) for i in range(4)]
    results = [evaluator.evaluate(theta, t, config.strategy.sigma) for t in tasks]
    parts: list[object] = [theta, *(r.bc for r in results)]
    parts += [[(r.episode_return, r.length) for r in results]]
    if ref is not None:
        parts.append(ref)
        # Force the decisions down to the portable network: the float32 certificate almost
        # never stands, and its float64 step never does.
        fast_policy.CERTIFY_MARGIN, policy.EXACT_MARGIN = 0.3, float("inf")
        forced = [evaluator.evaluate(theta, t, config.strategy.sigma) for t in tasks[:2]]
        parts += [[(r.episode_return, r.length) for r in forced], *(r.bc for r in forced)]
        parts.append(evaluator.policy.portable_steps)
    else:
        rows: list[dict] = []
        state = run_local(config, lambda _, m: rows.append(m))
        parts += [[{k: v for k, v in r.items() if k != "wall_s"} for r in rows]]
        parts += [p.theta for p in state.parents]
    return digest(*parts)


if __name__ == "__main__":
    for env_name in ENVS:
        print(env_name, play(env_name))
