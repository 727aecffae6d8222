"""Several archive replicas serve one run: real processes on a real router.

Two replicas give the same metrics, θ and archive.bin as one archive; a replica started
late, or one serving novelty stopped (kill -9 or SIGTERM) and restarted, fetches what it
missed from its peer and ends with the same archive.bin, byte for byte; every novelty query
is answered by exactly one replica, and the two share them (docs/deploy.md).
"""

from __future__ import annotations

import re
import signal
import subprocess
import threading

import pytest

from common import wire
from common.storage.archive import Archive, replica_dir
from tests.support.cluster import (
    Cluster,
    ResultWatch,
    assert_matches_reference,
    deterministic,
    stall_at,
)
from tests.support.waiting import wait_for

pytestmark = pytest.mark.process

CARTPOLE = {"env.id": "CartPole-v1", "run.generations": 3}

ANSWERS = "answers novelty queries"
"""What a replica logs when it answers its first novelty query."""


def replica(cluster: Cluster, name: str, process: str | None = None) -> subprocess.Popen:
    """Start archive replica name ("" is the unnamed one) as process (default: its name)."""
    run = cluster.config.run
    args = ["--run", run.run_id, "--data-dir", run.out_dir]
    return cluster.service(
        process or f"archive{'-' + name if name else ''}",
        "archive",
        *args,
        *(["--replica", name] if name else []),
    )


def serving(cluster: Cluster, process: str) -> tuple[int, int]:
    """Wait until a replica serves novelty; (BCs it fetched from peers, BCs it holds)."""
    found = cluster.wait_log(process, r"(\d+) BCs fetched from peer replicas; serving novelty "
                             r"with (\d+) BCs", 120)  # fmt: skip
    return int(found.group(1)), int(found.group(2))


def answered(cluster: Cluster, process: str) -> int:
    """Stop a replica (SIGTERM) and return how many novelty queries it answered."""
    cluster.kill(process, signal.SIGTERM)
    found = re.search(r"answered (\d+) novelty queries", cluster.log(process))
    assert found, cluster.log(process)[-3000:]
    return int(found.group(1))


def archive_file(cluster: Cluster, name: str) -> bytes:
    """The bytes of one replica's archive.bin."""
    return (replica_dir(cluster.files.root, name) / "archive.bin").read_bytes()


def records(cluster: Cluster, name: str) -> int:
    """How many BCs one replica's archive.bin holds (read while the replica is stopped)."""
    archive = Archive(replica_dir(cluster.files.root, name))
    archive.close()
    return len(archive)


def expected_size(cluster: Cluster) -> int:
    """BCs a finished run archives: the initial parents, then one per generation."""
    return cluster.config.strategy.meta_population + cluster.config.run.generations


def test_two_replicas_give_the_run_of_one_archive(cluster_factory, reference_runs) -> None:
    one = cluster_factory("one-archive", **CARTPOLE)
    replica(one, "")
    one.worker("one-w0")
    one.master()
    assert one.wait_exit("master") == 0, one.log("master")
    queries = answered(one, "archive")

    two = cluster_factory("two-replicas", **CARTPOLE)
    replica(two, "")
    replica(two, "b")
    two.worker("two-w0")
    two.master()  # replicas serve before their master too (busy until its spec is known)
    serving(two, "archive")
    serving(two, "archive-b")
    assert two.wait_exit("master") == 0, two.log("master")
    spread = {name: answered(two, name) for name in ("archive", "archive-b")}
    print(f"novelty queries answered: one archive {queries}, two replicas {spread}")

    assert deterministic(two.metrics()) == deterministic(one.metrics())
    assert_matches_reference(two, reference_runs)
    assert queries > 0 and sum(spread.values()) == queries  # each answered by one replica
    assert min(spread.values()) >= queries // 4  # shared, not all to one
    reference = archive_file(one, "")
    assert archive_file(two, "") == reference and archive_file(two, "b") == reference
    assert records(two, "b") == expected_size(two)


def test_a_replica_started_late_catches_up(cluster_factory, reference_runs) -> None:
    cluster = cluster_factory("late-replica", **CARTPOLE)
    stalled, stall = stall_at(cluster)  # the only worker goes: the run waits
    watch = ResultWatch(cluster, stall)
    try:
        replica(cluster, "")
        cluster.worker("w0")
        cluster.master()
        wait_for(stalled.is_set, 120, "a generation-1 result")
        held = len(cluster.metrics()) + cluster.config.strategy.meta_population
        replica(cluster, "late")
        fetched, size = serving(cluster, "archive-late")
        assert fetched == size == held  # everything it serves with came from its peer
        cluster.worker("w1")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
    answered(cluster, "archive")
    answered(cluster, "archive-late")
    assert archive_file(cluster, "late") == archive_file(cluster, "")
    assert records(cluster, "") == expected_size(cluster)
    assert_matches_reference(cluster, reference_runs)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "sigterm"])
def test_the_serving_replica_stopped_and_restarted_catches_up(
    cluster_factory, reference_runs, sig: signal.Signals
) -> None:
    cluster = cluster_factory(f"stopped-replica-{sig.name.lower()}", **CARTPOLE)
    stopped: list[str] = []
    stalled = threading.Event()

    def stop(result: wire.Result) -> None:  # a replica that answers novelty queries, then w0
        if result.generation >= 1 and not stopped:
            serving_now = [p for p in ("archive", "archive-b") if ANSWERS in cluster.log(p)]
            assert serving_now, "no replica has answered a novelty query"
            stopped.append(serving_now[0])
            cluster.kill(serving_now[0], sig)
        elif result.generation >= 2 and not stalled.is_set():  # generation 1 done without it
            cluster.kill("w0", signal.SIGKILL)  # the only worker goes: the run waits, live
            stalled.set()

    watch = ResultWatch(cluster, stop)
    try:
        replica(cluster, "")
        replica(cluster, "b")
        cluster.worker("w0")
        cluster.master()
        serving(cluster, "archive")
        serving(cluster, "archive-b")
        wait_for(lambda: stopped, 120, "a generation-1 result")
        gone = stopped[0]
        name = gone.removeprefix("archive").removeprefix("-")
        wait_for(stalled.is_set, 120, f"generation 1 done without {gone}, then a stall")
        replica(cluster, name, process=f"{gone}-again")
        kept = int(cluster.wait_log(f"{gone}-again", r"(\d+) BCs loaded").group(1))
        fetched, size = serving(cluster, f"{gone}-again")
        assert kept >= cluster.config.strategy.meta_population  # it reloaded its own file
        assert fetched >= 1 and kept + fetched == size  # and fetched what it missed
        cluster.worker("w1")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
    other = "archive-b" if gone == "archive" else "archive"
    assert answered(cluster, other) > 0  # it took the novelty queries over
    answered(cluster, f"{gone}-again")
    assert archive_file(cluster, "b") == archive_file(cluster, "")
    assert records(cluster, "") == expected_size(cluster)
    assert_matches_reference(cluster, reference_runs)
