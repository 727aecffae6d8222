"""``nsres health --role ROLE``: a container healthcheck that asks the bus, not the process table.

It opens a short-lived *client* session to the router (``--connect`` / ``NSRES_CONNECT``; for
``--role router`` the router's own port on loopback) with a bounded connect timeout, then:

- router: healthy if the session reaches a router, i.e. the router accepts zenoh sessions.
- worker: healthy if this container's worker holds a liveliness token
  ``nsres/<run>/alive/worker/<id>`` (the id is ``--worker-id`` or starts with this host name,
  the default ``host-pid-xxxx``); a token only exists while that process's own session is
  connected.  With no token, healthy only while no master is alive for the run(s) it could
  join: an idle worker waiting for a run is fine, one that fails to join a live run is not.
- archive: healthy if an archive token exists for ``--run`` (or every run with a live
  master); with no master and no ``--run`` it is waiting, which is healthy.
- master: healthy if a master token exists for ``--run-id`` (or for any run).

Exit status 0 (healthy) or 1 (unhealthy), with one line saying why, as Docker expects.

Healthchecks run every few seconds in every container, so compose calls
``python -m services.inspection.health --role ROLE``: the same check without building the
whole ``nsres`` parser, which imports every plugin module (some import torch; seconds of CPU).
"""

from __future__ import annotations

import argparse
import logging
import socket
import sys
from collections.abc import Iterable

import zenoh

from common import wire
from common.bus import (
    ConnectError,
    ObserverBus,
    ZenohArgsError,
    open_bounded,
    set_listen,
    zenoh_config_from_args,
)

ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where ``--role router`` looks for the router when no --connect is given."""

_QUIET = logging.getLogger("nsres.health.session")
_QUIET.setLevel(logging.ERROR)  # the one line a healthcheck prints is its verdict


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the health options."""
    from services.args import duration  # here: importing this module stays light

    parser.add_argument(
        "--role", required=True, choices=["router", *wire.ROLES], help="what this container runs"
    )
    parser.add_argument("--run", help="run id the archive/worker serves (env NSRES_RUN)")
    parser.add_argument("--run-id", help="run id of the master (env NSRES_RUN_ID)")
    parser.add_argument("--worker-id", help="id of this worker (default: host name prefix)")
    parser.add_argument(
        "--timeout",
        type=duration,
        default=5.0,
        help="seconds to reach the router and to ask (default 5)",
    )


def _config(args: argparse.Namespace) -> zenoh.Config:
    """A client session that never listens (open_bounded bounds its wait for the router)."""
    args.mode = "client"
    args.listen = None
    if args.role == "router" and not args.connect:
        args.connect = [ROUTER_ENDPOINT]
    conf = zenoh_config_from_args(args)
    set_listen(conf, [])
    return conf


def _tokens(observer: ObserverBus, role: str, run: str | None, timeout: float) -> set[tuple]:
    """(run, id) of every liveliness token of ``role`` (on ``run`` only, if given)."""
    return {(a.run, a.ident) for a in observer.alive(run, timeout) if a.role == role}


def _runs(tokens: Iterable[tuple]) -> set[str]:
    return {run for run, _ in tokens}


def _check_worker(bus: ObserverBus, args: argparse.Namespace, t: float) -> tuple[bool, str]:
    prefix = f"{socket.gethostname()}-"
    mine = sorted(
        (run, ident)
        for run, ident in _tokens(bus, "worker", args.run, t)
        if ident == args.worker_id or (not args.worker_id and ident.startswith(prefix))
    )
    if mine:
        return True, f"worker {mine[0][1]} is alive on run {mine[0][0]}"
    masters = _runs(_tokens(bus, "master", args.run, t))
    if not masters:
        return True, f"idle: router reachable, no master on run {args.run or '(any)'} yet"
    return False, f"no worker of this host has joined run {', '.join(sorted(masters))}"


def _check_archive(bus: ObserverBus, args: argparse.Namespace, t: float) -> tuple[bool, str]:
    archives = _runs(_tokens(bus, "archive", args.run, t))
    wanted = {args.run} if args.run else _runs(_tokens(bus, "master", None, t))
    missing = sorted(wanted - archives)
    if missing:
        return False, f"no archive alive for run {', '.join(missing)}"
    if not wanted:
        return True, "idle: router reachable, no master to learn the run from yet"
    return True, f"archive alive for run {', '.join(sorted(wanted))}"


def _check_master(bus: ObserverBus, args: argparse.Namespace, t: float) -> tuple[bool, str]:
    masters = _runs(_tokens(bus, "master", args.run_id, t))
    if not masters:
        return False, f"no master alive on run {args.run_id or '(any)'}"
    return True, f"master alive on run {', '.join(sorted(masters))}"


def _run_ids(args: argparse.Namespace) -> str | None:
    """Normalise --run and --run-id, where empty means any run (compose passes
    ``NSRES_RUN=`` when no id is set); what is wrong with a bad one, else None."""
    for name in ("run", "run_id"):
        value = getattr(args, name) or None
        setattr(args, name, value)
        if value is not None:
            try:
                wire.check_run(value, f"--{name.replace('_', '-')}")
            except wire.WireError as err:
                return str(err)
    return None


def check(args: argparse.Namespace) -> tuple[bool, str]:
    """(healthy, reason) for ``args.role``."""
    if (problem := _run_ids(args)) is not None:
        return False, problem
    timeout = float(args.timeout)
    try:
        session = open_bounded(_config(args), "health", timeout, _QUIET)
    except ZenohArgsError as err:
        return False, str(err)
    except ConnectError as err:
        return False, f"router unreachable: {err}"
    with session, ObserverBus(session) as bus:
        routers = bus.routers()
        if not routers:
            return False, "session opened but no router connected"
        if args.role == "router":
            return True, f"router {routers[0]} accepts sessions"
        checks = {"worker": _check_worker, "archive": _check_archive, "master": _check_master}
        return checks[args.role](bus, args, timeout)


def run(args: argparse.Namespace) -> int:
    """Print one line and return 0 if healthy, 1 if not."""
    healthy, reason = check(args)
    print(f"{'healthy' if healthy else 'unhealthy'}: {args.role}: {reason}")
    sys.stdout.flush()
    return 0 if healthy else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m services.inspection.health``: this command's options (and NSRES_* vars) only."""
    from services.args import check_env_values, common_options, env_defaults

    parser = argparse.ArgumentParser(
        prog="python -m services.inspection.health", description=__doc__
    )
    common_options(parser)
    configure(parser)
    env_defaults(parser)
    args = parser.parse_args(argv)
    check_env_values(args, "nsres health")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
