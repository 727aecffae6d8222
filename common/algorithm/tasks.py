"""The unit of work of Algorithm 1 and the phases of a run, defined once for core and wire.

A ``Task`` names one episode: θ + sign·σ·ε(noise_index), played from ``episode_seed``. The
mirrored pairs of a generation share a noise index and a seed and differ in sign (+1, −1;
eq. 3 with mirrored sampling), and the unperturbed θ of the first loop and of the
evaluation episodes has sign 0. A ``Phase`` says which step of Algorithm 1 a job belongs to.

The strategy makes tasks, the rollout plays them and ``common.wire`` carries them (as
``[task_id, noise_index, sign, episode_seed]`` and the phase's value), so this module imports
nothing heavy: the algorithm's modules load without torch, OpenCV or ALE.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

__all__ = ["Phase", "Task"]


class Phase(StrEnum):
    """What a Job asks of workers, or (in Status) where the run is (Algorithm 1)."""

    INIT = "init"
    """Evaluate the initial meta-population members (to seed the archive)."""
    TRAIN = "train"
    """Evaluate mirrored perturbations θ ± σε of one parent (mirrored sampling)."""
    EVAL = "eval"
    """Evaluate the unperturbed parent θ (sign 0)."""
    DONE = "done"
    """The run is over (Status only; never a Job's phase)."""


@dataclass(frozen=True)
class Task:
    """One episode to evaluate: θ + sign·σ·ε(noise_index), played from episode_seed (eq. 3).

    task_id: index of the task in its job (≥ 0, unique per job).
    noise_index: offset of ε in the shared noise table (≥ 0).
    sign: +1 or −1 for the mirrored pair; 0 = the unperturbed θ (init/eval).
    episode_seed: environment seed in [0, 2**63).

    The wire checks these ranges on every Task it sends or receives.
    """

    task_id: int
    noise_index: int
    sign: int
    episode_seed: int
