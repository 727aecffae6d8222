"""Faults of archive.bin against the real archive service on a real router.

A damaged record in the middle stops the service at start with one line naming the file and
the byte offset, leaving the file as it was, and it serves the file ``nsres archive-repair``
repaired (the repair itself: test_repair.py); a failed fsync or write inside the running
service (injected into that process) is answered with an error, never an ack, and a
restarted service holds every BC it acknowledged.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from common import wire
from common.bus import MasterBus
from common.storage.archive import Archive
from tests.support.archives import filled, flip, ram_bcs, same
from tests.support.cluster import Cluster
from tests.support.messages import archive_add
from tests.support.waiting import wait_for

FAULTY_ARCHIVE = """
import errno, os, sys
kind, at = os.environ["NSRES_TEST_FAIL"], int(os.environ["NSRES_TEST_FAIL_AT"])
real, calls = getattr(os, kind), []

def on_archive(fd):
    try:
        return os.readlink(f"/proc/self/fd/{fd}").endswith("/archive.bin")
    except OSError:
        return False

def fsync(fd):
    if on_archive(fd):
        calls.append(fd)
        if len(calls) == at:
            raise OSError(errno.EIO, "Input/output error (injected)")
    return real(fd)

def write(fd, data):
    if on_archive(fd):
        calls.append(fd)
        if len(calls) == at:
            real(fd, bytes(data[: len(data) // 2]))
            raise OSError(errno.ENOSPC, "No space left on device (injected)")
    return real(fd, data)

setattr(os, kind, fsync if kind == "fsync" else write)
from services.cli import console
console()
"""
"""``nsres archive ...`` whose kind-th (write or fsync) call on archive.bin fails, once."""


def start_faulty_archive(cluster: Cluster, name: str, kind: str, at: int) -> None:
    """The archive service of the cluster's run, with one injected failure of os.<kind>."""
    run = cluster.config.run
    argv = [
        sys.executable,
        "-c",
        FAULTY_ARCHIVE,
        "archive",
        "--run",
        run.run_id,
        "--data-dir",
        run.out_dir,
        "--mode",
        "client",
        "--connect",
        cluster.endpoint,
    ]
    env = dict(os.environ, NSRES_TEST_FAIL=kind, NSRES_TEST_FAIL_AT=str(at))
    cluster.start(name, argv, env=env)


class Master:
    """The test's own client of the archive, as the master would be."""

    def __init__(self, cluster: Cluster) -> None:
        self.session = cluster.session()
        self.bus = MasterBus(self.session, cluster.config.run.run_id)

    def add(self, bcs: list[np.ndarray], index: int) -> wire.ArchiveAck | wire.Error:
        """Send the add of bcs[index] (stating the chain of those before it), waiting for the
        archive to come up and answer."""
        add = archive_add(self.bus.run, bcs, index, generation=index)
        return wait_for(lambda: self.bus.add_to_archive(add, 5.0), 120, f"an answer to add {index}")

    def size(self) -> int:
        info = wait_for(lambda: self.bus.archive_info(5.0), 60, "archive info")
        assert isinstance(info, wire.ArchiveInfo), info
        return info.size

    def close(self) -> None:
        self.bus.close()
        self.session.close()


@pytest.fixture
def master_of():
    """Make test-side archive clients, closed after the test."""
    made: list[Master] = []

    def make(cluster: Cluster) -> Master:
        made.append(Master(cluster))
        return made[-1]

    yield make
    for master in made:
        master.close()


def test_the_service_refuses_a_damaged_archive_then_serves_the_repaired_one(
    cluster_factory, master_of
) -> None:
    cluster = cluster_factory("damaged")
    where = cluster.files.archive_dir
    bcs, starts = filled(where, 10)
    damaged = flip(where, starts[3] + 30)
    cluster.archive()
    assert cluster.wait_exit("archive", 120) == 1
    log = cluster.log("archive")
    line = re.search(r".*is damaged at byte offset (\d+) .*", log)
    assert line and int(line.group(1)) == starts[3], log
    assert str(where / "archive.bin") in line.group(0) and "Traceback" not in log
    assert (where / "archive.bin").read_bytes() == damaged  # kept as it was

    repaired = subprocess.run(
        [sys.executable, "-m", "services.cli", "archive-repair", str(cluster.files.root)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert repaired.returncode == 0, repaired.stdout + repaired.stderr
    assert "3 good records (indices 0-2) are kept" in repaired.stdout
    aside = next(where.glob("archive.bin.damaged-*"))
    assert aside.read_bytes() == damaged

    cluster.archive(name="archive-again")
    cluster.wait_log("archive-again", r"3 BCs loaded", 120)
    master = master_of(cluster)
    assert master.size() == 3
    assert isinstance(master.add(bcs, 3), wire.ArchiveAck)
    cluster.kill("archive-again", signal.SIGTERM)
    reopened = Archive(where)
    assert same(reopened.bcs, bcs[:4])
    reopened.close()


@pytest.mark.parametrize("kind", ["fsync", "write"])
def test_a_failed_fsync_or_write_in_the_service_loses_no_acknowledged_bc(
    cluster_factory, master_of, kind: str
) -> None:
    cluster = cluster_factory(f"fail-{kind}")
    bcs, acked = ram_bcs(8), {}
    start_faulty_archive(cluster, "archive", kind, at=5)  # the add of index 4 fails
    master = master_of(cluster)
    for i in range(4):
        assert isinstance(master.add(bcs, i), wire.ArchiveAck)
        acked[i] = bcs[i]
    add = archive_add(master.bus.run, bcs, 4, generation=4)
    assert master.bus.add_to_archive(add, 5.0) is None  # never acknowledged, never refused
    # The service stops with exit code 1, so that a supervisor (nsres run, compose) restarts
    # it; the master only sees no answer, and keeps asking.
    assert cluster.procs["archive"].wait(60) == 1
    cluster.wait_log("archive", r"not acknowledged", 10)
    reopened = Archive(cluster.files.archive_dir)  # cut back to the acknowledged records
    assert same(reopened.bcs, bcs[:4])
    reopened.close()

    cluster.archive(name="archive-again")
    cluster.wait_log("archive-again", r"4 BCs loaded", 120)
    for i in range(4, 8):
        ack = master.add(bcs, i)
        assert isinstance(ack, wire.ArchiveAck) and not ack.duplicate, ack
        acked[i] = bcs[i]
    assert isinstance(master.add(bcs, 2), wire.ArchiveAck)  # an old one: a duplicate ack
    cluster.kill("archive-again", signal.SIGTERM)
    reopened = Archive(cluster.files.archive_dir)
    assert same(reopened.bcs, [acked[i] for i in range(8)])
    reopened.close()
