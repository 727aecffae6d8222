"""The maze figure: walls, start, goal, trap and each arm's archived final positions."""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from common.episodes.maze import GOAL, GOAL_RADIUS, SIZE, START, TRAP, WALLS

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["draw", "figure", "run_colours"]


def figure(arms: Mapping[str, Sequence[np.ndarray]], columns: int = 3, dpi: int = 120) -> Figure:
    """One panel per arm: walls, start (square), goal (disc), trap (cross), and each run's
    archived final positions (one colour a run, ``run_colours``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = max(1, min(columns, len(arms)))
    rows = max(1, math.ceil(len(arms) / columns))
    fig, axes = plt.subplots(
        rows, columns, figsize=(3.2 * columns, 3.3 * rows), squeeze=False, dpi=dpi
    )
    for ax in axes.flat[len(arms) :]:
        ax.set_visible(False)
    for ax, (name, runs) in zip(axes.flat, arms.items(), strict=False):
        for (x0, y0), (x1, y1) in WALLS:
            ax.plot((x0, x1), (y0, y1), color="black", linewidth=2)
        for seed, (pts, colour) in enumerate(zip(runs, run_colours(len(runs)), strict=True)):
            pts = np.asarray(pts).reshape(-1, 2)
            ax.scatter(pts[:, 0], pts[:, 1], s=6, alpha=0.6, color=colour, label=f"run {seed}")
        ax.add_patch(plt.Circle(GOAL, GOAL_RADIUS, color="green", alpha=0.4))
        ax.plot(*START, marker="s", color="blue")
        ax.plot(*TRAP, marker="x", color="red", markersize=8)
        ax.set_title(textwrap.fill(name, width=34, break_on_hyphens=False), fontsize=8)
        ax.set(xlim=(-0.3, SIZE + 0.3), ylim=(-0.3, SIZE + 0.3), aspect="equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return fig


def run_colours(count: int) -> list[str]:
    """A colour of its own for each of count runs: tab10's for up to 10 runs, else as many
    spaced evenly along turbo (matplotlib's cycle gave the 11th run the 1st's colour)."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    if count <= 10:
        return [f"C{i}" for i in range(count)]
    return [to_hex(colormaps["turbo"](x)) for x in np.linspace(0.05, 0.95, count)]


def draw(arms: Mapping[str, Sequence[np.ndarray]], path: str | Path, columns: int = 3) -> None:
    """The figure of ``figure`` saved to path."""
    import matplotlib.pyplot as plt

    fig = figure(arms, columns)
    fig.savefig(path)
    plt.close(fig)
