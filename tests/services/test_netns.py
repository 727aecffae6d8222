"""A run across separate network stacks: Linux network namespaces as lab machines.

The test makes four namespaces (``ip netns``): the router's, one for the master and the
archive, and one per worker.  The router's namespace holds a bridge with the private subnet
10.203.<n>.0/24; every other namespace is wired to it by a veth pair and gets its own
address there.  Nothing of that subnet exists outside these namespaces, so the traffic
stays inside them.  Each service runs with ``ip netns exec NS nsres ... --mode client
--connect tcp/<router>:7447``, exactly the lab-machine start-up lines.  The namespaces are
deleted at teardown, whatever happened.  It needs root and iproute2 (CI runs as root) and
skips, naming which is missing, without them.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from _sec_helpers import CARTPOLE, Procs, nsres, wait_for

RUN = "netnsrun"
ROUTER_PORT = 7447


@dataclass(frozen=True)
class Lab:
    """The namespaces of one test and their addresses."""

    tag: str
    subnet: str  # e.g. "10.203.42"

    @property
    def router_ns(self) -> str:
        """Namespace of the router (and of the bridge)."""
        return f"nsres-{self.tag}-router"

    @property
    def hosts(self) -> dict[str, str]:
        """The other namespaces (master+archive, two workers) and their addresses."""
        return {
            f"nsres-{self.tag}-lab": f"{self.subnet}.10",
            f"nsres-{self.tag}-w1": f"{self.subnet}.11",
            f"nsres-{self.tag}-w2": f"{self.subnet}.12",
        }

    @property
    def router_addr(self) -> str:
        """The router's address on the bridge."""
        return f"{self.subnet}.1"

    def all_namespaces(self) -> list[str]:
        """Every namespace this lab makes."""
        return [self.router_ns, *self.hosts]


def ip(*args: str) -> None:
    """Run one iproute2 command; fail naming it."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    assert done.returncode == 0, f"ip {' '.join(args)} failed: {done.stderr.strip()}"


def require_root_and_ip() -> None:
    """Skip, saying why, when namespaces cannot be made here."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces (CI runs as root)")
    if shutil.which("ip") is None:
        pytest.skip("needs the `ip` command (apt-get install iproute2)")


def build(lab: Lab) -> None:
    """Namespaces, the bridge in the router's one, and a veth pair per other namespace."""
    for ns in lab.all_namespaces():
        ip("netns", "add", ns)
        ip("-n", ns, "link", "set", "lo", "up")
    ip("-n", lab.router_ns, "link", "add", "br0", "type", "bridge")
    ip("-n", lab.router_ns, "addr", "add", f"{lab.router_addr}/24", "dev", "br0")
    ip("-n", lab.router_ns, "link", "set", "br0", "up")
    for i, (ns, addr) in enumerate(lab.hosts.items()):
        port = f"veth{i}"  # created directly inside the namespaces: nothing in ours
        ip("link", "add", port, "netns", lab.router_ns, "type", "veth",
           "peer", "name", "eth0", "netns", ns)  # fmt: skip
        ip("-n", lab.router_ns, "link", "set", port, "master", "br0")
        ip("-n", lab.router_ns, "link", "set", port, "up")
        ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
        ip("-n", ns, "link", "set", "eth0", "up")


def tear_down(lab: Lab) -> list[str]:
    """Delete every namespace of the lab (their veths and bridge go with them)."""
    problems = []
    for ns in lab.all_namespaces():
        if Path(f"/run/netns/{ns}").exists():
            done = subprocess.run(["ip", "netns", "del", ns], capture_output=True, text=True)
            if done.returncode != 0:
                problems.append(f"ip netns del {ns}: {done.stderr.strip()}")
    return problems


@pytest.fixture
def lab() -> Iterator[Lab]:
    """Four fresh namespaces on a private /24, removed at teardown even on failure."""
    require_root_and_ip()
    pid = os.getpid()
    lab = Lab(tag=f"{pid}", subnet=f"10.203.{1 + pid % 250}")
    ours = subprocess.run(["ip", "-4", "addr"], capture_output=True, text=True).stdout
    assert f" {lab.subnet}." not in ours, f"{lab.subnet}.0/24 already exists on this host"
    try:
        build(lab)
        yield lab
    finally:
        problems = tear_down(lab)
        assert not problems, problems
        assert not any(Path(f"/run/netns/{ns}").exists() for ns in lab.all_namespaces())


def in_namespace(pid: int, ns: str) -> bool:
    """True once process ``pid`` lives in network namespace ``ns``."""
    try:
        return os.stat(f"/proc/{pid}/ns/net").st_ino == os.stat(f"/run/netns/{ns}").st_ino
    except FileNotFoundError:
        return False


def test_a_run_completes_across_network_namespaces(lab: Lab, tmp_path: Path) -> None:
    procs = Procs(tmp_path / "logs")
    runs = tmp_path / "runs"
    endpoint = f"tcp/{lab.router_addr}:{ROUTER_PORT}"
    client = ["--mode", "client", "--connect", endpoint]
    lab_ns, w1_ns, w2_ns = lab.hosts

    def start(name: str, ns: str, *argv: str) -> None:
        proc = procs.start(name, ["ip", "netns", "exec", ns, *nsres(*argv)])
        wait_for(lambda: in_namespace(proc.pid, ns), 10, f"{name} to enter {ns}")

    try:
        start("router", lab.router_ns, "router", "--listen", endpoint)
        procs.wait_log("router", "router listening", 30)
        start("archive", lab_ns, "archive", *client, "--run", RUN, "--data-dir", str(runs))
        for name, ns in (("w1", w1_ns), ("w2", w2_ns)):
            start(name, ns, "worker", *client, "--run", RUN, "--worker-id", f"netns-{name}")
        start("master", lab_ns, "master", *client, "--run-id", RUN, "--out-dir", str(runs),
              "--no-progress", *CARTPOLE)  # fmt: skip
        assert procs.wait_exit("master", 60) == 0, procs.tails()
        for name in ("archive", "w1", "w2", "master"):
            assert "connected to router" in procs.text(name), procs.tails()
        for name in ("w1", "w2"):
            procs.wait_log(name, f"joining run {RUN}", 10)
    finally:
        procs.stop_all()

    rows = list(csv.DictReader((runs / RUN / "metrics.csv").open()))
    assert [int(r["generation"]) for r in rows] == [0, 1]
    assert (runs / RUN / "checkpoints" / "latest.pt").stat().st_size > 0
    assert (runs / RUN / "archive" / "archive.bin").stat().st_size > 0
