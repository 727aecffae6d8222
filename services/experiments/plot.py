"""``nsres plot RUN…``: the thesis' figures from run folders, as PNG and SVG.

- ``scores``: score per generation, one panel per game (thesis Figs. 5–7). Every group of
  repeated runs of that game sits in it side by side, e.g. ES, NSR-ES (KNN) and NSR-ES (LID),
  each as its mean over the repeats (line) and their per-generation min–max (band).
- ``novelty``: the mean KNN and mean LID novelty of the perturbations per generation, each
  min–max normalised to [0, 1], one panel per group (Fig. 8, §5.3.3).
- ``maze``, when there are runs of the deceptive maze (``nsres/HardMaze-v0``): where each
  run's archived behaviours ended, one panel per group, as Lehman & Stanley draw it.

Legends sit outside the axes, so they never hide a curve. The numbers come from
``common.analysis.runs``; this module only draws (Agg backend, no display).
"""

from __future__ import annotations

import argparse
import logging
import sys
import textwrap
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from common.analysis.runs import SCORE_COLUMNS, Group, load_groups, novelty_curves, score_band
from services.args import error_line

if TYPE_CHECKING:
    import numpy as np
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

log = logging.getLogger("nsres.plot")

SCORE_LABELS = {
    "eval_return": "score (evaluation return of θ)",
    "best_eval_return": "best evaluation return so far",
    "return_max": "best perturbation return",
    "return_mean": "mean perturbation return",
}
PANEL_WIDTH, PANEL_HEIGHT = 8.0, 4.2
"""Inches per score panel, its legend (on the right) included."""
DPI_RANGE = (10, 1200)
"""The PNG resolutions plot takes: below, text is unreadable; above, a figure of a few
panels takes gigabytes."""
NEEDED = ("knn_mean", "lid_mean")
"""Columns the novelty figure draws, besides the score column."""


def dpi(text: str) -> int:
    """An argparse type: a whole number of dots per inch in DPI_RANGE."""
    low, high = DPI_RANGE
    text = text.strip()
    if not (text.isascii() and text.isdigit() and low <= int(text) <= high):
        raise argparse.ArgumentTypeError(f"must be a whole number from {low} to {high},"
                                         f" got {text!r}")  # fmt: skip
    return int(text)


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres plot."""
    parser.add_argument("runs", nargs="+", metavar="RUN", help="run folders, or folders of runs")
    parser.add_argument("--out", default="plots", help="output folder (default: %(default)s)")
    parser.add_argument(
        "--column",
        default="eval_return",
        choices=SCORE_COLUMNS,
        help="metrics column plotted as the score (default: %(default)s)",
    )
    # Deprecated name of --column (report's --score was a threshold; both now say what they are).
    parser.add_argument(
        "--score",
        dest="column",
        choices=SCORE_COLUMNS,
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )
    parser.add_argument(
        "--dpi",
        type=dpi,
        default=100,
        help=f"PNG resolution, {DPI_RANGE[0]} to {DPI_RANGE[1]} (default: %(default)s)",
    )


def _whole_generations(ax: Axes) -> None:
    """Ticks on whole generations only (matplotlib's auto locator, integers only)."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(nbins="auto", steps=[1, 2, 2.5, 5, 10], integer=True))


def _pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend (files only, never a window)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _runs(group: Group) -> str:
    """'1 run' or 'n runs'."""
    return _count(len(group.runs))


def _count(runs: int) -> str:
    """'1 run' or 'n runs'."""
    return f"{runs} run{'s' if runs != 1 else ''}"


LOOKS = ((0, "-"), (1, "--"), (0, ":"), (1, "-."), (0, "--"), (1, "-"), (0, "-."), (1, ":"))
"""How each ten groups look, in turn: tab20's dark (0) or light (1) shade of its ten hues,
and a line style. The first ten are tab10's colours, solid; no two of 80 groups look alike."""

Look = tuple[str, str]
"""A group's colour and line style."""


def _looks(groups: list[Group]) -> dict[str, Look]:
    """One colour and line style per group label without its game, the same in every panel
    (``LOOKS``): a colour of its own for each of 20 groups, and a line style beyond 10."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    tab20 = colormaps["tab20"]  # an int picks one of its 20 colours
    names = list(dict.fromkeys(g.short_label for g in groups))
    looks: dict[str, Look] = {}
    for i, name in enumerate(names):
        shade, style = LOOKS[i // 10 % len(LOOKS)]
        looks[name] = (to_hex(tab20(2 * (i % 10) + shade)), style)
    return looks


def _panel_title(game: str, cell: list[Group]) -> str:
    """'Frostbite: ES vs NSR-ES (KNN) vs NSR-ES (LID)', wrapped to fit the panel."""
    methods = " vs ".join(dict.fromkeys(g.method for g in cell))
    return textwrap.fill(f"{game}: {methods}", width=70, break_on_hyphens=False)  # not NSR-|ES


def _draw_scores(ax: Axes, cell: list[Group], column: str, looks: dict[str, Look]) -> None:
    """One game's groups as mean lines and min–max bands, legend to the right of the axes."""
    for group in cell:
        band = score_band(group, column)
        colour, style = looks[group.short_label]
        label = f"{group.short_label} ({_runs(group)})"
        ax.plot(band.generation, band.mean, color=colour, ls=style, lw=1.6, label=label)
        ax.fill_between(band.generation, band.low, band.high, color=colour, alpha=0.2, lw=0)
    ax.set_xlabel("generation")
    ax.set_ylabel(SCORE_LABELS[column])
    _whole_generations(ax)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)


def plot_scores(groups: list[Group], column: str, dpi: int) -> Figure:
    """Figs. 5–7: one panel per game, every group of it side by side as a line and a band."""
    plt = _pyplot()
    games = list(dict.fromkeys(g.env_id for g in sorted(groups, key=lambda g: g.env_id)))
    cols = min(len(games), 2)
    rows = -(-len(games) // cols)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(PANEL_WIDTH * cols, PANEL_HEIGHT * rows + 0.4),
        squeeze=False,
        dpi=dpi,
        layout="constrained",
    )
    looks = _looks(groups)
    for ax, game in zip(axes.flat, games, strict=False):
        cell = [g for g in groups if g.env_id == game]
        _draw_scores(ax, cell, column, looks)
        # From the axes' left edge on: centred over axes that a wide legend narrows, a long
        # title ran off the figure's left edge.
        ax.set_title(_panel_title(game, cell), fontsize=10, loc="left")
    for ax in list(axes.flat)[len(games) :]:
        fig.delaxes(ax)
    fig.suptitle("Score per generation: mean over repeats (line), min–max (band)", fontsize=11)
    return fig


def plot_novelty(groups: list[Group], dpi: int) -> Figure:
    """Fig. 8: normalised mean KNN and LID per generation, one panel per group."""
    plt = _pyplot()
    cols = min(len(groups), 3)
    rows = -(-len(groups) // cols)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(5.0 * cols, 3.3 * rows + 0.6),
        squeeze=False,
        dpi=dpi,
        layout="constrained",
    )
    for ax, group in zip(axes.flat, groups, strict=False):
        generation, knn, lid = novelty_curves(group)
        ax.plot(generation, knn, color="C0", lw=1.4, label="KNN (mean, min–max normalised)")
        ax.plot(generation, lid, color="C3", lw=1.4, label="LID (mean, min–max normalised)")
        title = textwrap.fill(f"{group.label}: {_runs(group)}", width=50, break_on_hyphens=False)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("generation")
        _whole_generations(ax)
        ax.set_ylabel("normalised novelty")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(groups) :]:
        fig.delaxes(ax)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    fig.suptitle("Novelty of the perturbations against the archive (KNN vs LID)", fontsize=11)
    return fig


def maze_arms(groups: list[Group]) -> dict[str, list[np.ndarray]]:
    """Each maze group's archived final positions, run by run (``archive_points``, read
    only), for the maze figure; groups of other envs, of a BC of your own (which need not be
    a position), and runs without an archive/ (a results copy) are left out."""
    from common.analysis.maze import archive_points
    from common.episodes.maze import ENV_ID

    arms: dict[str, list[np.ndarray]] = {}
    for group in groups:
        if group.env_id != ENV_ID or group.config.novelty.bc_custom:
            continue
        runs = [r for r in group.runs if (r.path / "archive" / "archive.bin").is_file()]
        if runs:
            arms[_arm_title(group, len(runs))] = [archive_points(r.path) for r in runs]
    return arms


def _arm_title(group: Group, drawn: int) -> str:
    """'ES (3 runs)': the runs a maze panel draws, and those it cannot (no archive/)."""
    missing = len(group.runs) - drawn
    without = f"; {missing} without an archive" if missing else ""
    return f"{group.short_label} ({_count(drawn)}{without})"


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
        groups = load_groups(args.runs, (args.column, *NEEDED))
        maze = maze_arms(groups)
    except (OSError, ValueError) as err:  # a damaged or unreadable run folder or archive
        print(f"nsres plot: {error_line(err)}", file=sys.stderr)
        return 2
    for warning in (w for group in groups for w in group.warnings()):
        print(f"nsres plot: warning: {warning}", file=sys.stderr)
    out = Path(args.out)
    try:
        paths = write_figure(plot_scores(groups, args.column, args.dpi), out, "scores")
        paths += write_figure(plot_novelty(groups, args.dpi), out, "novelty")
        if maze:
            from services.experiments.maze_figure import figure

            paths += write_figure(figure(maze, dpi=args.dpi), out, "maze")
    except OSError as err:
        print(f"nsres plot: cannot write the figures to --out {out}: {err}", file=sys.stderr)
        return 1
    for group in groups:
        runs = ", ".join(r.run_id for r in group.runs)
        print(f"{group.label}: {_runs(group)} ({runs}), {group.generations} generations")
    for path in paths:
        print(path)
    return 0
