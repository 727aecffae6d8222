"""The archive's query time: ``archive_query_ms_p50``.

Novelty of one 5000-step RAM BC against 1000 of them (k = 10) through the archive's index,
against the plain ``sequence_distance`` loop on the same queries, whose answers are checked
equal. The BCs come from real Frostbite RAM trajectories (:func:`ram_trajectories`), built
as NS archives grow (:func:`lineage_archive`); the load rig queries archives built the same
way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from services.bench.report import BenchSettings, Figure, at_most

if TYPE_CHECKING:
    from common.storage.archive import Archive


def ram_trajectories(count: int, steps: int) -> list[np.ndarray]:
    """Real Frostbite RAM, one row per agent step, from biased random play (games chained)."""
    from common.episodes.envs import AtariEnv

    env = AtariEnv("frostbite")
    out = []
    for seed in range(count):
        rng = np.random.default_rng(seed)
        env.reset(seed)
        rows, action = np.empty((steps, 128), np.uint8), 0
        for t in range(steps):
            if rng.random() < 0.1:  # mostly one action held, sometimes none: long games
                action = int(rng.integers(env.num_actions)) if rng.random() < 0.5 else 0
            for _ in range(4):
                env.ale.act(env.actions[action])
                if env.ale.game_over():
                    env.ale.reset_game()
                    break
            env.ale.getRAM(rows[t])
        out.append(rows)
    return out


def lineage_archive(pool: list[np.ndarray], length: int, seed: int) -> Callable[[], np.ndarray]:
    """A BC maker like an NS archive: 10 lineages, each a real trajectory that diverges.

    A BC follows its lineage's trajectory (from the lineage's start offset) up to a random
    step, then another real trajectory; 30% are shorter than ``length``.
    """
    rng = np.random.default_rng(seed)
    span = min(len(p) for p in pool) - length
    lineages = [(int(rng.integers(len(pool))), int(rng.integers(0, span))) for _ in range(10)]

    def make() -> np.ndarray:
        trajectory, start = lineages[int(rng.integers(len(lineages)))]
        steps = length if rng.random() < 0.7 else int(rng.integers(length // 5, length))
        split = min(steps, int(rng.uniform(0.2, 1.0) * length))
        other, offset = pool[int(rng.integers(len(pool)))], int(rng.integers(0, span))
        head = pool[trajectory][start : start + split]
        return np.concatenate([head, other[offset : offset + steps - split]])

    return make


def build_archive(
    entries: int, steps: int, path: Path | None = None
) -> tuple[Archive, Callable[[], np.ndarray]]:
    """An archive of ``entries`` lineage BCs of up to ``steps`` steps (on disk under path if
    given), and the maker of more BCs like them (queries)."""
    from common.storage.archive import Archive

    pool = ram_trajectories(3, steps + 500)
    make = lineage_archive(pool, steps, seed=1)
    archive = Archive(path)
    for i in range(entries):
        archive.add(i, make())
    return archive, make


def _fast_ms(archive: Archive, queries: list[np.ndarray]) -> list[float]:
    """Milliseconds of each query through the archive's index (built once beforehand)."""
    archive.novelty(queries[:1], 10)  # builds the dense summaries once
    fast = []
    for query in queries:
        start = time.perf_counter()
        archive.novelty([query], 10)
        fast.append(1e3 * (time.perf_counter() - start))
    return fast


def _plain_ms(archive: Archive, queries: list[np.ndarray]) -> list[float]:
    """Milliseconds of each query on the plain loop, whose answers must be the index's."""
    from common.algorithm.novelty import sequence_novelty

    plain = []
    for query in queries:
        start = time.perf_counter()
        expected = sequence_novelty([query], archive.bcs, 10)
        plain.append(1e3 * (time.perf_counter() - start))
        got = archive.novelty([query], 10)
        if not all(np.array_equal(a, b) for a, b in zip(expected, got, strict=True)):
            raise RuntimeError("the archive's fast novelty differs from the plain reference")
    return plain


def measure_archive(settings: BenchSettings) -> list[Figure]:
    """Novelty query p50 against 1000 RAM BCs of 5000 steps, fast index vs plain loop."""
    import torch

    torch.set_num_threads(1)
    archive, make = build_archive(settings.archive_entries, settings.archive_steps)
    queries = [make() for _ in range(settings.archive_queries)]
    fast = _fast_ms(archive, queries)
    plain = _plain_ms(archive, queries[: settings.plain_queries])
    ours, reference = float(np.median(fast)), float(np.median(plain))
    goal_text, met = at_most(ours, 20.0)
    return [
        Figure(
            "archive_query_ms_p50",
            ours,
            reference,
            "ms",
            "plain sequence_distance loop, same queries (answers checked equal); goal 20 ms",
            f"ours {goal_text}",
            met,
        )
    ]
