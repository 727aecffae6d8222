"""The master's TensorBoard scalars: one tag per metrics column, grouped as the dashboards show
them (``nsres run --tensorboard``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["tensorboard_scalars"]

_TB_GROUPS = {
    "return_mean": "return/mean",
    "return_std": "return/std",
    "return_min": "return/min",
    "return_max": "return/max",
    "eval_return": "eval/return",
    "best_eval_return": "eval/best_return",
    "knn_mean": "novelty/knn_mean",
    "lid_mean": "novelty/lid_mean",
    "archive_size": "novelty/archive_size",
    "parent": "search/parent",
    "parent_probability": "search/parent_probability",
    "reward_weight": "search/reward_weight",
    "knn_weight": "search/knn_weight",
    "grad_norm": "search/grad_norm",
    "update_norm": "search/update_norm",
    "episodes": "run/episodes",
    "timesteps": "run/timesteps",
    "dropped_results": "run/dropped_results",
    "reassigned_tasks": "run/reassigned_tasks",
    "wall_s": "run/wall_s",
    "verify_mismatches": "run/verify_mismatches",
}


def tensorboard_scalars(metrics: dict[str, Any]) -> dict[str, float]:
    """TensorBoard tag → value for one generation's metrics (finite numbers only)."""
    out: dict[str, float] = {}
    for column, tag in _TB_GROUPS.items():
        value = metrics.get(column)
        if isinstance(value, (int, float, np.number)) and math.isfinite(float(value)):
            out[tag] = float(value)
    return out
