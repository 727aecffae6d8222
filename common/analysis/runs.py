"""Run folders as numbers: repeats grouped, the thesis' figures and the comparison table.

Thesis §5.3: a score curve per group of repeated runs with the mean as a line and the
per-generation minimum and maximum over the repeats as a band (Figs. 5–7); the mean KNN and
LID novelty per generation, each min–max normalised to [0, 1] (Fig. 8, §5.3.3); maximum and
average scores, and how many generations a method needs to reach a score (§5.3.2).

Everything here reads run folders (``common.storage.runfiles``); nothing draws, prints or
touches the bus. ``services/experiments/plot.py`` and ``report.py`` are the thin commands on top.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.analysis import stats
from common.config import Config, flat_config
from common.storage.runfiles import METRIC_FIELDS, RunFiles, written_by

__all__ = [
    "GROUP_IGNORED",
    "SCORE_COLUMNS",
    "Band",
    "Group",
    "GroupSummary",
    "Run",
    "check_columns",
    "default_threshold",
    "env_threshold",
    "env_thresholds",
    "find_runs",
    "first_reach",
    "flat_config",
    "group_key",
    "group_runs",
    "load_groups",
    "load_run",
    "method_label",
    "metric_value",
    "minmax",
    "novelty_curves",
    "score_band",
    "series",
    "summarise",
    "summary_table",
    "threshold_for",
    "threshold_text",
]

SCORE_COLUMNS = ("eval_return", "best_eval_return", "return_max", "return_mean")
"""Columns that can serve as "the score"; ``eval_return`` (the updated θ's episode) is the
default, as in the NSR-ES papers' learning curves."""

GROUP_IGNORED = ("preset", "run.run_id", "run.seed", "run.out_dir")
"""Config fields that may differ between repeats of one experiment."""

ES_IGNORED = ("novelty.kind", "novelty.hybrid_knn_weight", "novelty.hybrid_delta")
"""Config fields plain ES never reads (w = 1): ES runs of any novelty kind are one experiment."""

ALGORITHM_ORDER = ("es", "ns-es", "nsr-es", "nsra-es")
NOVELTY_ORDER = ("knn", "lid", "hybrid")
NOVELTY_NAMES = {"knn": "KNN", "lid": "LID", "hybrid": "hybrid"}

log = logging.getLogger("nsres.analysis")


# --- runs and groups ------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """One run folder: its resolved config and its metrics, one float array per column."""

    path: Path
    config: Config
    metrics: dict[str, np.ndarray]
    columns: tuple[str, ...] = tuple(METRIC_FIELDS)
    """The columns its metrics.csv has (the others in ``metrics`` are all NaN)."""
    version: str | None = None
    """The nsres version its config.toml's ``[provenance]`` names (None: it names none)."""

    @property
    def run_id(self) -> str:
        """The run id (the folder name for runs made by nsres)."""
        return self.config.run.run_id or self.path.name

    @property
    def generations(self) -> int:
        """Generations with a metrics row."""
        return len(self.metrics["generation"])


def metric_value(cell: str) -> float:
    """A CSV cell as a float; empty or unparsable cells are NaN."""
    try:
        return float(cell)
    except (TypeError, ValueError):
        return math.nan


def load_run(path: str | Path) -> Run:
    """Read config.toml and metrics.csv of one run folder (rows of generations 0, 1, …; the
    columns of ``METRIC_FIELDS``). FileNotFoundError if it is not a run folder, ConfigError
    (a ValueError) naming the file, and the line if there is one, if its metrics.csv or its
    config.toml is not one nsres wrote (``RunFiles.read_metrics``, ``load_config``)."""
    files = RunFiles(path)
    if not files.config_path.exists():
        raise FileNotFoundError(f"{path} is not a run folder (no config.toml)")
    rows = files.read_metrics()
    if rows and (first := int(rows[0]["generation"])) > 0:
        missing = "0" if first == 1 else f"0–{first - 1}"
        raise ValueError(f"{files.metrics_path}: its first row is generation {first}: the"
                         f" rows of generation {missing} are missing")  # fmt: skip
    metrics = {c: np.array([metric_value(r.get(c, "")) for r in rows]) for c in METRIC_FIELDS}
    columns = tuple(rows[0]) if rows else ()
    version = written_by(files.config_path).get("nsres_version")
    config = files.load_config()
    return Run(Path(path), config, metrics, columns, str(version) if version else None)


def find_runs(paths: Iterable[str | Path]) -> list[Run]:
    """Runs named by paths: each a run folder, or a folder whose subfolders are run folders.
    A run folder named twice (``runs runs/r1``) is read once, with a warning."""
    folders: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if (path / "config.toml").exists():
            folders.append(path)
            continue
        children = _run_folders(path) if path.is_dir() else []
        if not children:
            raise FileNotFoundError(f"{path}: not a run folder nor a folder of run folders")
        folders += children
    return [load_run(folder) for folder in _once_each(folders)]


def _run_folders(path: Path) -> list[Path]:
    """The subfolders of path that hold a config.toml, in order; one it may not look into
    is left out with a warning naming it (a glob passed over it without a word)."""
    folders: list[Path] = []
    for child in sorted(p for p in path.iterdir() if p.is_dir()):
        try:
            if (child / "config.toml").exists():
                folders.append(child)
        except OSError as err:
            log.warning("%s: cannot look into it (%s): left out", child, err.strerror or err)
    return folders


def _once_each(folders: list[Path]) -> list[Path]:
    """folders without the repeats of one folder (by its resolved path), with a warning."""
    seen: dict[Path, Path] = {}
    for folder in folders:
        first = seen.setdefault(folder.resolve(), folder)
        if first is not folder:
            spelt = "" if folder == first else f" (as {folder} too)"
            log.warning("run folder %s is named twice%s: counted once", first, spelt)
    return list(seen.values())


def _grouping_fields(config: Config) -> dict[str, Any]:
    """The config fields that define an experiment (not seed, id, folder, nor unread ones)."""
    ignored = GROUP_IGNORED + (ES_IGNORED if config.strategy.algorithm.value == "es" else ())
    return {k: v for k, v in flat_config(config.to_dict()).items() if k not in ignored}


def group_key(config: Config) -> str:
    """Runs with equal keys are repeats of one experiment (same config up to the seed)."""
    return json.dumps(_grouping_fields(config), sort_keys=True)


@dataclass(frozen=True)
class Group:
    """Repeated runs of one experiment, with a short human label."""

    label: str
    runs: tuple[Run, ...]
    copies: tuple[tuple[Path, Path], ...] = ()
    """(kept, left out): two folders holding one run (its run id and seed), counted once."""

    @property
    def config(self) -> Config:
        """The config of the first run (equal to the others' up to the seed)."""
        return self.runs[0].config

    @property
    def env_id(self) -> str:
        """The game or gymnasium id."""
        return self.config.env.id

    @property
    def algorithm(self) -> str:
        """The strategy: es, ns-es, nsr-es or nsra-es."""
        return self.config.strategy.algorithm.value

    @property
    def novelty(self) -> str | None:
        """The novelty measure that drives the search (knn, lid, hybrid); None for ES."""
        return None if self.algorithm == "es" else self.config.novelty.kind.value

    @property
    def method(self) -> str:
        """What drives the search, as 'ES', 'NSR-ES (LID)' or 'NSRA-ES (hybrid)'."""
        return method_label(self.config)

    @property
    def short_label(self) -> str:
        """The label without its game, for a panel that names the game: 'NSR-ES (LID) k=10'."""
        return self.label.removeprefix(f"{self.env_id} ")

    @property
    def generations(self) -> int:
        """Generations every run of the group has reached."""
        return min(r.generations for r in self.runs)

    def mixed_code(self) -> str | None:
        """A warning naming the nsres versions the group's runs were made with, or None when
        they name one (or none): a version's results may differ from another's (CHANGELOG.md
        says which), so such a group may not be repeats of one experiment."""
        versions: dict[str, list[str]] = {}
        for run in self.runs:
            if run.version is not None:
                versions.setdefault(run.version, []).append(run.run_id)
        if len(versions) < 2:
            return None
        named = "; ".join(f"nsres {v}: {', '.join(ids)}" for v, ids in sorted(versions.items()))
        return (
            f"{self.label}: its runs were made by different nsres versions ({named}), whose"
            " results may differ (CHANGELOG.md says which changes do)"
        )

    def copied(self) -> str | None:
        """A warning naming the folders that hold one run twice (a copy such as ``r-s1.bak``
        beside ``r-s1``), each counted once, or None: a copy is not another repeat."""
        if not self.copies:
            return None
        named = "; ".join(f"{extra} is a copy of {kept}" for kept, extra in self.copies)
        return (
            f"{self.label}: {named} (the same run id and seed): each run counted once, the"
            " copy left out"
        )

    def warnings(self) -> list[str]:
        """Every warning about the group's runs (``copied``, ``uneven``, ``mixed_code``)."""
        found = (self.copied(), self.uneven(), self.mixed_code())
        return [w for w in found if w is not None]

    def uneven(self) -> str | None:
        """A warning naming the runs that cut the group short, or None when all reached the
        same generation (a group's curves and table stop where its shortest run stops)."""
        most = max(r.generations for r in self.runs)
        short = [r for r in self.runs if r.generations < most]
        if not short:
            return None
        names = ", ".join(f"{r.run_id} ({r.generations})" for r in short)
        return (
            f"{self.label}: cut to the {self.generations} generations every run reached;"
            f" {names} of {most} stopped early (a stray or unfinished run?)"
        )


def method_label(config: Config) -> str:
    """The algorithm and the novelty that drives it: 'ES', 'NS-ES (KNN)', 'NSR-ES (LID)'."""
    algorithm = config.strategy.algorithm.value.upper()
    if algorithm == "ES":
        return algorithm
    kind = config.novelty.kind.value
    return f"{algorithm} ({NOVELTY_NAMES.get(kind, kind)})"


def _base_label(config: Config) -> str:
    """'Frostbite NSR-ES (LID) k=10', or 'Frostbite ES' (k only matters to novelty search)."""
    method = method_label(config)
    label = f"{config.env.id} {method}"
    return label if method == "ES" else f"{label} k={config.novelty.k}"


def _labels(configs: list[Config]) -> list[str]:
    """Base labels, extended by the fields that tell groups with equal base labels apart."""
    bases = [_base_label(c) for c in configs]
    labels = list(bases)
    for base in set(bases):
        same = [i for i, b in enumerate(bases) if b == base]
        if len(same) < 2:
            continue
        fields = [_grouping_fields(configs[i]) for i in same]
        differing = sorted(k for k in fields[0] if len({json.dumps(f[k]) for f in fields}) > 1)
        for i, f in zip(same, fields, strict=True):
            extra = " ".join(f"{k.split('.')[-1]}={f[k]}" for k in differing)
            labels[i] = f"{base} {extra}"
    return labels


def _one_each(runs: list[Run]) -> tuple[list[Run], list[tuple[Path, Path]]]:
    """Repeats with one folder per run (run id and seed), the one named as its run id first,
    sorted by seed; and the (kept, left out) folders of each run found twice."""
    kept: dict[tuple[str, int], Run] = {}
    copies: list[tuple[Path, Path]] = []
    for run in sorted(runs, key=lambda r: (r.path.name != r.run_id, str(r.path))):
        first = kept.setdefault((run.run_id, run.config.run.seed), run)
        if first is not run:
            copies.append((first.path, run.path))
    return sorted(kept.values(), key=lambda r: (r.config.run.seed, r.run_id)), copies


def group_runs(runs: Sequence[Run]) -> list[Group]:
    """Runs grouped into repeats, ordered by game, algorithm, novelty (KNN, LID, hybrid), k.

    Runs without any metrics row are left out, and a run found in two folders (a copy) is
    counted once (``Group.copied`` names them).
    """
    by_key: dict[str, list[Run]] = {}
    for run in runs:
        if run.generations:
            by_key.setdefault(group_key(run.config), []).append(run)
    members = [_one_each(rs) for rs in by_key.values()]
    labels = _labels([rs[0].config for rs, _ in members])
    groups = [
        Group(label, tuple(rs), tuple(copies))
        for label, (rs, copies) in zip(labels, members, strict=True)
    ]

    def order(g: Group) -> tuple:
        algorithm = ALGORITHM_ORDER.index(g.algorithm) if g.algorithm in ALGORITHM_ORDER else 99
        kind = NOVELTY_ORDER.index(g.novelty) if g.novelty in NOVELTY_ORDER else -1
        return (g.env_id, algorithm, kind, g.config.novelty.k, g.label)

    return sorted(groups, key=order)


def check_columns(groups: Sequence[Group], columns: Sequence[str]) -> None:
    """ValueError naming the first run whose metrics.csv lacks one of columns (its cells
    would all read as missing)."""
    for run in (r for g in groups for r in g.runs):
        if missing := [c for c in columns if c not in run.columns]:
            raise ValueError(f"{run.path / 'metrics.csv'} has no {missing[0]} column: not a"
                             " metrics.csv nsres wrote, or a column was cut from it")  # fmt: skip


def load_groups(paths: Iterable[str | Path], columns: Sequence[str] = ()) -> list[Group]:
    """``group_runs(find_runs(paths))``, warning of each run left out as it has no metrics
    row yet; ValueError naming them if none has one, or a run lacks one of columns
    (``check_columns``)."""
    runs = find_runs(paths)
    empty = [r.path for r in runs if not r.generations]
    if len(empty) == len(runs):
        raise ValueError(f"none of these runs has a metrics row yet: {_some(empty)}")
    for path in empty:
        log.warning("run folder %s has no metrics row yet: left out", path)
    groups = group_runs(runs)
    check_columns(groups, columns)
    return groups


def _some(paths: Sequence[Path], most: int = 5) -> str:
    """'a, b, c' or, beyond most, 'a, b, c, d, e and 7 more'."""
    named = ", ".join(map(str, paths[:most]))
    return named if len(paths) <= most else f"{named} and {len(paths) - most} more"


# --- curves (Figs. 5–8) ---------------------------------------------------------------


def series(group: Group, column: str) -> np.ndarray:
    """(runs, generations) values of a metrics column over the generations all runs reached."""
    if column not in METRIC_FIELDS:
        raise ValueError(f"unknown metrics column {column!r}")
    n = group.generations
    return np.stack([run.metrics[column][:n] for run in group.runs])


@dataclass(frozen=True)
class Band:
    """A score curve over repeats: the mean as a line, min and max as a band (Figs. 5–7)."""

    generation: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray


def score_band(group: Group, column: str = "eval_return") -> Band:
    """Mean, minimum and maximum over the group's runs of column, per generation."""
    values = series(group, column)
    generation = group.runs[0].metrics["generation"][: group.generations]
    return Band(generation, values.mean(axis=0), values.min(axis=0), values.max(axis=0))


def minmax(values: np.ndarray) -> np.ndarray:
    """values scaled to [0, 1] by their min and max (NaNs ignored); a constant gives 0."""
    values = np.asarray(values, dtype=np.float64)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return np.zeros_like(values)
    low, high = finite.min(), finite.max()
    if high == low:
        return np.where(np.isfinite(values), 0.0, np.nan)
    return (values - low) / (high - low)


def novelty_curves(group: Group) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(generation, KNN, LID): each the mean over runs, then min–max normalised (Fig. 8)."""
    generation = group.runs[0].metrics["generation"][: group.generations]
    knn = minmax(series(group, "knn_mean").mean(axis=0))
    lid = minmax(series(group, "lid_mean").mean(axis=0))
    return generation, knn, lid


# --- the comparison table (§5.3.2, §5.3.3) --------------------------------------------


def first_reach(scores: np.ndarray, threshold: float) -> int | None:
    """Generations run until a score first reached threshold (row g counts g + 1), or None."""
    hits = np.flatnonzero(np.asarray(scores) >= threshold)
    return int(hits[0]) + 1 if hits.size else None


def env_threshold(groups: Sequence[Group]) -> tuple[float, str] | None:
    """The return at which the env counts as solved, gymnasium's ``reward_threshold`` of its
    spec (CartPole-v1 475, the maze 7.25: its goal reached), with where it comes from; None
    unless every group plays the one env that has one, each run for the env's full episode
    (a shorter ``env.timestep_limit`` may make it out of reach)."""
    import gymnasium as gym

    import common.episodes.maze  # noqa: F401 - registers nsres/HardMaze-v0

    ids = {g.env_id for g in groups}
    spec = gym.registry.get(next(iter(ids))) if len(ids) == 1 else None
    if spec is None or spec.reward_threshold is None:
        return None
    steps = spec.max_episode_steps
    limits = (r.config.env.timestep_limit for g in groups for r in g.runs)
    if steps is not None and any(limit < steps for limit in limits):
        return None
    return float(spec.reward_threshold), f"{spec.id}'s reward_threshold"


def threshold_for(groups: Sequence[Group], column: str = "eval_return") -> tuple[float, str]:
    """The threshold a report counts runs reaching when none is given, with where it comes
    from: the env's own solved return (``env_threshold``), else ``default_threshold``."""
    return env_threshold(groups) or (
        default_threshold(groups, column),
        "median of the runs' maxima",
    )


def env_thresholds(
    groups: Sequence[Group], column: str = "eval_return"
) -> dict[str, tuple[float, str]]:
    """Each env's threshold when none is given, with where it comes from: ``threshold_for``
    of that env's groups alone, so that another game's runs never move it."""
    envs = dict.fromkeys(g.env_id for g in groups)
    return {env: threshold_for([g for g in groups if g.env_id == env], column) for env in envs}


def default_threshold(groups: Sequence[Group], column: str = "eval_return") -> float:
    """The median over all runs of each run's maximum score: half the runs reach it.
    Runs without any score in column are left out; ValueError if no run has one."""
    scores = [s[np.isfinite(s)] for g in groups for s in series(g, column)]
    maxima = [float(s.max()) for s in scores if s.size]
    if not maxima:
        raise ValueError(f"no run has a score in {column}: its cells are all empty")
    return float(np.median(maxima))


@dataclass(frozen=True)
class GroupSummary:
    """One row of the thesis' comparison of ES and KNN- and LID-driven NSR-ES."""

    group: str
    env: str
    algorithm: str
    novelty: str | None
    """The novelty that drives the search; None for ES."""
    k: int
    runs: int
    generations: int
    max_score: float
    """Highest score of any run in any generation."""
    mean_score: float
    """Average score over runs and generations."""
    mean_score_sd: float
    """Standard deviation over runs of each run's mean score (NaN for one run)."""
    mean_score_low: float
    mean_score_high: float
    """95 % percentile bootstrap interval of the mean score over runs."""
    final_score: float
    """Average over runs of the last common generation's score."""
    threshold: float
    runs_reaching: int
    """Runs that reached threshold at all."""
    success_rate: float
    """runs_reaching / runs."""
    success_low: float
    success_high: float
    """Exact (Clopper–Pearson) 95 % interval of the success rate; NaN without SciPy."""
    median_reach: float | None
    """Median over the runs that reached threshold of the generations each needed."""
    first_reach: int | None
    """Fewest generations any run needed to reach threshold."""
    knn_mean: float
    lid_mean: float
    knn_lid_corr: float
    """Pearson correlation of the mean KNN and mean LID curves (same trend: near 1)."""
    knn_fluctuation: float
    """Mean absolute change per generation of the normalised KNN curve (Fig. 8)."""
    lid_fluctuation: float
    """The same for LID."""
    against: str | None = None
    """The reference group of ``fisher_p``."""
    fisher_p: float | None = None
    """Two-sided Fisher exact p of runs_reaching against the reference group's."""

    @property
    def mean_score_ci(self) -> tuple[float, float]:
        """The bootstrap interval of the mean score."""
        return self.mean_score_low, self.mean_score_high

    @property
    def success_ci(self) -> tuple[float, float]:
        """The exact interval of the success rate."""
        return self.success_low, self.success_high


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation, NaN when either series is constant or too short."""
    if a.size < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    return float(np.corrcoef(a, b)[0, 1])


def _fluctuation(curve: np.ndarray) -> float:
    """Mean absolute step of a curve (NaN for fewer than two points)."""
    return float(np.mean(np.abs(np.diff(curve)))) if curve.size > 1 else math.nan


def summarise(group: Group, column: str, threshold: float) -> GroupSummary:
    """The comparison row of one group, scored by column."""
    scores = series(group, column)
    reach = [first_reach(s, threshold) for s in scores]
    reached = [r for r in reach if r is not None]
    knn, lid = series(group, "knn_mean").mean(axis=0), series(group, "lid_mean").mean(axis=0)
    _, knn_norm, lid_norm = novelty_curves(group)
    run_means = np.nanmean(scores, axis=1)
    low, high = stats.bootstrap_mean(run_means)
    rate = stats.clopper_pearson(len(reached), len(reach)) if stats.available() else (math.nan,) * 2
    return GroupSummary(
        group=group.label,
        env=group.env_id,
        algorithm=group.algorithm,
        novelty=group.novelty,
        k=group.config.novelty.k,
        runs=len(group.runs),
        generations=group.generations,
        max_score=float(np.nanmax(scores)),
        mean_score=float(np.nanmean(scores)),
        mean_score_sd=float(np.std(run_means, ddof=1)) if len(run_means) > 1 else math.nan,
        mean_score_low=low,
        mean_score_high=high,
        final_score=float(np.nanmean(scores[:, -1])),
        threshold=float(threshold),
        runs_reaching=len(reached),
        success_rate=len(reached) / len(reach),
        success_low=rate[0],
        success_high=rate[1],
        median_reach=float(np.median(reached)) if reached else None,
        first_reach=min(reached) if reached else None,
        knn_mean=float(np.nanmean(knn)),
        lid_mean=float(np.nanmean(lid)),
        knn_lid_corr=_corr(knn, lid),
        knn_fluctuation=_fluctuation(knn_norm),
        lid_fluctuation=_fluctuation(lid_norm),
    )


def compare(summaries: Sequence[GroupSummary], against: str) -> list[GroupSummary]:
    """The summaries with Fisher's exact p of each group's successes against group against.

    against is a group's label or its method ('ES', 'NSR-ES (KNN)'); it must name one group.
    """
    matches = [s for s in summaries if against in (s.group, _method(s))]
    if len(matches) != 1:
        names = "; ".join(s.group for s in summaries)
        how = "names no group" if not matches else "names several groups"
        raise ValueError(f"--against {against!r} {how} (groups: {names})")
    ref = matches[0]
    return [
        s
        if s is ref
        else replace(
            s,
            against=ref.group,
            fisher_p=stats.fisher_p(s.runs_reaching, s.runs, ref.runs_reaching, ref.runs),
        )
        for s in summaries
    ]


def _method(summary: GroupSummary) -> str:
    """'ES' or 'NSR-ES (KNN)': the label of a summary without its game and k."""
    if summary.novelty is None:
        return summary.algorithm.upper()
    return f"{summary.algorithm.upper()} ({NOVELTY_NAMES.get(summary.novelty, summary.novelty)})"


SUMMARY_HEADERS = (
    ("group", "group"),
    ("runs", "runs"),
    ("generations", "generations"),
    ("max_score", "max score"),
    ("mean_score", "mean score"),
    ("mean_score_sd", "sd over runs"),
    ("mean_score_ci", "95 % CI"),
    ("final_score", "final score"),
    ("runs_reaching", "runs reaching {threshold}"),
    ("success_rate", "success rate"),
    ("success_ci", "95 % CI (exact)"),
    ("median_reach", "median generations to {threshold}"),
    ("first_reach", "fewest generations to {threshold}"),
    ("knn_mean", "mean KNN"),
    ("lid_mean", "mean LID"),
    ("knn_lid_corr", "KNN–LID corr"),
    ("knn_fluctuation", "KNN fluctuation"),
    ("lid_fluctuation", "LID fluctuation"),
)
"""(field, human header) of the comparison table, in order."""


def threshold_text(value: float) -> str:
    """A threshold in full, as given: the shortest text that reads back as it (200, 209.99,
    12345, -1000), never rounded to a table's 4 digits (which made 209.99 read 210)."""
    return repr(float(value)).removesuffix(".0")


def _fmt(value: Any, field: str = "") -> str:
    """A table cell: 4 significant digits for floats (thresholds in full), rates in %, '–'
    for missing values."""
    if isinstance(value, tuple):
        if any(v is None or math.isnan(v) for v in value):
            return "–"
        inner = "success_rate" if field == "success_ci" else ""
        low, high = (_fmt(v, inner) for v in value)
        return f"[{low}, {high}]"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if field == "success_rate":
        return f"{value:.0%}"
    if field == "threshold":
        return threshold_text(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


MACHINE_EXTRA = ("env", "algorithm", "novelty", "k", "threshold", "against", "fisher_p")
"""Fields the CSV table adds after SUMMARY_HEADERS' columns."""


def _machine_cell(value: Any) -> str:
    """A CSV cell: full-precision floats (repr), '' for missing values."""
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


MACHINE_SPLIT = {
    "mean_score_ci": ("mean_score_low", "mean_score_high"),
    "success_ci": ("success_low", "success_high"),
}
"""Interval columns, which the CSV table gives as two numbers each."""


def summary_table(summaries: Sequence[GroupSummary], machine: bool = False) -> list[list[str]]:
    """Header row plus one row per group; machine=True gives field names and full floats.

    The headers name the threshold when every row has the same one; else a threshold column
    gives each row's. A Fisher p column follows when the summaries were compared against a
    group.
    """
    if not summaries:
        return []
    if machine:
        fields = [n for f, _ in SUMMARY_HEADERS for n in MACHINE_SPLIT.get(f, (f,))]
        fields += list(MACHINE_EXTRA)
        return [fields] + [[_machine_cell(getattr(s, f)) for f in fields] for s in summaries]
    headers = list(SUMMARY_HEADERS)
    values = {s.threshold for s in summaries}
    threshold = threshold_text(min(values)) if len(values) == 1 else "threshold"
    if len(values) > 1:  # each row its own (groups of different envs)
        headers.insert([f for f, _ in headers].index("runs_reaching"), ("threshold", "threshold"))
    against = next((s.against for s in summaries if s.against), None)
    if against:
        at = [f for f, _ in headers].index("success_ci") + 1
        headers.insert(at, ("fisher_p", f"Fisher p vs {against}"))
    head = [h.format(threshold=threshold) for _, h in headers]
    return [head] + [[_fmt(getattr(s, f), f) for f, _ in headers] for s in summaries]
