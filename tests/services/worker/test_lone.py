"""``nsres worker --run R`` without ``--follow`` on loopback, whose master leaves without the
done status reaching it (the test's session plays that master): it leaves the run once its
master has been gone for ``--master-grace``. It claimed for ever."""

from __future__ import annotations

import re
import threading

import numpy as np
import pytest

from common import wire
from common.bus import MasterBus
from services.master.spec import make_spec
from tests.support.messages import job
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.process]

CARTPOLE = {
    "env.id": "CartPole-v1",
    "strategy.population": 10,
    "strategy.noise_table_size": 100_000,
}


def test_a_lone_worker_leaves_a_run_whose_master_went_without_a_word(cluster_factory) -> None:
    cluster = cluster_factory("lone", **CARTPOLE)
    run = cluster.config.run.run_id
    spec, _ = make_spec(cluster.config)
    served = job(run=run, job_id=1, theta=np.zeros(spec.num_params, np.float32))
    claims = threading.Event()

    def nothing_yet(claim: wire.Claim) -> wire.Grant:
        claims.set()
        return wire.Grant(run=run, job_id=1, task_ids=(), lease_s=600.0)

    master = MasterBus(cluster.session(), run)
    master.serve_spec(lambda: spec)
    master.serve_current_job(lambda: served)
    master.serve_claims(nothing_yet)
    master.declare_alive()
    cluster.worker("w0", "--run", run, "--master-grace", "2")
    cluster.wait_log("w0", rf"joining run {run}")
    wait_for(claims.is_set, 60, "the worker's first claim")
    master.session.close()  # gone, its token with it; no done status was ever published
    master.close()
    assert cluster.wait_exit("w0", 30) == 0, cluster.log("w0")
    log = cluster.log("w0")
    assert re.search(rf"run {run}: its master has been gone \d+ s .* stops serving it", log), log
    assert "w0 leaves after 0 episodes" in log, log
