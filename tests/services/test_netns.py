"""A run across separate network stacks: Linux network namespaces as lab machines.

The test makes four namespaces (``ip netns``, see ``tests/support/netns.py``): the
router's, which holds the bridge on the private subnet 10.203.<n>.0/24, one for the master
and the archive, and one per worker, each wired to the bridge by a veth pair.  Nothing of
that subnet exists outside these namespaces, so the traffic stays inside them.  Each
service runs with ``ip netns exec NS nsres ... --mode client --connect tcp/<router>:7447``,
exactly the lab-machine start-up lines.  The namespaces are deleted at teardown, whatever
happened.  It needs root and iproute2 (CI runs as root) and skips, naming which is
missing, without them.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.budgets import CARTPOLE
from tests.support.netns import Lab, lab_of, start_in
from tests.support.processes import ProcessGroup, nsres
from tests.support.tiers import needs_root

RUN = "netnsrun"
ROUTER_PORT = 7447


HOSTS = ("lab", "w1", "w2")
"""The master and archive's host, then one host per worker."""


@pytest.fixture
@needs_root
def lab() -> Iterator[Lab]:
    """Four fresh namespaces on a private /24, removed at teardown even on failure."""
    with lab_of("ns", 203, HOSTS) as made:
        yield made


def test_a_run_completes_across_network_namespaces(lab: Lab, tmp_path: Path) -> None:
    procs = ProcessGroup(tmp_path / "logs")
    runs = tmp_path / "runs"
    endpoint = f"tcp/{lab.bridge_addr}:{ROUTER_PORT}"
    client = ["--mode", "client", "--connect", endpoint]
    lab_ns, w1_ns, w2_ns = (lab.ns(host) for host in HOSTS)

    def start(name: str, ns: str, *argv: str) -> None:
        start_in(procs, name, ns, nsres(*argv))

    try:
        start("router", lab.bridge_ns, "router", "--listen", endpoint)
        procs.wait_log("router", "router listening", 30)
        start("archive", lab_ns, "archive", *client, "--run", RUN, "--data-dir", str(runs))
        for name, ns in (("w1", w1_ns), ("w2", w2_ns)):
            start(name, ns, "worker", *client, "--run", RUN, "--worker-id", f"netns-{name}")
        for name in ("w1", "w2"):  # both wait for the run, or the master may end it first
            procs.wait_log(name, f"no run {RUN} on the bus yet", 120)
        start("master", lab_ns, "master", *client, "--run-id", RUN, "--out-dir", str(runs),
              "--no-progress", *CARTPOLE)  # fmt: skip
        assert procs.wait_exit("master", 60) == 0, procs.tails()
        for name in ("archive", "w1", "w2", "master"):
            assert "connected to router" in procs.log(name), procs.tails()
        for name in ("w1", "w2"):
            procs.wait_log(name, f"joining run {RUN}", 10)
    finally:
        procs.stop_all()

    rows = list(csv.DictReader((runs / RUN / "metrics.csv").open()))
    assert [int(r["generation"]) for r in rows] == [0, 1]
    assert (runs / RUN / "checkpoints" / "latest.pt").stat().st_size > 0
    assert (runs / RUN / "archive" / "archive.bin").stat().st_size > 0
