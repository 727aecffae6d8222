"""``nsres report RUN…``: the thesis' comparison of a set of runs as Markdown or CSV.

One row per group of repeated runs (same config up to the seed), thesis §5.3.2–5.3.3:
maximum and mean score, the final score, how many runs reached a score (``--threshold X``;
by default each env's own: its solved return, gymnasium's ``reward_threshold``, where its
runs play it at its full episode length, else the median of its runs' maxima; never one
pooled over games) and what share of the group that is, the median and
the fewest generations the runs that got there needed, and KNN against LID: their means, the
correlation of their curves and how much each normalised curve moves per generation (Fig. 8
says: same trend, KNN fluctuates more).

With SciPy (``pip install 'nsres[stats]'``) each success rate has its exact 95 % interval, and
``--against ARM`` adds Fisher's exact p of every group's successes against that group's. The
mean score carries its standard deviation over runs and a 95 % bootstrap interval.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys

from common.analysis import stats
from common.analysis.runs import (
    SCORE_COLUMNS,
    Group,
    compare,
    env_thresholds,
    load_groups,
    summarise,
    summary_table,
    threshold_text,
)
from services.args import error_line

NEEDED = ("knn_mean", "lid_mean")
"""Columns every row of the table reads, besides the score column."""


NEGATIVE_NUMBER = re.compile(r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")
"""What argparse takes for a negative number rather than an option: before Python 3.14 its
own pattern knew no exponent, so ``--threshold -1e3`` was "expected one argument"."""


def finite_number(text: str) -> float:
    """An argparse type: a finite number (a NaN or infinite threshold is reached by none)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres report."""
    parser._negative_number_matcher = NEGATIVE_NUMBER  # maze returns can be negative
    parser.add_argument("runs", nargs="+", metavar="RUN", help="run folders, or folders of runs")
    parser.add_argument("--format", default="markdown", choices=["markdown", "csv"])
    parser.add_argument(
        "--threshold",
        type=finite_number,
        metavar="X",
        help="score to reach for 'runs reaching X' and 'generations to X'"
        " (default: each env's own: its reward_threshold, as CartPole's 475 or the maze's"
        " 7.25, if it has one; else the median of its runs' maxima)",
    )
    # Deprecated name of --threshold: plot's --score was a column, so report's became --threshold.
    parser.add_argument(
        "--score",
        dest="threshold",
        type=finite_number,
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )
    parser.add_argument(
        "--column",
        default="eval_return",
        choices=SCORE_COLUMNS,
        help="metrics column that is the score (default: %(default)s)",
    )
    parser.add_argument(
        "--against",
        metavar="ARM",
        help="add Fisher's exact p of each group's runs reaching the threshold against this"
        " group's: a group label or its method, e.g. ES or 'NSR-ES (KNN)' (needs SciPy)",
    )


def markdown(rows: list[list[str]]) -> str:
    """A Markdown table of a header row and data rows (numbers right-aligned)."""
    head, body = rows[0], rows[1:]
    align = ["---"] + ["---:"] * (len(head) - 1)
    lines = [head, align, *body]
    return "\n".join("| " + " | ".join(cells) + " |" for cells in lines)


Thresholds = dict[str, tuple[float, str]]
"""The threshold of each env (by id), with where it comes from."""


def threshold_note(chosen: Thresholds) -> str:
    """'Threshold X (where it comes from)' for one env or a given X; else each env's own."""
    threshold, origin = next(iter(chosen.values()))
    if len(chosen) == 1 or origin == "given":  # a given X is every env's
        return f"Threshold {threshold_text(threshold)} ({origin})"
    each = ", ".join(f"{env} {threshold_text(x)} ({origin})" for env, (x, origin) in chosen.items())
    return f"Thresholds, each env's own: {each}"


def footer(column: str, chosen: Thresholds) -> str:
    """The note under the Markdown table: the score, the threshold (and where it comes
    from) and how reaching counts."""
    return (
        f"Score: `{column}`. {threshold_note(chosen)}. A run reaches it in the"
        " generations it ran until its score first reached it (metrics row g counts g + 1);"
        " success rate is runs reaching / runs, with its exact (Clopper–Pearson) 95 % interval,"
        " and 'median' and 'fewest generations to' are over the runs that reached it ('–' when"
        " none did). The mean score's sd is over runs (each run's mean over its generations),"
        " and its 95 % interval a percentile bootstrap of those means (10,000 resamples)."
        " Fisher p is two-sided."
    )


def thresholds(groups: list[Group], column: str, given: float | None) -> Thresholds:
    """The threshold of each env of the groups: the given one for all, else each env's own
    (``env_thresholds``)."""
    if given is None:
        return env_thresholds(groups, column)
    return {g.env_id: (given, "given") for g in groups}


def one_for_many(chosen: Thresholds) -> str | None:
    """A warning when one given threshold judges the runs of several games, or None."""
    if len(chosen) < 2 or any(origin != "given" for _, origin in chosen.values()):
        return None
    return (
        f"--threshold applies one score to runs of different games ({', '.join(chosen)});"
        " without it, each game has its own"
    )


def run(args: argparse.Namespace) -> int:
    """Print the comparison table of the given runs."""
    try:
        groups = load_groups(args.runs, (args.column, *NEEDED))
        chosen = thresholds(groups, args.column, args.threshold)
    except (OSError, ValueError) as err:  # a damaged or unreadable run folder
        print(f"nsres report: {error_line(err)}", file=sys.stderr)
        return 2
    warnings = [w for group in groups for w in group.warnings()] + [one_for_many(chosen)]
    for warning in filter(None, warnings):
        print(f"nsres report: warning: {warning}", file=sys.stderr)
    if args.against and not stats.available():
        print("nsres report: --against needs SciPy: pip install 'nsres[stats]'", file=sys.stderr)
        return 2
    summaries = [summarise(g, args.column, chosen[g.env_id][0]) for g in groups]
    if args.against:
        try:
            summaries = compare(summaries, args.against)
        except ValueError as err:
            print(f"nsres report: {err}", file=sys.stderr)
            return 2
    if args.format == "csv":
        csv.writer(sys.stdout, lineterminator="\n").writerows(summary_table(summaries, True))
        return 0
    print(markdown(summary_table(summaries)))
    print()
    print(footer(args.column, chosen))
    return 0
