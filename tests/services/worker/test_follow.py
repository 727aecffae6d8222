"""``nsres worker --follow`` on loopback: one worker process serves run after run.

A router, then the worker, then run A (archive and master), then run B on the same bus.
Beside them, the test's own session plays the master of a finished run: its spec is the
newest on the bus, and its ``job/current`` says the run is over. The worker must skip that
run, serve A, move on to B once A is over, stay up after B, and leave on SIGTERM; A's and
B's metrics and final θ must equal the in-process runs of their configs.
"""

from __future__ import annotations

import re
import signal
import time

import pytest

from common import wire
from common.bus import MasterBus
from tests.support.cluster import Cluster, assert_matches_reference, deterministic
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.process]

CARTPOLE = {
    "env.id": "CartPole-v1",
    "strategy.population": 10,
    "strategy.noise_table_size": 100_000,
}


def finished_master(cluster: Cluster, run: str) -> MasterBus:
    """A master of ``run`` that is over, with the newest spec on the bus (test's session)."""
    config = cluster.config.replace(**{"run.run_id": run})
    spec = wire.Spec(run=run, config=config.to_dict(), num_params=1, ref_batch=None,
                     created=time.time() + 3600)  # fmt: skip
    bus = MasterBus(cluster.session(), run)
    bus.serve_spec(lambda: spec)
    bus.serve_current_job(lambda: wire.Error(run=run, reason=f"{wire.RUN_OVER}: no more jobs"))
    bus.declare_alive()
    return bus


def run_to_the_end(cluster: Cluster) -> None:
    """Archive and master of the cluster's run; wait until the master is done."""
    cluster.archive()
    cluster.master()
    assert cluster.wait_exit("master") == 0, cluster.log("master")


def test_a_following_worker_serves_run_after_run_and_skips_a_finished_one(
    cluster_factory, reference_runs
) -> None:
    first = cluster_factory("follow-a", **CARTPOLE)
    second = cluster_factory("follow-b", router_of=first, **CARTPOLE, **{"run.seed": 8})
    over = finished_master(first, "follow-over")
    try:
        worker = first.worker("wf", "--follow")
        first.wait_log("wf", r"no run \(any\) on the bus yet")
        run_to_the_end(first)
        first.wait_log("wf", r"run follow-a ended \(.*\) after \d+ episodes")
        run_to_the_end(second)
        wait_for(lambda: len(re.findall("ended", first.log("wf"))) >= 2, 60, "the end of B")
        assert worker.poll() is None, first.log("wf")  # following: it stays for the next run
        worker.send_signal(signal.SIGTERM)
        assert first.wait_exit("wf", 30) == 0, first.log("wf")
    finally:
        over.close()
    log = first.log("wf")
    assert re.findall(r"joining run (\S+)", log) == ["follow-a", "follow-b"], log
    played = [int(n) for n in re.findall(r"ended \(.*\) after (\d+) episodes", log)]
    assert len(played) == 2 and min(played) > 0, log
    assert re.search(rf"wf leaves after {sum(played)} episodes", log), log
    for cluster in (first, second):
        assert_matches_reference(cluster, reference_runs)
    assert deterministic(first.metrics()) != deterministic(second.metrics())
