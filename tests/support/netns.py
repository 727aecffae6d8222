"""Lab machines for the tests: Linux network namespaces wired to one bridge.

A lab is a bridge namespace holding ``br0`` on a private subnet ``10.<b>.<n>.0/24`` (the
bridge itself has ``.1``) and one namespace per host, each wired to the bridge by a veth
pair whose bridge side is named ``l-<host>`` and whose host side is ``eth0``, with
address ``.10``, ``.11``, ... in the order the hosts are given.  Nothing of that subnet
exists outside the lab, so its traffic stays inside.  ``lab_of(...)`` builds one and
deletes every namespace afterwards, whatever happened; it skips, saying why, where
namespaces cannot be made (not root, no iproute2, no ``ip netns``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support.processes import ProcessGroup
from tests.support.waiting import wait_for


@dataclass(frozen=True)
class Lab:
    """The namespaces of one test and their addresses."""

    name: str
    """Prefix of every namespace, unique to the test process (e.g. ``nsres-sw-4242``)."""
    subnet: str
    """The first three octets, e.g. ``10.207.42``."""
    host_names: tuple[str, ...]
    """The hosts wired to the bridge, in address order."""

    @property
    def bridge_ns(self) -> str:
        """Namespace of the bridge, where a test's central router runs."""
        return f"{self.name}-r"

    @property
    def bridge_addr(self) -> str:
        """The bridge namespace's address."""
        return f"{self.subnet}.1"

    def ns(self, host: str) -> str:
        """Namespace of one host."""
        return f"{self.name}-{host}"

    def addr(self, host: str) -> str:
        """Address of one host on the bridge."""
        return f"{self.subnet}.{10 + self.host_names.index(host)}"

    @staticmethod
    def link(host: str) -> str:
        """The bridge side of a host's veth pair (its byte counters are the host's link)."""
        return f"l-{host}"

    def all_namespaces(self) -> list[str]:
        """Every namespace this lab makes."""
        return [self.bridge_ns, *(self.ns(h) for h in self.host_names)]


def ip(*args: str) -> None:
    """Run one iproute2 command; fail naming it."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    assert done.returncode == 0, f"ip {' '.join(args)} failed: {done.stderr.strip()}"


def skip_without_namespaces() -> None:
    """Skip, with the reason, where network namespaces cannot be made."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces and veth pairs (CI runs as root)")
    if shutil.which("ip") is None:
        pytest.skip("needs the `ip` command (apt-get install iproute2)")
    done = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"`ip netns` is unavailable here: {done.stderr.strip()}")


def build(lab: Lab) -> None:
    """Namespaces, the bridge, and a veth pair per host."""
    for ns in lab.all_namespaces():
        ip("netns", "add", ns)
        ip("-n", ns, "link", "set", "lo", "up")
    ip("-n", lab.bridge_ns, "link", "add", "br0", "type", "bridge")
    ip("-n", lab.bridge_ns, "addr", "add", f"{lab.bridge_addr}/24", "dev", "br0")
    ip("-n", lab.bridge_ns, "link", "set", "br0", "up")
    for host in lab.host_names:
        port, ns = lab.link(host), lab.ns(host)  # made inside the namespaces: nothing in ours
        ip("link", "add", port, "netns", lab.bridge_ns, "type", "veth",
           "peer", "name", "eth0", "netns", ns)  # fmt: skip
        ip("-n", lab.bridge_ns, "link", "set", port, "master", "br0")
        ip("-n", lab.bridge_ns, "link", "set", port, "up")
        ip("-n", ns, "addr", "add", f"{lab.addr(host)}/24", "dev", "eth0")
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


@contextmanager
def lab_of(kind: str, octet: int, hosts: Sequence[str]) -> Iterator[Lab]:
    """A fresh lab ``nsres-<kind>-<pid>`` on ``10.<octet>.<n>.0/24``, removed afterwards."""
    skip_without_namespaces()
    pid = os.getpid()
    lab = Lab(f"nsres-{kind}-{pid}", f"10.{octet}.{1 + pid % 250}", tuple(hosts))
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


def start_in(procs: ProcessGroup, name: str, ns: str, argv: Sequence[str]) -> None:
    """Start ``argv`` as ``name`` inside namespace ``ns``; return once it lives there."""
    proc = procs.start(name, ["ip", "netns", "exec", ns, *argv])
    wait_for(lambda: in_namespace(proc.pid, ns), 10, f"{name} to enter {ns}")
