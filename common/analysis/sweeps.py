"""Sweeps of one preset over seeds, values of k and novelty kinds: their configs and what a
run folder holds.

``nsres sweep`` (``services/experiments/sweep.py``) names each run ``<name>-k<k>-s<seed>``
(``<name>-<kind>-k<k>-s<seed>`` when it sweeps novelty kinds too), skips the finished ones,
resumes the interrupted ones and refuses a folder whose config differs from the one asked
for; these are the pieces it decides with.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Sequence
from pathlib import Path

from common.config import Config, ConfigError, NoveltyKind
from common.storage.runfiles import RunFiles

__all__ = [
    "RunStatus",
    "parse_int_list",
    "parse_kinds",
    "run_status",
    "sweep_configs",
]


MAX_SWEEP_VALUES = 10_000
"""The most values a sweep's list may hold (each is a run): a typo such as 0-40000000 is
named at once instead of planned for minutes in gigabytes of memory."""


def parse_int_list(text: str, what: str) -> list[int]:
    """'0,1,2' or '0-4' (inclusive) as a list of distinct non-negative ints, in order."""
    values: list[int] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if match is None:
            raise ValueError(f"{what}: expected integers like 0,1,2 or 0-4, got {text!r}")
        start, end = int(match[1]), int(match[2] or match[1])
        if end < start:
            raise ValueError(f"{what}: the range {part!r} runs backwards; write {end}-{start}")
        if len(values) + end - start + 1 > MAX_SWEEP_VALUES:
            raise ValueError(f"{what}: {text!r} holds more than {MAX_SWEEP_VALUES:,} values"
                             " (each is a run)")  # fmt: skip
        values += range(start, end + 1)
    if not values:
        raise ValueError(f"{what}: no values in {text!r}")
    return list(dict.fromkeys(values))


def parse_kinds(text: str, what: str) -> list[NoveltyKind]:
    """'knn,lid' as a list of distinct novelty kinds, in order."""
    words = [w.strip() for w in text.split(",") if w.strip()]
    allowed = ", ".join(k.value for k in NoveltyKind)
    for word in words:
        if word not in set(NoveltyKind):
            raise ValueError(f"{what}: expected novelty kinds among {allowed}, got {word!r}")
    if not words:
        raise ValueError(f"{what}: no novelty kinds in {text!r}")
    return [NoveltyKind(w) for w in dict.fromkeys(words)]


def sweep_configs(
    base: Config,
    name: str,
    seeds: Sequence[int],
    ks: Sequence[int],
    kinds: Sequence[NoveltyKind] = (),
) -> list[Config]:
    """One config per (kind, k, seed), with run id '<name>-k<k>-s<seed>', or
    '<name>-<kind>-k<k>-s<seed>' when kinds are given (stable, so it can resume)."""
    each: Sequence[NoveltyKind | None] = kinds or [None]
    axes = [(kind, k, seed) for kind in each for k in ks for seed in seeds]
    return [_one(base, name, kind, k, seed) for kind, k, seed in axes]


def _one(base: Config, name: str, kind: NoveltyKind | None, k: int, seed: int) -> Config:
    """The config of one sweep run (the base's novelty kind when kind is None)."""
    fields: dict[str, object] = {"novelty.k": k, "run.seed": seed}
    if kind is None:
        return base.replace(**fields, **{"run.run_id": f"{name}-k{k}-s{seed}"})
    run_id = f"{name}-{kind.value}-k{k}-s{seed}"
    return base.replace(**fields, **{"novelty.kind": kind.value, "run.run_id": run_id})


class RunStatus(enum.StrEnum):
    """Where a sweep's run stands on disk."""

    NEW = "new"
    """No folder, or a folder without a checkpoint and at most the generation-0 row a crash
    before the first checkpoint leaves: start from scratch."""
    PARTIAL = "partial"
    """A checkpoint but fewer metrics rows than generations: resume."""
    DONE = "done"
    """Metrics for every generation (with or without checkpoints): skip."""


def run_status(path: str | Path, generations: int) -> RunStatus:
    """NEW, PARTIAL or DONE for the run folder at path with this generation budget; a
    damaged metrics.csv is a ConfigError naming its line (``RunFiles.read_metrics``), and
    rows beyond generation 0 with no checkpoint to resume them from one naming the folder
    (a fresh start would throw them away, a resume has nothing to go on from)."""
    files = RunFiles(path)
    rows = {int(r["generation"]) for r in files.read_metrics()}  # checked integers
    if rows >= set(range(generations)):
        return RunStatus.DONE
    if files.latest.exists():
        return RunStatus.PARTIAL
    if rows - {0}:
        raise ConfigError(
            f"{files.root} holds the metrics of generations 0-{max(rows)} of {generations} but"
            f" no checkpoint ({files.latest}) to resume them from; the sweep neither empties"
            " nor redoes them: move the folder away, or use another --out-dir or --name"
        )
    return RunStatus.NEW
