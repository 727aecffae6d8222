"""The master's TensorBoard scalars: one tag per metrics column, grouped as the dashboards show
them (``nsres run --tensorboard``), written to runs/<id>/tensorboard/."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from common.config import ConfigError
from common.storage.runfiles import RunFiles

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

__all__ = [
    "TENSORBOARD_FIX",
    "open_writer",
    "require_tensorboard",
    "tensorboard_scalars",
    "write_scalars",
]

TENSORBOARD_FIX = "pip install 'nsres[tensorboard]' (or: pip install tensorboard==2.21.0)"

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


def require_tensorboard() -> None:
    """Fail at start, naming the fix, when TensorBoard output is asked for but not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        raise ConfigError(
            f"--tensorboard needs the tensorboard package: {TENSORBOARD_FIX}"
        ) from None


def open_writer(wanted: bool, files: RunFiles, generation: int) -> SummaryWriter | None:
    """A SummaryWriter on runs/<id>/tensorboard/, or None; redone generations are purged."""
    if not wanted:
        return None
    require_tensorboard()
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(files.root / "tensorboard"), purge_step=generation or None)


def write_scalars(writer: SummaryWriter | None, metrics: dict[str, Any]) -> None:
    """Write one generation's metrics as scalars (nothing without a writer)."""
    if writer is None:
        return
    for tag, value in tensorboard_scalars(metrics).items():
        writer.add_scalar(tag, value, metrics["generation"])
    writer.flush()
