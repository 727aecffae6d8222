"""Archive replicas that cannot be trusted, against real processes on a real router: the
hash chain the master states (``common.protocols.chain``) decides what a replica keeps.

- a replica that forges catch-up records (endless ones) cannot trap a replica started after
  it, nor get one record into it;
- a stale replica folder, from an earlier run of another config with the same run id, is
  refused in one line naming it (exit code 1) instead of copying its records into a fresh
  replica and ending the run;
- a replica folder whose record was altered is refused at restart, naming it;
- a replica that refuses every add is dropped, and the run goes on with the good one.

Each run ends with the metrics and θ of the in-process run of its config.
"""

from __future__ import annotations

import re
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from common import wire
from common.config import Config
from common.episodes.rollout import env_from_config
from common.local import run_local
from common.storage.archive import Archive, replica_dir
from services.master.spec import bc_form
from tests.support.cluster import Cluster, ResultWatch, assert_matches_reference, stall_at
from tests.support.rogue import Rogue
from tests.support.waiting import wait_for

pytestmark = pytest.mark.process

CARTPOLE = {"env.id": "CartPole-v1", "run.generations": 3}

SERVING = r"(\d+) BCs fetched from peer replicas; serving novelty with (\d+) BCs"
"""What a replica logs once it has caught up and serves novelty."""

LOADED = r"\d+ BCs loaded"
"""What a replica logs once it has read its folder."""

REFUSED = r".*archive folder (\S+) does not hold run \S+'s archive.*"
"""The one line a replica refusing its folder logs."""


def replica(cluster: Cluster, name: str, process: str = "", data_dir: str = "") -> None:
    """Start archive replica ``name`` ("" the unnamed one) as ``process`` (default: its name)."""
    run = cluster.config.run
    args = ["--run", run.run_id, "--data-dir", data_dir or run.out_dir]
    process = process or f"archive{'-' + name if name else ''}"
    cluster.service(process, "archive", *args, *(["--replica", name] if name else []))


def archive_bytes(root: Path, name: str) -> bytes:
    """The bytes of one replica's archive.bin under a run folder."""
    return (replica_dir(root, name) / "archive.bin").read_bytes()


def expected_size(cluster: Cluster) -> int:
    """BCs a finished run archives: the initial parents, then one per generation."""
    return cluster.config.strategy.meta_population + cluster.config.run.generations


def like(cluster: Cluster) -> np.ndarray:
    """A BC of the run's form (what a forger must send to pass the form check)."""
    form = bc_form(cluster.config, env_from_config(cluster.config))
    shape = (form.width,) if form.max_rows is None else (2, form.width)
    return np.zeros(shape, form.dtype)


def assert_refused(cluster: Cluster, process: str, folder: Path) -> None:
    """The replica exited 1 with one line naming its folder, and no traceback."""
    assert cluster.wait_exit(process, 120) == 1, cluster.log(process)[-2000:]
    log = cluster.log(process)
    lines = re.findall(REFUSED, log)
    assert lines == [str(folder)], log[-3000:]
    assert "Traceback" not in log


def test_a_forging_replica_cannot_trap_a_late_replica(cluster_factory, reference_runs) -> None:
    cluster = cluster_factory("forged-catch-up", **CARTPOLE)
    session = cluster.session()
    rogue = Rogue(session, cluster.config.run.run_id, "forge", like(cluster))
    stalled, stall = stall_at(cluster)  # the only worker goes: the run waits
    watch = ResultWatch(cluster, stall)
    try:
        replica(cluster, "")
        cluster.worker("w0")
        cluster.master()
        wait_for(stalled.is_set, 120, "a generation-1 result")
        replica(cluster, "late")
        found = cluster.wait_log("archive-late", SERVING, 120)  # trapped before: never
        assert int(found.group(1)) == int(found.group(2)) > 0 and rogue.asked
        cluster.worker("w1")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
        rogue.close()
        session.close()
    for name in ("archive", "archive-late"):
        cluster.kill(name, signal.SIGTERM)
    assert archive_bytes(cluster.files.root, "late") == archive_bytes(cluster.files.root, "")
    assert_matches_reference(cluster, reference_runs)


def test_a_stale_replica_folder_is_refused_and_the_run_goes_on(
    cluster_factory, reference_runs, tmp_path
) -> None:
    cluster = cluster_factory("stale-replica", **CARTPOLE)
    other_disk = tmp_path / "other-disk"  # another machine's data dir: the master cannot see it
    stale = replica_dir(other_disk / cluster.config.run.run_id, "b")
    fields = cluster.config.to_dict()
    seed = cluster.config.run.seed + 1  # another seed: other records from the first on
    earlier = Config.from_dict(fields | {"run": fields["run"] | {"seed": seed, "generations": 2}})
    archive = Archive(stale)
    run_local(earlier, lambda *_: None, archive)  # the same run id, another config's records
    archive.close()
    replica(cluster, "b", data_dir=str(other_disk))
    cluster.wait_log("archive-b", LOADED, 120)
    replica(cluster, "")  # a fresh replica starting beside the stale one (before: it copied)
    cluster.wait_log("archive", LOADED, 120)
    cluster.worker("w0")
    cluster.master()
    assert cluster.wait_exit("master") == 0, cluster.log("master")  # exit 1 before
    assert_refused(cluster, "archive-b", stale)
    assert_matches_reference(cluster, reference_runs)
    cluster.kill("archive", signal.SIGTERM)
    fresh = Archive(replica_dir(cluster.files.root, ""))
    fresh.close()
    assert len(fresh) == expected_size(cluster)  # none of the stale records


def test_a_replica_whose_record_was_altered_is_refused_at_restart(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("altered-replica", **CARTPOLE)
    stopped = threading.Event()

    def stop(result: wire.Result) -> None:  # b stops, and the run waits (its only worker goes)
        if result.generation >= 1 and not stopped.is_set():
            cluster.kill("archive-b", signal.SIGTERM)
            cluster.kill("w0", signal.SIGKILL)
            stopped.set()

    watch = ResultWatch(cluster, stop)
    try:
        replica(cluster, "")
        replica(cluster, "b")
        cluster.wait_log("archive-b", LOADED, 120)
        cluster.worker("w0")
        cluster.master()
        wait_for(stopped.is_set, 120, "a generation-1 result")
        folder = replica_dir(cluster.files.root, "b")
        alter(folder, 1)
        replica(cluster, "b", process="archive-b-again")
        assert_refused(cluster, "archive-b-again", folder)  # it served its records before
        cluster.worker("w1")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
    assert_matches_reference(cluster, reference_runs)


def alter(folder: Path, index: int) -> None:
    """Rewrite archive.bin with one BC changed, every record valid (its CRC right)."""
    archive = Archive(folder)
    bcs = [np.array(bc) for bc in archive.bcs]
    archive.close()
    bcs[index] = bcs[index] + np.ones_like(bcs[index])
    (folder / "archive.bin").unlink()
    rewritten = Archive(folder)
    for i, bc in enumerate(bcs):
        rewritten.add(i, bc)
    rewritten.close()


def test_a_replica_refusing_adds_is_dropped_and_the_run_goes_on(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("refusing-replica", **CARTPOLE)
    session = cluster.session()
    rogue = Rogue(session, cluster.config.run.run_id, "refuse", like(cluster))
    try:
        replica(cluster, "")
        cluster.worker("w0")
        cluster.master()
        assert cluster.wait_exit("master") == 0, cluster.log("master")  # exit 1 before
        assert rogue.refused and "no longer waits for it" in cluster.log("master")
    finally:
        rogue.close()
        session.close()
    assert_matches_reference(cluster, reference_runs)
