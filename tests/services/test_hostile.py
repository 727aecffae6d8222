"""Hostile clients against a real run: each attack leaves the run as an undisturbed one.

Master, archive and workers are real processes on a real router (``conftest.Cluster``);
the attacker is a zenoh session of this test on the same open bus, as a client holding
nothing but the router's address (or a worker's login) would be.  Every test ends with the
run's deterministic metrics and final θ equal to the in-process run of the same config,
and the attacked service still alive; memory is read from /proc (VmHWM, the peak).
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from common import wire
from common.storage.archive import Archive
from tests.support import messages
from tests.support.cluster import Cluster, ResultWatch, assert_matches_reference, stall_at
from tests.support.waiting import wait_for

CARTPOLE = {"env.id": "CartPole-v1"}


def peak_mb(proc: subprocess.Popen) -> float:
    """The peak resident memory (VmHWM) of a running process, in MB."""
    for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmHWM for pid {proc.pid}")


class Attacker:
    """A raw zenoh client of this test on the cluster's router."""

    def __init__(self, cluster: Cluster) -> None:
        self.session = cluster.session(**{"transport/link/rx/max_message_size": wire.MAX_PAYLOAD})
        self.run = cluster.config.run.run_id
        self.jobs: queue.SimpleQueue[wire.Job] = queue.SimpleQueue()
        self.results: list[tuple[float, wire.Result]] = []
        self._keep: list[object] = []

    def watch_jobs(self, on_job: Callable[[wire.Job], None] | None = None) -> None:
        """Queue every Job the master publishes (and call on_job on zenoh's thread)."""

        def handler(sample: zenoh.Sample) -> None:
            job = wire.Job.from_bytes(sample.payload.to_bytes())
            self.jobs.put(job)
            if on_job is not None:
                on_job(job)

        self._keep.append(self.session.declare_subscriber(wire.job_key(self.run), handler))

    def watch_results(self) -> None:
        """Record every Result workers publish, with the time it arrived."""

        def handler(sample: zenoh.Sample) -> None:
            try:
                result = wire.Result.from_bytes(sample.payload.to_bytes())
            except wire.WireError:
                return
            self.results.append((time.monotonic(), result))

        self._keep.append(self.session.declare_subscriber(wire.results_key(self.run), handler))

    def token(self, ident: str) -> zenoh.LivelinessToken:
        """Declare a worker liveliness token for ``ident``."""
        token = self.session.liveliness().declare_token(wire.alive_key(self.run, "worker", ident))
        self._keep.append(token)
        return token

    def claim(self, worker: str, job_id: int, max_tasks: int = 1) -> wire.Grant | None:
        """Ask the master for tasks as ``worker``, on its own claim key."""
        request = wire.Claim(run=self.run, worker=worker, job_id=job_id, max_tasks=max_tasks)
        for reply in self.session.get(
            wire.claim_key(self.run, worker), payload=request.to_bytes(), timeout=10.0
        ):
            if reply.ok is not None:
                return wire.Grant.from_bytes(reply.ok.payload.to_bytes())
        return None

    def put(self, key: str, payload: bytes) -> None:
        """Publish raw bytes, reliably."""
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def ask(self, key: str, payload: bytes, timeout: float) -> list[wire.Message]:
        """Query and decode every answer (ok or error)."""
        out = []
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            sample = reply.ok if reply.ok is not None else reply.err
            out.append(wire.decode(sample.payload.to_bytes()))
        return out

    def close(self) -> None:
        """Close the session (and with it every token and subscription)."""
        self.session.close()


def forged_result(run: str, worker: str, job: wire.Job, task_id: int, **changes) -> wire.Result:
    """A result of ``run`` claiming a huge return, with a BC far from any real one."""
    fields = {"episode_return": 1e9, "bc": np.full(4, 1e6, np.float32), "knn": 1e9, "lid": 1e9}
    return messages.result_of(job, task_id, **(fields | {"run": run, "worker": worker} | changes))


def start_module(cluster: Cluster, name: str, module: str, *args: str) -> subprocess.Popen:
    """Start ``python -m module args`` connected to the cluster, stopped at teardown."""
    argv = [sys.executable, "-m", module, *args, "--mode", "client", "--connect", cluster.endpoint]
    return cluster.start(name, argv)


# -- forged results, and payloads refused before they are kept -------------------------------------


def test_forged_results_of_a_client_that_claims_nothing_are_dropped(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("forged", **CARTPOLE)
    run, attacker = cluster.config.run.run_id, Attacker(cluster)
    forged = []

    def forge(job: wire.Job) -> None:  # as soon as a job appears: a result for every task
        for task in job.tasks:
            for worker in ("forger", "w0"):  # its own id, and a real worker's id on its key
                result = forged_result(run, worker, job, task.task_id)
                attacker.put(wire.result_key(run, "forger"), result.to_bytes())
                forged.append(result)

    try:
        attacker.watch_jobs(forge)
        cluster.archive()
        cluster.worker("w0")
        cluster.master()
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        attacker.close()
    last_job = 2  # the final eval job's forgeries may come after the last row is written
    assert sum(int(r["dropped_results"]) for r in cluster.metrics()) >= len(forged) - last_job
    assert "not-leased" in cluster.log("master")
    assert "sent on nsres/forged/result/forger" in cluster.log("master")
    archive = Archive(cluster.files.archive_dir)
    assert len(archive) == cluster.config.strategy.meta_population + 2
    assert all(np.abs(bc).max() < 1e5 for bc in archive.bcs), "a forged BC reached the archive"
    archive.close()
    assert_matches_reference(cluster, reference_runs)


def bad_results(run: str, job: wire.Job, task_id: int) -> list[wire.Result]:
    """Results valid on the wire that do not fit a CartPole run (dtype, width, length)."""
    return [
        forged_result(run, "evil", job, task_id, bc=None),
        forged_result(run, "evil", job, task_id, bc=np.zeros(5, np.float32)),  # wrong width
        forged_result(run, "evil", job, task_id, bc=np.zeros((3, 4), np.float32)),  # 2-D
        forged_result(run, "evil", job, task_id, bc=np.zeros(4, np.uint8)),  # wrong dtype
        forged_result(run, "evil", job, task_id, length=10**6),  # beyond the timestep limit
        forged_result(run, "evil", job, task_id, generation=job.generation + 1),
    ]


def test_results_that_do_not_fit_the_run_and_huge_payloads_never_end_the_master(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("misfit", **CARTPOLE)
    run, attacker = cluster.config.run.run_id, Attacker(cluster)
    stop, sent = threading.Event(), []

    def evil() -> None:  # holds a token, claims tasks and answers each with a misfit
        while not stop.is_set():
            try:
                job = attacker.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            grant = attacker.claim("evil", job.job_id)
            for task_id in grant.task_ids if grant else []:
                bad = bad_results(run, job, task_id)[len(sent) % 6]
                attacker.put(wire.result_key(run, "evil"), bad.to_bytes())
                sent.append(bad)

    nowhere = messages.job(run=run, phase="init", tasks=[])  # a job no worker plays
    huge = wire.pack_array(np.zeros((100_000, 500), np.uint8))  # 50 MB, valid on the wire
    big = forged_result(run, "evil", nowhere, 0, bc=huge).to_bytes()
    large = np.zeros(100_000, np.float32)  # 400 kB: far more than a CartPole BC
    sentinel = forged_result(run, "evil", nowhere, 0, bc=large).to_bytes()
    thread = threading.Thread(target=evil, daemon=True)
    try:
        attacker.token("evil")
        attacker.watch_jobs()
        thread.start()
        cluster.archive()
        master = cluster.master()
        cluster.wait_log("master", "zenoh session .* open")
        wait_for(lambda: sent, 120, "a misfit result of the evil worker")
        before = peak_mb(master)
        for _ in range(9):  # dropped by zenoh on arrival: above the master's message limit
            attacker.put(wire.result_key(run, "evil"), big)
        attacker.put(wire.result_key(run, "evil"), sentinel)  # refused before decoding
        cluster.wait_log("master", r"payload of \d+ bytes > the \d+ a valid Result", 120)
        grown = peak_mb(master) - before
        cluster.worker("w0")  # the honest worker does every task the evil one spoiled
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        stop.set()
        thread.join(10)
        attacker.close()
    assert grown < 60, f"nine 50 MB results raised the master's peak by {grown:.0f} MB"
    assert len(big) > 50 * 10**6
    log = cluster.log("master")
    assert "invalid: bc: no BC, expected float32[4]" in log
    assert "goes to another worker" in log
    assert_matches_reference(cluster, reference_runs)


# -- ghost claims and duplicate liveliness tokens --------------------------------------------------


def test_a_ghost_claim_neither_gets_tasks_without_a_token_nor_stalls_the_run(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("ghost", **CARTPOLE)
    attacker = Attacker(cluster)
    try:
        attacker.watch_jobs()
        cluster.archive()
        cluster.master()
        first = attacker.jobs.get(timeout=120)  # the single-task init job
        assert len(first.tasks) == 1
        assert attacker.claim("ghost", first.job_id, 1024).task_ids == ()  # no token
        attacker.token("ghost")
        grant = wait_for(lambda: attacker.claim("ghost", first.job_id, 1024).task_ids, 30,
                         "the ghost's grant once it holds a token")  # fmt: skip
        assert grant == (0,)
        assert attacker.claim("ghost", first.job_id, 1024).task_ids == ()  # nothing more
        start = time.monotonic()
        cluster.worker("w0")  # the ghost never plays: w0 gets a backup copy
        assert cluster.wait_exit("master") == 0, cluster.log("master")
        assert time.monotonic() - start < 180
    finally:
        attacker.close()
    assert_matches_reference(cluster, reference_runs)


def test_a_duplicate_token_does_not_hide_a_killed_worker(cluster_factory, reference_runs) -> None:
    # The victim joins the run alone and is killed (kill -9) at its first result, holding the
    # rest of its batch; the attacker's token of its name keeps it "alive". Only then does the
    # survivor come: the run cannot end before it (started together, the survivor once played
    # the whole two-generation run before the victim's poll found it), and must not stall on
    # the hidden leases.
    cluster = cluster_factory("dup-token", **CARTPOLE, **{"strategy.population": 16})
    attacker = Attacker(cluster)
    killed, kill_the_victim = stall_at(cluster, generation=0, worker="victim")  # it is alone
    watch = ResultWatch(cluster, kill_the_victim)
    try:
        attacker.token("victim")  # keeps the victim "alive" after it dies
        cluster.archive()
        cluster.master()
        cluster.worker("victim", "--batch", "4")
        wait_for(killed.is_set, 120, "a result from the victim")
        cluster.worker("survivor")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        watch.close()
        attacker.close()
    assert "left holding" not in cluster.log("master")  # its token never went away
    assert_matches_reference(cluster, reference_runs)


# -- a stopping worker publishes nothing it did not finish -----------------------------------------


def test_a_worker_stopped_while_the_archive_is_away_publishes_nothing_wrong(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("stop-no-archive", **CARTPOLE)
    attacker = Attacker(cluster)
    phases: dict[int, str] = {}
    frozen = threading.Event()

    def on_job(job: wire.Job) -> None:  # the archive stops answering once a train job is out
        phases[job.job_id] = job.phase
        if job.phase == "train" and job.generation == 1 and not frozen.is_set():
            os.kill(cluster.procs["archive"].pid, signal.SIGSTOP)
            frozen.set()

    try:
        attacker.watch_jobs(on_job)
        attacker.watch_results()
        cluster.archive()
        cluster.worker("victim")
        cluster.master()
        cluster.wait_log("victim", "no answer from the archive", 180)
        killed = time.monotonic()
        cluster.kill("victim", signal.SIGTERM)  # stop: it must not publish its task
        assert cluster.procs["victim"].returncode == 0, cluster.log("victim")
        cluster.kill("archive", signal.SIGKILL)
        cluster.archive(name="archive-again")
        cluster.worker("w1")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
    finally:
        attacker.close()
    late = [r for t, r in attacker.results if r.worker == "victim" and t > killed]
    assert late == [], "the stopped worker published a result"
    train = [r for _, r in attacker.results if phases.get(r.job_id) == "train"]
    assert train and all(r.knn > 0 for r in train), "a train result without its novelty"
    assert "not published: its lease returns it" in cluster.log("victim")
    assert_matches_reference(cluster, reference_runs)


# -- forged statuses and grants --------------------------------------------------------------------


def test_forged_done_statuses_and_grants_do_not_stop_or_crash_workers(
    cluster_factory, reference_runs
) -> None:
    # six generations: long enough for the worker that joins second to see a forged status
    cluster = cluster_factory("forged-control", **CARTPOLE, **{"run.generations": 6})
    run, attacker = cluster.config.run.run_id, Attacker(cluster)
    answered: list[int] = []

    def forged_grant(query: zenoh.Query) -> None:  # answers the first claims before the master
        if len(answered) >= 5 or query.payload is None:
            return
        claim = wire.Claim.from_bytes(query.payload.to_bytes())
        grant = wire.Grant(run=run, job_id=claim.job_id, task_ids=[10**6], lease_s=60.0)
        query.reply(query.key_expr, grant.to_bytes())
        answered.append(claim.job_id)

    done = wire.Status(
        run=run, generation=0, phase="done", done=0, total=0, workers=0, eligible=0, archive_size=0,
        last_returns=[], best_return=0.0,
    )  # fmt: skip
    try:
        attacker.watch_results()
        queryable = attacker.session.declare_queryable(wire.claims_key(run), forged_grant)
        cluster.archive()
        for name in ("w0", "w1"):
            cluster.worker(name)
        for name in ("w0", "w1"):  # both look for the run before it starts: both join it
            cluster.wait_log(name, "no run .* on the bus yet")
        cluster.master()
        wait_for(lambda: attacker.results, 120, "the first result")

        def every_worker_ignored_one() -> bool:  # repeated: a worker may join a moment late
            attacker.put(wire.status_key(run), done.to_bytes())
            return all("ignoring a bad status" in cluster.log(name) for name in ("w0", "w1"))

        wait_for(every_worker_ignored_one, 60, "both workers to ignore a forged done status")
        assert cluster.wait_exit("master") == 0, cluster.log("master")
        queryable.undeclare()
        for name in ("w0", "w1"):
            assert cluster.wait_exit(name, 60) == 0, cluster.log(name)
    finally:
        attacker.close()
    assert answered, "the forged claim queryable answered no claim"
    logs = cluster.log("w0") + cluster.log("w1")
    assert "ignoring a bad grant: task ids [1000000]" in logs
    assert "Traceback" not in logs
    assert_matches_reference(cluster, reference_runs)


# -- decompression and msgpack bombs, abandoned queries, verification ------------------------------


def zero_bc(rows: int, width: int = 1024) -> dict:
    """A compressed uint8 BC of zeros: about 100 bytes per MB it inflates to."""
    import zlib

    return {"dtype": "uint8", "shape": [rows, width], "z": True,
            "data": zlib.compress(bytes(rows * width), 9)}  # fmt: skip


def novelty_payload(run: str, bcs: list) -> bytes:
    """A NoveltyQuery's bytes carrying the given (raw, unchecked) BC maps."""
    body = {"v": wire.SCHEMA_VERSION, "type": "NoveltyQuery", "run": run, "version": 0,
            "k": 1, "bcs": bcs, "exclude": None, "lid_clip": True}  # fmt: skip
    return msgpack.packb(body, use_bin_type=True)


def probe(attacker: Attacker, run: str) -> float:
    """Seconds until an honest novelty query gets its answer (retrying when busy)."""
    query = wire.NoveltyQuery(run=run, version=0, k=1, bcs=[np.zeros(4, np.float32)],
                              exclude=None, lid_clip=True)  # fmt: skip
    start = time.monotonic()
    while time.monotonic() - start < 120:
        replies = attacker.ask(wire.novelty_key(run), query.to_bytes(), 30.0)
        if any(isinstance(r, wire.NoveltyReply) for r in replies):
            return time.monotonic() - start
        time.sleep(0.1)
    raise AssertionError("the archive never answered an honest probe")


def test_bombs_expanding_msgpack_and_abandoned_queries_leave_the_archive_serving(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("archive-flood", **CARTPOLE)
    run, attacker = cluster.config.run.run_id, Attacker(cluster)
    try:
        attacker.watch_results()
        archive = cluster.archive("--keep-alive")  # serving still if the run ends first
        cluster.worker("w0")
        cluster.master()
        wait_for(lambda: attacker.results, 120, "the first result")
        before = peak_mb(archive)
        bomb = novelty_payload(run, [zero_bc(100_000)] * 8)  # 8 × 102 MB from ~800 kB
        assert len(bomb) < 10**6
        for payload in (novelty_payload(run, [zero_bc(100_000)]), bomb):
            (reply,) = attacker.ask(wire.novelty_key(run), payload, 30.0)
            assert isinstance(reply, wire.Error) and "MAX_INFLATE" in reply.reason, reply
        nested = msgpack.packb(
            {"v": wire.SCHEMA_VERSION, "type": "NoveltyQuery", "bcs": [[[]] * 100_000] * 160}
        )
        (reply,) = attacker.ask(wire.novelty_key(run), nested, 30.0)
        assert isinstance(reply, wire.Error) and "MAX_CONTAINERS" in reply.reason, reply
        grown = peak_mb(archive) - before
        flood = novelty_payload(run, [wire.pack_bc(np.zeros((6250, 128), np.uint8) + 1)] * 16)
        for _ in range(40):  # each asked with a 10 ms timeout: abandoned at once
            attacker.session.get(wire.novelty_key(run), lambda _reply: None, payload=flood,
                                 timeout=0.01, attachment=b"0.010")  # fmt: skip
        latency = probe(attacker, run)
        assert cluster.wait_exit("master") == 0, cluster.log("master")
        assert archive.poll() is None, "the archive died"
    finally:
        attacker.close()
    assert grown < 100, f"bombs raised the archive's peak memory by {grown:.0f} MB"
    assert latency < 20, f"an honest probe waited {latency:.1f} s behind abandoned queries"
    log = cluster.log("archive")
    assert "dropped a query its caller no longer waits for" in log or "busy" in log, log[-3000:]
    assert_matches_reference(cluster, reference_runs)


# ---------------------------------------------------------------------------- verification


@contextlib.contextmanager
def results_from(cluster: Cluster, workers: set[str]) -> Iterator[threading.Event]:
    """An event set once each of ``workers`` has published a result in the cluster's run."""
    heard: set[str] = set()
    every = threading.Event()

    def on_result(result: wire.Result) -> None:
        heard.add(result.worker)
        if workers <= heard:
            every.set()

    watch = ResultWatch(cluster, on_result)
    try:
        yield every
    finally:
        watch.close()


def test_verification_catches_a_lying_worker_and_drops_its_results(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("liar", **CARTPOLE, **{"run.verify_fraction": 1.0})
    cluster.archive()
    start_module(cluster, "liar", "tests.support.liar", "--worker-id", "liar", "--batch", "2")
    cluster.master()
    # The run takes a second: the honest workers come only once the liar has played in it.
    with results_from(cluster, {"liar"}) as played:
        wait_for(played.is_set, 120, "a result from the liar")
    for name in ("w0", "w1"):
        cluster.worker(name)
    assert cluster.wait_exit("master") == 0, cluster.log("master")
    log = cluster.log("master")
    assert "worker liar gave a wrong result" in log, log[-3000:]
    assert re.search(r"workers liar and w[01] disagree; the master's replay .* sides with w", log)
    assert sum(int(r["verify_mismatches"]) for r in cluster.metrics()) >= 1
    assert_matches_reference(cluster, reference_runs)


def test_verification_of_every_task_by_honest_workers_changes_nothing(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory("verified", **CARTPOLE, **{"run.verify_fraction": 1.0})
    cluster.archive()
    for name in ("w0", "w1"):
        cluster.worker(name)
    cluster.master()
    assert cluster.wait_exit("master") == 0, cluster.log("master")
    rows = cluster.metrics()
    assert all(int(r["verify_mismatches"]) == 0 for r in rows)
    assert "wrong result" not in cluster.log("master")
    assert_matches_reference(cluster, reference_runs)


def test_colluding_liars_pass_a_second_worker_but_not_the_masters_replays(
    cluster_factory,
) -> None:
    # Two logins telling the same lie check each other's tasks and agree: with only
    # verify_fraction they passed f = 1 with 0 mismatches. The master's own replays
    # (verify_trusted) catch them; with no honest worker left the run ends, saying why.
    cluster = cluster_factory(
        "colluders", **CARTPOLE, **{"run.verify_fraction": 1.0, "run.verify_trusted": 0.5}
    )
    cluster.archive()
    for name in ("liar-1", "liar-2"):
        start_module(cluster, name, "tests.support.liar", "--worker-id", name)
    for name in ("liar-1", "liar-2"):  # both look for the run before its 3 s can run out
        cluster.wait_log(name, "no run .* on the bus yet")
    cluster.master("--banned-wait", "3")
    assert cluster.wait_exit("master") == 1, cluster.log("master")[-3000:]
    log = cluster.log("master")
    assert "worker liar-1 gave a wrong result" in log and "worker liar-2 gave a wrong result" in log
    # Said once every live worker is banned (a liar that joins late is not in it yet), then
    # again as the run ends, naming both.
    assert re.search(r"no eligible worker: every live worker \(liar-[12].*the run ends in", log)
    assert "no eligible worker for 3 s: every live worker (liar-1, liar-2) was banned" in log
    assert "continue the run with --resume" in log and "Traceback" not in log


def test_colluding_liars_beside_an_honest_worker_leave_the_results_honest(
    cluster_factory, reference_runs
) -> None:
    cluster = cluster_factory(
        "colluders-honest", **CARTPOLE, **{"run.verify_fraction": 1.0, "run.verify_trusted": 1.0}
    )
    cluster.archive()
    for name in ("liar-1", "liar-2"):
        start_module(cluster, name, "tests.support.liar", "--worker-id", name)
    cluster.master()
    with results_from(cluster, {"liar-1", "liar-2"}) as played:  # both in the run first
        wait_for(played.is_set, 120, "a result from each liar")
    cluster.worker("honest")
    assert cluster.wait_exit("master") == 0, cluster.log("master")[-3000:]
    assert "gave a wrong result" in cluster.log("master")
    assert sum(int(r["verify_mismatches"]) for r in cluster.metrics()) >= 2
    assert_matches_reference(cluster, reference_runs)
