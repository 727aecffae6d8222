"""``nsres plot RUN…``: the thesis' figures from run folders, as PNG and SVG.

- ``scores``: score per generation of each group of repeated runs, the mean as a line and
  the min–max over the repeats as a band (thesis Figs. 5–7). One row per game, one column
  per novelty measure that drives the search, so KNN-driven and LID-driven runs sit side by
  side on one page with a shared score axis.
- ``novelty``: the mean KNN and mean LID novelty of the perturbations per generation, each
  min–max normalised to [0, 1], one panel per group (Fig. 8, §5.3.3).

The numbers come from ``common.analysis``; this module only draws (Agg backend, no display).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from common.analysis import SCORE_COLUMNS, Group, load_groups, novelty_curves, score_band

if TYPE_CHECKING:
    from matplotlib.figure import Figure

log = logging.getLogger("nsres.plot")

SCORE_LABELS = {
    "eval_return": "score (evaluation return of θ)",
    "best_eval_return": "best evaluation return so far",
    "return_max": "best perturbation return",
    "return_mean": "mean perturbation return",
}


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres plot."""
    parser.add_argument("runs", nargs="+", metavar="RUN", help="run folders, or folders of runs")
    parser.add_argument("--out", default="plots", help="output folder (default: %(default)s)")
    parser.add_argument(
        "--score",
        default="eval_return",
        choices=SCORE_COLUMNS,
        help="metrics column plotted as the score (default: %(default)s)",
    )
    parser.add_argument("--dpi", type=int, default=100, help="PNG resolution (default: 100)")


def _pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend (files only, never a window)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _columns(groups: list[Group]) -> list[str]:
    """Novelty kinds present, KNN first (the thesis' left panels), then LID, then hybrid."""
    present = {g.novelty for g in groups}
    return [k for k in ("knn", "lid", "hybrid") if k in present] + sorted(
        present - {"knn", "lid", "hybrid"}
    )


def plot_scores(groups: list[Group], column: str, dpi: int) -> Figure:
    """Figs. 5–7: rows are games, columns novelty measures; a line and band per group."""
    plt = _pyplot()
    games = sorted({g.env_id for g in groups})
    kinds = _columns(groups)
    fig, axes = plt.subplots(
        len(games),
        len(kinds),
        figsize=(5.0 * len(kinds), 3.3 * len(games)),
        sharey="row",
        squeeze=False,
        dpi=dpi,
    )
    for row, game in enumerate(games):
        for col, kind in enumerate(kinds):
            ax = axes[row][col]
            cell = [g for g in groups if g.env_id == game and g.novelty == kind]
            for index, group in enumerate(cell):
                band = score_band(group, column)
                colour = f"C{index}"
                runs = len(group.runs)
                label = f"{group.label} (mean of {runs} run{'s' if runs > 1 else ''})"
                ax.plot(band.generation, band.mean, color=colour, lw=1.6, label=label)
                ax.fill_between(band.generation, band.low, band.high, color=colour, alpha=0.25)
            ax.set_title(f"{game} — {kind.upper()}-driven NSR-ES", fontsize=10)
            ax.set_xlabel("generation")
            ax.xaxis.get_major_locator().set_params(integer=True)
            if col == 0:
                ax.set_ylabel(SCORE_LABELS[column])
            if cell:
                ax.legend(fontsize=7, loc="best")
            else:
                ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
            ax.grid(alpha=0.3)
    fig.suptitle("Score per generation: mean over repeats (line), min–max (band)", fontsize=11)
    fig.tight_layout()
    return fig


def plot_novelty(groups: list[Group], dpi: int) -> Figure:
    """Fig. 8: normalised mean KNN and LID per generation, one panel per group."""
    plt = _pyplot()
    cols = min(len(groups), 3)
    rows = -(-len(groups) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.0 * cols, 3.3 * rows), squeeze=False, dpi=dpi)
    for ax, group in zip(axes.flat, groups, strict=False):
        generation, knn, lid = novelty_curves(group)
        ax.plot(generation, knn, color="C0", lw=1.4, label="KNN (mean, min–max normalised)")
        ax.plot(generation, lid, color="C3", lw=1.4, label="LID (mean, min–max normalised)")
        runs = len(group.runs)
        ax.set_title(f"{group.label}: {runs} run{'s' if runs > 1 else ''}", fontsize=10)
        ax.set_xlabel("generation")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_ylabel("normalised novelty")
        ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(groups) :]:
        ax.set_visible(False)
    fig.suptitle("Novelty of the perturbations against the archive (KNN vs LID)", fontsize=11)
    fig.tight_layout()
    return fig


def write_figure(fig: Figure, out: Path, name: str) -> list[Path]:
    """Save fig as out/name.png and out/name.svg; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.png", out / f"{name}.svg"]
    for path in paths:
        fig.savefig(path, metadata={"Date": None} if path.suffix == ".svg" else None)
    _pyplot().close(fig)
    return paths


def run(args: argparse.Namespace) -> int:
    """Draw the figures of the given runs into --out."""
    try:
        groups = load_groups(args.runs)
    except (FileNotFoundError, ValueError) as err:
        print(f"nsres plot: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        paths = write_figure(plot_scores(groups, args.score, args.dpi), out, "scores")
        paths += write_figure(plot_novelty(groups, args.dpi), out, "novelty")
    except OSError as err:
        print(f"nsres plot: cannot write the figures to --out {out}: {err}", file=sys.stderr)
        return 1
    for group in groups:
        runs = ", ".join(r.run_id for r in group.runs)
        print(f"{group.label}: {len(group.runs)} runs ({runs}), {group.generations} generations")
    for path in paths:
        print(path)
    return 0
