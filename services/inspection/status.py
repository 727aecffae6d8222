"""``nsres status [--run ID]``: one look at a run in progress.

It asks the bus, within ``--timeout`` seconds: the master's Spec (which run, which
experiment), the liveliness tokens ``nsres/<run>/alive/<role>/*`` (who is alive), the
archive's info (its size) and the next Status the master publishes (generation, phase,
episodes done out of total, last returns).  Without ``--run`` it picks the newest run whose
master answers, or else a run that still has live processes.  It exits 1 with one clear
line on stderr when nothing answers: no router, or no run on the bus.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

from common import bus, wire
from services.args import duration

DEFAULT_TIMEOUT: Final = 3.0
"""Seconds to wait for each answer (the master publishes Status twice a second)."""


class NothingAnswered(RuntimeError):
    """No run could be found on the bus."""


@dataclass
class Snapshot:
    """What the bus said about one run."""

    run: str
    experiment: dict[str, Any] = field(default_factory=dict)
    """env, algorithm, population, generations from the Spec (empty if no master answered)."""
    alive: dict[str, list[str]] = field(default_factory=dict)
    """Live ids by role (master, archive, worker)."""
    archive_size: int | None = None
    """BCs in the archive, or None if the archive did not answer."""
    status: dict[str, Any] | None = None
    """The master's last Status as a plain dict, or None if none came in time."""
    unreadable: str | None = None
    """Why the master's spec could not be read here (another nsres version), or None."""


# ---------------------------------------------------------------------------- asking the bus


def newest_run(observer: bus.ObserverBus, timeout: float) -> tuple[str, wire.Spec | None]:
    """The newest run whose master answers, else one with live tokens or a master whose
    spec this build cannot read; raise if none."""
    offers = bus.find_runs(observer.session, timeout)
    if offers.specs:
        spec = max(offers.specs, key=lambda s: s.created)
        return spec.run, spec
    runs = sorted({alive.run for alive in observer.alive(None, timeout)} | set(offers.unreadable))
    if not runs:
        raise NothingAnswered(
            f"no nsres run on the bus: no master answered on {wire.all_specs_key()} and no "
            f"liveliness token under {wire.alive_keys()} within {timeout:g} s"
        )
    return runs[-1], None


def experiment_summary(spec: wire.Spec) -> dict[str, Any]:
    """The few config fields a person wants to see."""
    config: Mapping[str, Any] = spec.config

    def get(section: str, name: str) -> Any:
        return (config.get(section) or {}).get(name)

    return {
        "env": get("env", "id"),
        "algorithm": get("strategy", "algorithm"),
        "novelty": get("novelty", "kind"),
        "population": get("strategy", "population"),
        "generations": get("run", "generations"),
        "num_params": spec.num_params,
    }


def status_dict(status: wire.Status) -> dict[str, Any]:
    """A Status as plain JSON-able values."""
    return {
        "generation": status.generation,
        "phase": str(status.phase),
        "done": status.done,
        "total": status.total,
        "workers": status.workers,
        "eligible": status.eligible,
        "last_returns": list(status.last_returns),
        "best_return": status.best_return,
    }


def snapshot(observer: bus.ObserverBus, run: str | None, timeout: float) -> Snapshot:
    """Ask everything at once; every part waits at most ``timeout`` seconds."""
    spec = None
    if run is None:
        run, spec = newest_run(observer, timeout)
    observer.follow_status(run)  # first, so the wait for Status overlaps the queries
    start = time.monotonic()
    unreadable = None
    if spec is None:
        offers = bus.find_runs(observer.session, timeout, run)
        spec = offers.specs[0] if offers.specs else None
        unreadable = offers.unreadable.get(run)  # None beside a readable spec (find_runs)
    snap = Snapshot(run, experiment_summary(spec) if spec else {}, unreadable=unreadable)
    for alive in observer.alive(run, timeout):
        snap.alive.setdefault(alive.role, []).append(alive.ident)
    info = observer.archive_info(run, timeout)
    snap.archive_size = None if info is None else info.size
    if snap.alive.get("master") or spec is not None:
        status = observer.next_status(start + timeout - time.monotonic())
        snap.status = None if status is None else status_dict(status)
    heard = snap.experiment or snap.alive or snap.archive_size is not None or snap.status
    if not heard and unreadable is None:
        raise NothingAnswered(f"nothing on the bus answered for run {run} within {timeout:g} s")
    return snap


# ---------------------------------------------------------------------------- printing


def _returns(values: list[float], best: float) -> str:
    if not values:
        return "none yet"
    shown = " ".join(f"{v:.4g}" for v in values[-8:])
    more = f" (last 8 of {len(values)})" if len(values) > 8 else ""
    mean = sum(values) / len(values)
    return f"{shown}{more}; mean {mean:.4g}, best episode so far {best:.4g}"


def render(snap: Snapshot) -> str:
    """The human-readable report."""
    exp, status = snap.experiment, snap.status
    what = ", ".join(
        f"{v} {k}" if k in ("population", "generations") else str(v)
        for k, v in exp.items()
        if v is not None and k != "num_params"
    )
    master = "no master answered" if snap.unreadable is None else "its master's spec is unreadable"
    lines = [f"run          {snap.run}  ({what or master})"]
    if snap.unreadable is not None:
        lines.append(f"             {snap.unreadable}")
    if status is None:
        why = "no Status from the master" if snap.unreadable is None else "unreadable too"
        lines.append(f"generation   ? ({why})")
    else:
        total = exp.get("generations")
        of = f" of {total}" if total else ""
        lines.append(f"generation   {status['generation']}{of}, phase {status['phase']}")
        if status["phase"] != "done":
            lines.append(f"episodes     {status['done']} / {status['total']} done")
    workers = sorted(snap.alive.get("worker", []))
    names = f": {', '.join(workers[:8])}{', ...' if len(workers) > 8 else ''}" if workers else ""
    lines.append(f"workers      {len(workers)} alive{names}")
    banned = status["workers"] - status["eligible"] if status is not None else 0
    if banned > 0:
        eligible = status["eligible"] if status is not None else 0
        note = (
            "NO ELIGIBLE WORKER: the run cannot go on" if not eligible else f"{eligible} eligible"
        )
        lines.append(f"             {banned} banned for lying; {note}")
    for role in ("master", "archive"):
        ids = snap.alive.get(role, [])
        lines.append(f"{role:<12} {'alive (' + ', '.join(ids) + ')' if ids else 'not alive'}")
    size = "no answer" if snap.archive_size is None else f"{snap.archive_size} BCs"
    lines.append(f"archive size {size}")
    if status is not None:
        lines.append(f"last returns {_returns(status['last_returns'], status['best_return'])}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- command line


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the status options (the zenoh options come from the CLI)."""
    parser.add_argument("--run", help="run id (default: the newest run on the bus)")
    parser.add_argument(
        "--timeout",
        type=duration,
        default=DEFAULT_TIMEOUT,
        help="seconds to wait for the router and for each answer (default: %(default)s)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``nsres status``."""
    timeout = float(args.timeout)
    if args.log_level == "info":  # the report is the output: session chatter only on request
        logging.getLogger("nsres.bus").setLevel(logging.WARNING)
    conf = bus.zenoh_config_from_args(args)
    hint = "" if bus.connect_endpoints(conf) else " (give --connect tcp/ROUTER:7447)"
    try:
        with (
            bus.open_bounded(conf, "status", timeout) as session,
            bus.ObserverBus(session) as observer,
        ):
            snap = snapshot(observer, wire.check_run(args.run) if args.run else None, timeout)
    except bus.ConnectError as exc:
        print(f"nsres status: {exc}", file=sys.stderr)
        return 1
    except NothingAnswered as exc:
        print(f"nsres status: {exc}{hint}", file=sys.stderr)
        return 1
    except wire.WireError as exc:
        print(f"nsres status: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(dataclasses.asdict(snap)) if args.json else render(snap), flush=True)
    return 0
