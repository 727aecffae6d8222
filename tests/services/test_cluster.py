"""Master, archive and workers as separate processes over a real router."""

from __future__ import annotations

import os
import signal
import threading

from common import wire
from common.storage.archive import Archive
from tests.support import messages
from tests.support.cluster import Cluster, ResultWatch, assert_matches_reference, deterministic
from tests.support.waiting import wait_for


def _run(cluster: Cluster, workers: int, *worker_args: str) -> None:
    """Start archive, workers and master; wait for the master to finish."""
    cluster.archive()
    for i in range(workers):
        cluster.worker(f"w{i}", *worker_args)
    cluster.master()
    assert cluster.wait_exit("master") == 0, cluster.log("master")


def test_end_to_end_two_workers_write_metrics_checkpoint_and_archive(cluster_factory) -> None:
    cluster = cluster_factory("e2e")
    _run(cluster, workers=2)
    rows = cluster.metrics()
    assert [int(r["generation"]) for r in rows] == [0, 1]
    assert all(int(r["episodes"]) == 8 for r in rows)
    assert cluster.files.latest.exists() and cluster.files.config_path.exists()
    archive = Archive(cluster.files.archive_dir)
    assert len(archive) == cluster.config.strategy.meta_population + 2
    archive.close()
    for name in ("w0", "w1"):
        assert cluster.wait_exit(name, 60) == 0
        assert "leaves after" in cluster.log(name)
    table = f"noise-{cluster.config.strategy.noise_seed}-{cluster.config.strategy.noise_table_size}"
    cache = os.environ["NSRES_NOISE_CACHE"]  # the session's (tests/conftest.py)
    for name in ("master", "w0", "w1"):  # one file mapped by all three
        assert f"mapped from {cache}/{table}.f32" in cluster.log(name), cluster.log(name)


def test_one_worker_and_three_workers_reproduce_the_in_process_run(
    cluster_factory, reference_runs
) -> None:
    one = cluster_factory("det1")
    _run(one, workers=1)
    three = cluster_factory("det3")
    _run(three, workers=3)
    assert deterministic(one.metrics()) == deterministic(three.metrics())
    assert_matches_reference(one, reference_runs)
    assert_matches_reference(three, reference_runs)


def test_claims_of_one_task_and_of_many_reproduce_the_in_process_run(
    cluster_factory, reference_runs
) -> None:
    """Guided grants hand a claim for many a part of what is left (two of a job's eight
    tasks to each of two workers at first): the run is the same as one task a claim."""
    single = cluster_factory("batch1")
    _run(single, 3, "--batch", "1")
    many = cluster_factory("batch64")
    _run(many, 2, "--batch", "64")
    assert deterministic(single.metrics()) == deterministic(many.metrics())
    assert_matches_reference(single, reference_runs)
    assert_matches_reference(many, reference_runs)


def test_kill_9_of_a_worker_mid_generation_loses_and_doubles_nothing(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("kill-worker", **{"strategy.population": 16, "run.generations": 3})
    victim_seen = threading.Event()
    workers_seen: set[str] = set()

    def on_result(result: wire.Result) -> None:
        workers_seen.add(result.worker)
        if result.worker == "victim" and result.generation == 1:
            victim_seen.set()

    watch = ResultWatch(cluster, on_result)
    try:
        cluster.archive()
        cluster.worker("victim", "--batch", "4")
        cluster.worker("survivor")
        cluster.master()
        wait_for(victim_seen.is_set, 120, "a generation-1 result from the victim")
        cluster.kill("victim", signal.SIGKILL)
        cluster.worker("latecomer")  # joins mid-run: fetches the spec and the current job
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
    rows = cluster.metrics()
    assert all(int(r["episodes"]) == 16 for r in rows)
    assert sum(int(r["reassigned_tasks"]) for r in rows) >= 1  # the victim held 3 more
    assert "left holding" in cluster.log("master")
    assert "latecomer" in workers_seen, cluster.log("latecomer")
    assert_matches_reference(cluster, reference_runs)


def test_archive_killed_and_restarted_mid_run_keeps_every_bc(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("kill-archive", **{"run.generations": 3})
    first_gen = threading.Event()
    watch = ResultWatch(cluster, lambda r: first_gen.set() if r.generation == 1 else None)
    try:
        cluster.archive()
        cluster.worker("w0")
        cluster.master()
        wait_for(first_gen.is_set, 120, "a generation-1 result")
        cluster.kill("archive", signal.SIGKILL)
        before = Archive(cluster.files.archive_dir)
        size_before = len(before)
        before.close()
        assert size_before >= cluster.config.strategy.meta_population + 1
        cluster.archive(name="archive-again")
        cluster.wait_log("archive-again", rf"{size_before} BCs loaded")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
    after = Archive(cluster.files.archive_dir)
    added = 3 + cluster.config.strategy.meta_population - size_before
    assert len(after) == size_before + added
    after.close()
    assert_matches_reference(cluster, reference_runs)


def test_master_killed_and_resumed_ends_with_the_uninterrupted_theta(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("kill-master", **{"run.generations": 3})
    cluster.archive()
    cluster.worker("w0", "--keep-alive")
    cluster.master()
    wait_for(
        lambda: len(cluster.metrics()) >= 1 and cluster.files.latest.exists(),
        120,
        "the first generation's metrics and checkpoint",
    )
    cluster.kill("master", signal.SIGKILL)
    done = len(cluster.metrics())
    assert done < 3, "the master finished before it could be killed; make the run longer"
    cluster.master("--resume", name="master-resumed")
    assert cluster.wait_exit("master-resumed") == 0, cluster.log("master-resumed")
    assert "resumed run" in cluster.log("master-resumed")
    assert_matches_reference(cluster, reference_runs)


def _bad_payloads(run: str) -> dict[str, bytes]:
    """One payload per kind of bad input: garbage, truncation, schema, version, values, run."""
    import msgpack

    good = messages.result(run=run, worker="intruder").to_bytes()
    body = msgpack.unpackb(good)

    def variant(**changes: object) -> bytes:
        return msgpack.packb({**body, **changes})

    return {
        "garbage": b"\x00\xffnot msgpack at all\x13",
        "truncated": good[: len(good) // 2],
        "schema": msgpack.packb({"v": 1, "type": "Result", "run": run}),
        "version": variant(v=99),
        "nan-return": variant(episode_return=float("nan")),
        "inf-return": variant(episode_return=float("inf")),
        "wrong-type": variant(task_id="seven"),
        "unknown-run": variant(run="some-other-run"),
        "absurd-array": variant(bc={"dtype": "uint8", "shape": [10**9, 128], "data": b"x"}),
        "wrong-dtype": variant(bc={"dtype": "object", "shape": [1], "data": b"x"}),
    }


def test_garbage_on_every_key_is_rejected_counted_and_changes_nothing(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("garbage")
    run = cluster.config.run.run_id
    started = threading.Event()
    watch = ResultWatch(cluster, lambda r: started.set())
    bad = _bad_payloads(run)
    published = {
        wire.result_key(run, "intruder"): "master",
        wire.job_key(run): "w0",
        wire.status_key(run): "w0",
    }
    queried = {
        wire.claim_key(run): "master",
        wire.novelty_key(run): "archive",
        wire.archive_add_key(run): "archive",
    }
    try:
        cluster.archive()
        cluster.worker("w0")
        cluster.master()
        wait_for(started.is_set, 120, "the first result")
        session = watch.session
        for key in published:
            for payload in bad.values():
                session.put(key, payload)
        for key in queried:
            for payload in bad.values():
                replies = list(session.get(key, payload=payload, timeout=10.0))
                assert replies, f"no reply to a bad query on {key}"
                for reply in replies:
                    body = reply.ok.payload.to_bytes() if reply.ok else reply.err.payload.to_bytes()
                    assert isinstance(wire.decode(body), wire.Error), key
        forged = messages.result(run=run, worker="intruder", job_id=10**6, generation=10**6)
        session.put(wire.result_key(run, "intruder"), forged.to_bytes())
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
    for service in set(published.values()) | set(queried.values()):
        expected = len(bad) * (
            sum(1 for s in published.values() if s == service)
            + sum(1 for s in queried.values() if s == service)
        )
        assert cluster.log(service).count("rejected") == expected, cluster.log(service)[-4000:]
    assert sum(int(r["dropped_results"]) for r in cluster.metrics()) == 1
    assert_matches_reference(cluster, reference_runs)


def test_two_runs_share_one_bus_without_mixing(cluster_factory, reference_runs) -> None:
    first = cluster_factory("shared-a", **{"env.id": "CartPole-v1"})
    second = cluster_factory(
        "shared-b", router_of=first, **{"env.id": "CartPole-v1", "run.seed": 8}
    )
    for cluster in (first, second):
        cluster.archive()
        cluster.worker(f"{cluster.config.run.run_id}-w", "--run", cluster.config.run.run_id)
        cluster.master()
    for cluster in (first, second):
        assert cluster.wait_exit("master") == 0, cluster.log("master")
        assert_matches_reference(cluster, reference_runs)
    assert deterministic(first.metrics()) != deterministic(second.metrics())
