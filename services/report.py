"""``nsres report RUN…``: the thesis' comparison of a set of runs as Markdown or CSV.

One row per group of repeated runs (same config up to the seed), thesis §5.3.2–5.3.3:
maximum and mean score, the final score, how many generations the quickest run needed to
reach a score (``--score X``; default the median of the runs' maxima), how many runs got
there, and KNN against LID: their means, the correlation of their curves and how much each
normalised curve moves per generation (Fig. 8 says: same trend, KNN fluctuates more).
"""

from __future__ import annotations

import argparse
import csv
import sys

from common.analysis import (
    SCORE_COLUMNS,
    default_threshold,
    load_groups,
    summarise,
    summary_table,
)


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres report."""
    parser.add_argument("runs", nargs="+", metavar="RUN", help="run folders, or folders of runs")
    parser.add_argument("--format", default="markdown", choices=["markdown", "csv"])
    parser.add_argument(
        "--score",
        type=float,
        help="score to reach for 'generations to X' (default: median of the runs' maxima)",
    )
    parser.add_argument(
        "--column",
        default="eval_return",
        choices=SCORE_COLUMNS,
        help="metrics column that is the score (default: %(default)s)",
    )


def markdown(rows: list[list[str]]) -> str:
    """A Markdown table of a header row and data rows (numbers right-aligned)."""
    head, body = rows[0], rows[1:]
    align = ["---"] + ["---:"] * (len(head) - 1)
    lines = [head, align, *body]
    return "\n".join("| " + " | ".join(cells) + " |" for cells in lines)


def run(args: argparse.Namespace) -> int:
    """Print the comparison table of the given runs."""
    try:
        groups = load_groups(args.runs)
    except (FileNotFoundError, ValueError) as err:
        print(f"nsres report: {err}", file=sys.stderr)
        return 2
    threshold = args.score if args.score is not None else default_threshold(groups, args.column)
    summaries = [summarise(g, args.column, threshold) for g in groups]
    if args.format == "csv":
        csv.writer(sys.stdout, lineterminator="\n").writerows(summary_table(summaries, True))
        return 0
    print(markdown(summary_table(summaries)))
    print()
    origin = "given" if args.score is not None else "median of the runs' maxima"
    print(
        f"Score: `{args.column}`. Threshold {threshold:.4g} ({origin}); 'generations to' counts"
        " the generations the quickest run of a group needed (metrics row g counts g + 1)."
    )
    return 0
