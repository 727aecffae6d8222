"""Checkpoints of the strategy state: every parent's θ, Adam moments and BC, the RNG state,
the generation, the adaptive weights and the archive version.

A checkpoint holds only tensors and a JSON string, so ``torch.load(path, weights_only=True)``
opens it (never pickle of arbitrary objects). It is written to a temporary file, fsynced and
renamed, and the folder is fsynced after the rename, so a crash at any point leaves either the
previous checkpoint or the new one, and a completed save survives a power loss.

torch is imported by the functions that write and read, not with the module: a command
that only checks a run folder (``nsres run`` before its services start) never loads it.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.algorithm.strategy import Parent, State
from common.storage.runfiles import RunFiles, replace_durably

if TYPE_CHECKING:
    import torch

__all__ = ["CheckpointError", "load_checkpoint", "save_checkpoint", "save_generation"]

FORMAT, VERSION = "nsres-checkpoint", 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, foreign, damaged or of another version."""


def _tensor(a: np.ndarray) -> torch.Tensor:
    """A tensor that owns a copy of a (torch cannot wrap read-only arrays)."""
    import torch  # at first use (module docstring)

    return torch.from_numpy(np.array(a, copy=True))


def save_checkpoint(path: str | Path, state: State, extra: dict[str, Any] | None = None) -> None:
    """Atomically write state (and JSON-able extra info) to path."""
    import torch  # at first use (module docstring)

    path = Path(path)
    meta = {
        "generation": state.generation,
        "rng": state.rng,
        "reward_weight": state.reward_weight,
        "knn_weight": state.knn_weight,
        "best_return": state.best_return,
        "stall": state.stall,
        "archive_size": state.archive_size,
        "extra": extra or {},
        "parents": [
            {
                "adam_t": p.adam_t,
                "bc_index": p.bc_index,
                "eval_return": p.eval_return,
                "has_bc": p.bc is not None,
            }
            for p in state.parents
        ],
    }
    tensors: dict[str, torch.Tensor] = {}
    for i, p in enumerate(state.parents):
        tensors |= {
            f"theta_{i}": _tensor(p.theta),
            f"adam_m_{i}": _tensor(p.adam_m),
            f"adam_v_{i}": _tensor(p.adam_v),
        }
        if p.bc is not None:
            tensors[f"bc_{i}"] = _tensor(p.bc)
    blob = {"format": FORMAT, "version": VERSION, "meta": json.dumps(meta), "tensors": tensors}
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())
        replace_durably(tmp, path)
    except (OSError, RuntimeError) as err:  # torch re-raises a full disk as RuntimeError
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise CheckpointError(f"cannot write checkpoint {path}: {_write_failure(err)}") from None


def save_generation(
    files: RunFiles, state: State, metrics: dict[str, Any], extra: dict[str, Any]
) -> None:
    """A generation's checkpoints: ``best.pt`` (with its parent and evaluation return) when
    this generation's evaluation return is the best of the run so far, or no best was
    written yet, then ``latest.pt`` (state and extra) every generation.

    best.pt goes first: a save that stops between the two leaves latest.pt at the generation
    before, so a resume plays this one again, ties its best return and writes best.pt anew.
    The other order left a latest.pt whose best return counted a θ best.pt never got."""
    if metrics["eval_return"] >= state.best_return or not files.best.exists():
        best = {key: extra[key] for key in ("job_id",) if key in extra}
        best |= {"parent": metrics["parent"], "eval_return": metrics["eval_return"]}
        save_checkpoint(files.best, state, best)
    save_checkpoint(files.latest, state, extra)


def _write_failure(err: BaseException) -> str:
    """The OS's reason for a failed write (torch's zip writer hides it in the context)."""
    cause: BaseException | None = err
    while cause is not None and not isinstance(cause, OSError):
        cause = cause.__context__
    if isinstance(cause, OSError) and cause.strerror:
        return cause.strerror
    return str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__


def _load_failure(err: Exception) -> str:
    """torch.load's complaint in one short line: its first sentence (the rest is advice on
    torch's own bugs), at most 200 characters."""
    lines = str(err).strip().splitlines() or [type(err).__name__]
    if lines[0].startswith("Weights only load failed"):
        return "torch.load (weights_only) refused its contents"
    first = lines[0].split(". ")[0].rstrip(".")
    return first if len(first) <= 200 else f"{first[:199]}…"


def load_checkpoint(path: str | Path) -> tuple[State, dict[str, Any]]:
    """Read a checkpoint written by save_checkpoint: (state, extra)."""
    import torch  # at first use (module docstring)

    try:
        blob = torch.load(Path(path), weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint at {path}") from None
    except Exception as err:  # torch raises many types for damaged files
        raise CheckpointError(
            f"checkpoint {path} is damaged or not a checkpoint: {_load_failure(err)}"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an nsres checkpoint")
    if blob.get("version") != VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {blob.get('version')}, need {VERSION}"
        )
    meta, t = json.loads(blob["meta"]), blob["tensors"]
    parents = tuple(
        Parent(
            t[f"theta_{i}"].numpy(),
            t[f"adam_m_{i}"].numpy(),
            t[f"adam_v_{i}"].numpy(),
            p["adam_t"],
            t[f"bc_{i}"].numpy() if p["has_bc"] else None,
            p["bc_index"],
            p["eval_return"],
        )
        for i, p in enumerate(meta["parents"])
    )
    state = State(
        meta["generation"],
        parents,
        meta["rng"],
        meta["reward_weight"],
        meta["knn_weight"],
        meta["best_return"],
        meta["stall"],
        meta["archive_size"],
    )
    return state, meta["extra"]
