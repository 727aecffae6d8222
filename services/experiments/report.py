"""``nsres report RUN…``: the thesis' comparison of a set of runs as Markdown or CSV.

One row per group of repeated runs (same config up to the seed), thesis §5.3.2–5.3.3:
maximum and mean score, the final score, how many runs reached a score (``--threshold X``;
default the median of the runs' maxima) and what share of the group that is, the median and
the fewest generations the runs that got there needed, and KNN against LID: their means, the
correlation of their curves and how much each normalised curve moves per generation (Fig. 8
says: same trend, KNN fluctuates more).
"""

from __future__ import annotations

import argparse
import csv
import sys

from common.analysis.runs import (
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
        "--threshold",
        type=float,
        metavar="X",
        help="score to reach for 'runs reaching X' and 'generations to X'"
        " (default: median of the runs' maxima)",
    )
    # Deprecated name of --threshold: plot's --score was a column, so report's became --threshold.
    parser.add_argument(
        "--score", dest="threshold", type=float, default=argparse.SUPPRESS, help=argparse.SUPPRESS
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


def footer(column: str, threshold: float, given: bool) -> str:
    """The note under the Markdown table: the score, the threshold and how reaching counts."""
    origin = "given" if given else "median of the runs' maxima"
    return (
        f"Score: `{column}`. Threshold {threshold:.4g} ({origin}). A run reaches it in the"
        " generations it ran until its score first reached it (metrics row g counts g + 1);"
        " success rate is runs reaching / runs, and 'median' and 'fewest generations to' are"
        " over the runs that reached it ('–' when none did)."
    )


def run(args: argparse.Namespace) -> int:
    """Print the comparison table of the given runs."""
    try:
        groups = load_groups(args.runs)
    except (FileNotFoundError, ValueError) as err:
        print(f"nsres report: {err}", file=sys.stderr)
        return 2
    given = args.threshold is not None
    threshold = args.threshold if given else default_threshold(groups, args.column)
    summaries = [summarise(g, args.column, threshold) for g in groups]
    if args.format == "csv":
        csv.writer(sys.stdout, lineterminator="\n").writerows(summary_table(summaries, True))
        return 0
    print(markdown(summary_table(summaries)))
    print()
    print(footer(args.column, threshold, given))
    return 0
