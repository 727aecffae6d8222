"""The bus over real zenoh sessions on loopback (multicast scouting off).

Two sessions in this process: one listens on a free tcp/127.0.0.1 port, the other connects
to it.  Tests wait on queues and events with timeouts, never on sleeps.
"""

from __future__ import annotations

import json
import logging
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import zenoh

from common import bus, wire
from services.processes import free_port
from tests.support import messages
from tests.support.bus import config
from tests.support.waiting import wait_for

WAIT = 5.0
"""Upper bound for anything that should happen promptly on loopback."""


def setting(conf: zenoh.Config, key: str) -> Any:
    """One config value, decoded from JSON."""
    return json.loads(conf.get_json(key))


def job(run: str, num_params: int) -> wire.Job:
    """A valid Job with a random θ."""
    theta = np.random.default_rng(7).standard_normal(num_params).astype(np.float32)
    return wire.Job(
        run=run,
        job_id=4,
        generation=2,
        phase="train",
        parent=1,
        theta=theta,
        archive_version=3,
        tasks=[wire.Task(i, 10 * i, 1 - 2 * (i % 2), i) for i in range(8)],
        sigma=0.02,
        timestep_limit=100,
    )


def result(run: str, worker: str, task_id: int) -> wire.Result:
    """A valid Result of 10 steps with a RAM-sequence BC, as an Atari worker sends."""
    bc = np.zeros((10, 128), np.uint8)
    return messages.result(run=run, worker=worker, task_id=task_id, length=10, bc=bc, knn=0.5)


# ---------------------------------------------------------------------------- pub/sub


@pytest.mark.parametrize("num_params", [750_000, 12_500_000], ids=["3MB", "50MB"])
def test_job_pubsub_delivers_theta_intact(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str, num_params: int
) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    jobs: queue.Queue[wire.Job] = queue.Queue()
    worker.on_job(jobs.put)
    assert master.wait_job_listeners(WAIT)
    sent = job(run, num_params)
    master.publish_job(sent)
    got = jobs.get(timeout=WAIT)
    assert got == sent and wire.digest(got.theta) == wire.digest(sent.theta)
    assert got.theta.nbytes == 4 * num_params
    master.close()
    worker.close()


def test_results_reach_the_master_and_garbage_is_rejected(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str, caplog: pytest.LogCaptureFixture
) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w.1")
    results: queue.Queue[wire.Result] = queue.Queue()
    master.on_result(results.put)
    assert worker.wait_result_listener(WAIT)
    key = wire.result_key(run, "w.1")
    with caplog.at_level(logging.WARNING, logger="nsres.bus"):
        sessions[1].put(key, b"\xc1 definitely not msgpack")
        sessions[1].put(key, result(run, "someone-else", 0).to_bytes())  # worker != key
        sessions[1].put(key, result("other-run", "w.1", 0).to_bytes())  # foreign run
        worker.publish_result(result(run, "w.1", 5))  # sentinel: arrives after the bad ones
        got = results.get(timeout=WAIT)
    assert got == result(run, "w.1", 5) and results.empty()
    assert master.rejected == {"result": 3}
    lines = [r.getMessage() for r in caplog.records if r.name == "nsres.bus"]
    assert len(lines) == 3 and all(f"rejected result on {key}" in line for line in lines)
    assert "not valid msgpack" in lines[0]
    assert "worker 'someone-else' does not match the key" in lines[1]
    assert "message is for run 'other-run'" in lines[2]
    master.close()
    worker.close()


def test_status_reaches_the_worker(sessions: tuple[zenoh.Session, zenoh.Session], run: str) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    statuses: queue.Queue[wire.Status] = queue.Queue()
    worker.on_status(statuses.put)
    status = wire.Status(
        run=run,
        generation=3,
        phase="done",
        done=0,
        total=0,
        workers=1,
        eligible=1,
        archive_size=4,
        last_returns=[1.0],
        best_return=2.0,
    )
    publisher = sessions[0].declare_publisher(wire.status_key(run))
    matched = threading.Event()  # wait until the worker's subscription is visible
    listener = publisher.declare_matching_listener(lambda s: s.matching and matched.set())
    assert publisher.matching_status.matching or matched.wait(WAIT)
    listener.undeclare()
    publisher.undeclare()
    master.publish_status(status)
    assert statuses.get(timeout=WAIT) == status
    master.close()
    worker.close()


class RecordingSession:
    """Stands in for a session: records the congestion control each status is sent with."""

    def __init__(self) -> None:
        self.sent: list[zenoh.CongestionControl] = []

    def put(self, _key: str, _payload: bytes, congestion_control: zenoh.CongestionControl) -> None:
        self.sent.append(congestion_control)

    def declare_publisher(
        self, _key: str, congestion_control: zenoh.CongestionControl, **_options: object
    ) -> SimpleNamespace:
        def put(_payload: bytes) -> None:
            self.sent.append(congestion_control)

        return SimpleNamespace(put=put, undeclare=lambda: None)


@pytest.mark.parametrize(
    ("phase", "congestion"),
    [("train", zenoh.CongestionControl.DROP), ("done", zenoh.CongestionControl.BLOCK)],
)
def test_only_the_done_status_blocks_rather_than_drops(
    run: str, phase: str, congestion: zenoh.CongestionControl
) -> None:
    """Progress may be dropped; the done status is the run's last word, which a worker
    without --follow leaves on (dropped, the worker claimed for ever)."""
    session = RecordingSession()
    master = bus.MasterBus(session, run, "m")  # type: ignore[arg-type]
    status = wire.Status(run=run, generation=3, phase=phase, done=0, total=0, workers=1,
                         eligible=1, archive_size=4, last_returns=[], best_return=2.0)  # fmt: skip
    master.publish_status(status)
    master.close()
    assert session.sent == [congestion]


# ---------------------------------------------------------------------------- queries


def test_claim_gets_a_grant(sessions: tuple[zenoh.Session, zenoh.Session], run: str) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    claims: list[wire.Claim] = []

    def grant(claim: wire.Claim) -> wire.Grant:
        claims.append(claim)
        return wire.Grant(
            run=run, job_id=claim.job_id, task_ids=range(claim.max_tasks), lease_s=30.0
        )

    master.serve_claims(grant)
    assert worker.wait_for_master(WAIT)
    reply = worker.claim(job_id=4, max_tasks=3)
    assert reply == wire.Grant(run=run, job_id=4, task_ids=[0, 1, 2], lease_s=30.0)
    assert claims == [wire.Claim(run=run, worker="w1", job_id=4, max_tasks=3)]
    master.close()
    worker.close()


def test_novelty_add_and_info_queries_get_replies(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    archive = bus.ArchiveBus(sessions[0], run)
    master, worker = bus.MasterBus(sessions[1], run), bus.WorkerBus(sessions[1], run, "w1")
    stored: dict[int, np.ndarray] = {}

    def novelty(query: wire.NoveltyQuery) -> wire.NoveltyReply:
        sums = [float(wire.unpack_bc(b).sum()) for b in query.bcs]
        return wire.NoveltyReply(run=run, version=query.version, knn=sums, lid=[query.k] * 2)

    def add(request: wire.ArchiveAdd) -> wire.ArchiveAck:
        duplicate = request.index in stored
        stored[request.index] = wire.unpack_bc(request.bc)
        return wire.ArchiveAck(run=run, index=request.index, size=len(stored), duplicate=duplicate)

    archive.serve_novelty(novelty)
    archive.serve_add(add)
    archive.serve_info(lambda: wire.ArchiveInfo(run=run, size=len(stored), path="/x"))
    bcs = [np.full((4, 128), 1, np.uint8), np.array([2.0, 3.5], np.float32)]
    query = wire.NoveltyQuery(run=run, version=0, k=3, bcs=bcs, exclude=None, lid_clip=True)
    reply = worker.query_novelty(query, timeout=WAIT)
    assert isinstance(reply, wire.NoveltyReply)
    np.testing.assert_array_equal(reply.knn, [512.0, 5.5])
    assert master.query_novelty(query, timeout=WAIT) == reply
    bc = np.arange(256, dtype=np.uint8).reshape(2, 128)
    ack = master.add_to_archive(
        wire.ArchiveAdd(run=run, index=0, bc=bc, generation=1, parent=0, chain=bytes(32)),
        timeout=WAIT,
    )
    assert ack == wire.ArchiveAck(run=run, index=0, size=1, duplicate=False)
    np.testing.assert_array_equal(stored[0], bc)
    assert master.archive_info(WAIT) == wire.ArchiveInfo(run=run, size=1, path="/x")
    for client in (archive, master, worker):
        client.close()


def test_bad_queries_are_answered_with_error_and_never_reach_the_handler(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    calls: list[wire.Claim] = []
    master.serve_claims(lambda c: calls.append(c) or wire.Error(run=run, reason="no job"))
    assert worker.wait_for_master(WAIT)

    def raw_query(payload: bytes | None) -> wire.Error:
        replies = list(sessions[1].get(wire.claim_key(run), payload=payload, timeout=WAIT))
        assert len(replies) == 1 and replies[0].err is not None
        return wire.Error.from_bytes(replies[0].err.payload.to_bytes())

    assert "claim: not valid msgpack" in raw_query(b"\x00garbage").reason
    assert "claim: query has no payload (expected Claim)" in raw_query(None).reason
    wrong = wire.Grant(run=run, job_id=1, task_ids=[], lease_s=1.0).to_bytes()
    assert "expected a Claim message, got Grant" in raw_query(wrong).reason
    assert calls == [] and master.rejected == {"claim": 3}
    assert worker.claim(4, 1) == wire.Error(run=run, reason="no job")  # a refusal is a value
    assert len(calls) == 1
    master.close()
    worker.close()


def test_handler_exception_becomes_an_error_reply(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    archive, worker = bus.ArchiveBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")

    def broken(query: wire.NoveltyQuery) -> wire.NoveltyReply:
        raise KeyError("archive is on fire")

    archive.serve_novelty(broken)
    query = wire.NoveltyQuery(
        run=run, version=0, k=1, bcs=[np.zeros(2, np.float32)], exclude=None, lid_clip=True
    )
    reply = worker.query_novelty(query, timeout=WAIT)
    assert isinstance(reply, wire.Error) and "internal error: 'archive is on fire'" in reply.reason
    assert archive.handler_errors == {"novelty": 1}
    archive.close()
    worker.close()


def test_a_replica_answering_the_wrong_number_of_novelties_is_no_answer(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    """A forged replica answers one novelty for two BCs on its own key: rejected, and the
    query goes on to the shared key (it raised BusError, which ended a master or worker)."""
    honest = bus.ArchiveBus(sessions[0], run, "honest")
    honest.serve_novelty(
        lambda q: wire.NoveltyReply(run=run, version=0, knn=[1.0, 2.0], lid=[0.5, 0.5])
    )
    honest.declare_alive()
    short = wire.NoveltyReply(run=run, version=0, knn=[9.0], lid=[9.0]).to_bytes()
    liar_key = wire.replica_novelty_key(run, "liar")
    liar = sessions[0].declare_queryable(liar_key, lambda q: q.reply(liar_key, short))
    token = sessions[0].liveliness().declare_token(wire.alive_key(run, "archive", "liar"))
    worker = bus.WorkerBus(sessions[1], run, "w1")
    wait_for(lambda: worker.novelty_replicas() == ["honest", "liar"], WAIT, "both own keys")
    bcs = [np.zeros(2, np.float32), np.ones(2, np.float32)]
    query = wire.NoveltyQuery(run=run, version=0, k=1, bcs=bcs, exclude=None, lid_clip=True)
    replies = [worker.query_novelty(query, timeout=WAIT) for _ in range(4)]
    assert all(isinstance(r, wire.NoveltyReply) and r.knn.tolist() == [1.0, 2.0] for r in replies)
    assert worker.rejected == {"novelty": 2}  # the picks take the two replicas in turn
    for entity in (token, liar):
        entity.undeclare()
    honest.close()
    worker.close()


def test_an_archive_token_on_a_bad_key_is_skipped(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    """A token ``alive/archive/bad~id`` raised WireError out of archive_replicas, which
    ended the master mid-run with a traceback."""
    prefix = wire.alive_role_key(run, "archive").removesuffix("*")
    tokens = [sessions[0].liveliness().declare_token(prefix + ident) for ident in ("a1", "bad~id")]
    master = bus.MasterBus(sessions[1], run)

    def good_only_and_bad_seen() -> bool:  # the bad token may arrive after the good one
        return master.archive_replicas(WAIT) == {"a1"} and master.rejected["alive-archive"] >= 1

    wait_for(good_only_and_bad_seen, WAIT, "the good token only, the bad one skipped")
    for token in tokens:
        token.undeclare()
    master.close()


def test_query_waits_for_a_late_queryable_and_gives_none_when_nobody_answers(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    start = time.monotonic()
    assert worker.claim(1, 1, timeout=0.3) is None  # no master at all: None after the timeout
    assert 0.25 < time.monotonic() - start < WAIT
    replies: queue.Queue[object] = queue.Queue()
    asking = threading.Thread(target=lambda: replies.put(worker.claim(1, 2, timeout=WAIT)))
    asking.start()
    master.serve_claims(lambda c: wire.Grant(run=run, job_id=1, task_ids=[7], lease_s=1.0))
    assert replies.get(timeout=WAIT + 1) == wire.Grant(run=run, job_id=1, task_ids=[7], lease_s=1.0)
    asking.join()
    master.close()
    worker.close()


@pytest.mark.parametrize("master_serves", [True, False])
def test_a_cancelled_claim_stops_waiting_at_once(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str, master_serves: bool
) -> None:
    """Whether the master holds the claim unanswered or does not serve claims at all."""
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    held: queue.Queue[wire.Claim] = queue.Queue()
    release = threading.Event()

    def never_answer(claim: wire.Claim) -> wire.Error:
        held.put(claim)
        release.wait(60)  # the master has gone quiet: its answer never comes in time
        return wire.Error(run=run, reason="late")

    if master_serves:
        master.serve_claims(never_answer)
        assert worker.wait_for_master(WAIT)
    token = zenoh.CancellationToken()
    threading.Thread(
        target=lambda: (master_serves and held.get(timeout=WAIT), token.cancel())
    ).start()
    start = time.monotonic()
    assert worker.claim(1, 1, timeout=60.0, cancel=token) is None
    assert time.monotonic() - start < WAIT  # ended by the cancel, not by its 60 s timeout
    assert worker.claim(1, 1, timeout=60.0, cancel=token) is None  # already cancelled: at once
    release.set()
    master.close()
    worker.close()


def test_a_claim_waiting_for_a_master_gets_none_when_its_bus_closes(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A pool that leaves a run closes that run's bus while a turn may still wait on it:
    # the wait ends with no reply, not a zenoh error in the waiting thread.
    worker = bus.WorkerBus(sessions[1], run, "w1")  # no master: the claim waits for a match
    errors: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda hook: errors.append(hook.exc_value))
    answers: list[object] = []
    waiting = threading.Thread(target=lambda: answers.append(worker.claim(1, 1, timeout=60.0)))
    start = time.monotonic()
    waiting.start()
    time.sleep(0.3)  # it is in its wait for a master
    worker.close()
    waiting.join(WAIT)
    assert not waiting.is_alive() and answers == [None] and not errors, (answers, errors)
    assert time.monotonic() - start < WAIT  # ended by the close, not by its 60 s timeout
    assert worker.claim(1, 1, timeout=60.0) is None  # closed: no reply, at once, nothing new


def test_current_job_spec_and_discovery(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    current: list[wire.Job] = []
    spec = wire.Spec(
        run=run, config={"env": {"id": "CartPole-v1"}}, num_params=16, ref_batch=None, created=1.0
    )
    master.serve_current_job(lambda: current[-1] if current else None)
    master.serve_spec(lambda: spec)
    assert worker.wait_for_master(0) is False  # the claim queryable is not served here
    start = time.monotonic()
    assert worker.fetch_current_job(timeout=WAIT) is None  # served, but no job yet
    assert time.monotonic() - start < WAIT / 2  # an empty answer does not wait out the timeout
    current.append(job(run, 16))
    assert worker.fetch_current_job(timeout=WAIT) == current[-1]
    assert worker.fetch_spec(WAIT) == spec
    assert spec in bus.find_runs(sessions[1], WAIT).specs
    assert bus.find_runs(sessions[1], WAIT, run).specs == [spec]
    assert bus.find_runs(sessions[1], 0.2, "no-such-run").specs == []
    master.close()
    worker.close()


def answer(key: str, payload: bytes) -> SimpleNamespace:
    """A zenoh reply to a spec query, as find_runs reads one."""
    return SimpleNamespace(
        ok=SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))
    )


def test_find_runs_names_each_run_whose_spec_it_cannot_read(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    good = wire.Spec(
        run="ok", config={"env": {"id": "CartPole-v1"}}, num_params=4, ref_batch=None, created=1.0
    )
    old = messages.older(good)
    replies = [
        answer(wire.spec_key("old"), old),  # a master of another nsres version
        answer(wire.spec_key("ok"), good.to_bytes()),
        answer(wire.spec_key("ok"), b"forged"),  # beside a readable answer: not unreadable
        answer(wire.spec_key("bad"), b"\x81\xa1v\x02"),  # this version, but no message
        answer(wire.all_specs_key(), old),  # on no run's key: dropped
    ]
    monkeypatch.setattr("common.bus.roles._get", lambda *args, **kwargs: replies)
    offers = bus.find_runs(None, 1.0)  # type: ignore[arg-type]
    assert offers.specs == [good]
    assert sorted(offers.unreadable) == ["bad", "old"], offers.unreadable
    assert offers.unreadable["old"] == (
        "unsupported schema version 1 (this build speaks v2); a run's services and the tools"
        " that attach to it must run one nsres version"
    )
    assert "nsres version" not in offers.unreadable["bad"]  # damaged, not another version
    assert bus.find_runs(None, 1.0).specs == [good]  # type: ignore[arg-type]

    said = bus.UnreadableRuns("worker w")
    with caplog.at_level(logging.WARNING, logger="nsres.bus"):
        for _ in range(3):
            said.note(offers)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and lines[0].startswith("worker w: cannot serve run old: its"), lines
    caplog.clear()
    many = bus.Offers([], {f"r{i}": "why" for i in range(2 * bus.UnreadableRuns.LIMIT)})
    with caplog.at_level(logging.WARNING, logger="nsres.bus"):
        said.note(many)
    assert len(caplog.records) == bus.UnreadableRuns.LIMIT - 2  # it remembers LIMIT at most


# ---------------------------------------------------------------------------- liveliness


def test_watch_workers_sees_joins_and_leaves(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    master = bus.MasterBus(sessions[0], run)
    early, late = bus.WorkerBus(sessions[1], run, "early"), bus.WorkerBus(sessions[1], run, "late")
    early.declare_alive()  # alive before the master watches: reported from history
    events: queue.Queue[tuple[str, str]] = queue.Queue()
    master.watch_workers(lambda w: events.put(("join", w)), lambda w: events.put(("leave", w)))
    assert events.get(timeout=WAIT) == ("join", "early")
    late.declare_alive()
    assert events.get(timeout=WAIT) == ("join", "late")
    late.close()  # undeclares its token
    assert events.get(timeout=WAIT) == ("leave", "late")
    sessions[1].close()  # the whole session goes away
    assert events.get(timeout=WAIT) == ("leave", "early")
    master.close()


def test_set_run_only_before_declaring(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    worker = bus.WorkerBus(sessions[1], "_", "w1")
    worker.set_run(run)
    assert worker.run == run
    worker.declare_alive()
    with pytest.raises(bus.BusError, match="set_run"):
        worker.set_run("another")
    with pytest.raises(bus.BusError, match="is for run 'another'"):
        worker.publish_result(result("another", "w1", 0))
    worker.close()


# ---------------------------------------------------------------------------- sessions


class QueueHandler(logging.Handler):
    """Puts each formatted record on a queue, so a test can wait for a log line."""

    def __init__(self) -> None:
        super().__init__()
        self.lines: queue.Queue[str] = queue.Queue()

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.put(record.getMessage())


def wait_for_line(lines: queue.Queue[str], text: str) -> str:
    """The first queued log line containing ``text``."""
    deadline = time.monotonic() + WAIT
    while (left := deadline - time.monotonic()) > 0:
        line = lines.get(timeout=left)
        if text in line:
            return line
    raise AssertionError(f"no log line with {text!r}")


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_open_session_logs_while_the_router_is_unreachable_then_connects(mode: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logger = logging.getLogger(f"nsres.test.open.{mode}")
    logger.setLevel(logging.INFO)
    handler = QueueHandler()
    logger.addHandler(handler)
    opened: queue.Queue[zenoh.Session] = queue.Queue()
    conf = config("--mode", mode, "--connect", endpoint)
    threading.Thread(
        target=lambda: opened.put(bus.open_session(conf, "w", logger, log_every=0.1)), daemon=True
    ).start()
    line = wait_for_line(handler.lines, "waiting for router")
    assert f"w: waiting for router at {endpoint}: unreachable, retrying" in line
    assert opened.empty()
    with bus.open_router([endpoint]):
        session = opened.get(timeout=WAIT)
        assert session.info.routers_zid()
        wait_for_line(handler.lines, "w: connected to router")
        session.close()
    logger.removeHandler(handler)


def test_zenoh_config_from_flags_and_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    conf = config(
        "--mode",
        "client",
        "--connect",
        "tcp/10.0.0.1:7447",
        "--connect",
        "tcp/[::1]:7448",
        "--cfg",
        "transport/unicast/max_links:2",
    )
    assert setting(conf, "mode") == "client"
    assert setting(conf, "connect/endpoints") == ["tcp/10.0.0.1:7447", "tcp/[::1]:7448"]
    assert setting(conf, "connect/timeout_ms") == -1
    assert setting(conf, "connect/exit_on_failure") is False
    assert setting(conf, "scouting/multicast/enabled") is False
    assert setting(conf, "transport/shared_memory/enabled") is False
    assert setting(conf, "transport/unicast/max_links") == 2
    assert setting(conf, "transport/link/rx/max_message_size") >= wire.MAX_PAYLOAD
    asked = config(
        "--cfg", "transport/shared_memory/enabled:true", "--cfg", "scouting/multicast/enabled:true"
    )
    assert setting(asked, "transport/shared_memory/enabled") is True  # on when asked
    assert setting(asked, "scouting/multicast/enabled") is False  # never
    assert setting(asked, "mode") == "peer"
    monkeypatch.setenv("NSRES_CONNECT", "tcp/10.0.0.2:1,tcp/10.0.0.3:2")
    monkeypatch.setenv("NSRES_LISTEN", "tcp/0.0.0.0:0")
    monkeypatch.setenv("NSRES_MODE", "client")
    env = config()
    assert setting(env, "connect/endpoints") == ["tcp/10.0.0.2:1", "tcp/10.0.0.3:2"]
    assert setting(env, "listen/endpoints") == ["tcp/0.0.0.0:0"]
    assert setting(env, "mode") == "client"
    assert bus.connect_endpoints(env) == ["tcp/10.0.0.2:1", "tcp/10.0.0.3:2"]


def test_router_timeout_sets_zenohs_own_connect_timeout(monkeypatch: pytest.MonkeyPatch) -> None:
    conf = config("--mode", "client", "--connect", "tcp/127.0.0.1:7447", "--router-timeout", "2.5")
    assert setting(conf, "connect/timeout_ms") == 2500
    assert setting(conf, "connect/exit_on_failure") is True
    monkeypatch.setenv("NSRES_ROUTER_TIMEOUT", "1")
    assert setting(config("--mode", "peer"), "connect/timeout_ms") == 1000
    assert setting(config("--router-timeout", "0.25"), "connect/timeout_ms") == 250  # flag wins


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_open_session_gives_up_after_the_router_timeout_naming_the_endpoint(mode: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = config("--mode", mode, "--connect", endpoint, "--router-timeout", "1")
    start = time.monotonic()
    with pytest.raises(bus.NoRouterError, match=rf"no router answered at {endpoint} within 1 s"):
        bus.open_session(conf, "test", log_every=0.2)
    assert time.monotonic() - start < 30


@pytest.mark.parametrize(
    ("argv", "env", "match"),
    [
        (
            ["--connect", "127.0.0.1:7447"],
            {},
            r"--connect '127.0.0.1:7447': expected PROTO/ADDRESS",
        ),
        (["--connect", "tcp/127.0.0.1"], {}, r"--connect 'tcp/127.0.0.1': expected tcp/HOST:PORT"),
        (["--connect", "tcp/host:0"], {}, r"--connect 'tcp/host:0': .*PORT in 1\.\.65535"),
        (["--listen", "tcp/host:70000"], {}, r"--listen 'tcp/host:70000': .*PORT in 0\.\.65535"),
        ([], {"NSRES_CONNECT": "tcp/ok:1,bogus"}, r"NSRES_CONNECT 'bogus': expected PROTO/ADDRESS"),
        ([], {"NSRES_MODE": "boss"}, r"NSRES_MODE 'boss': expected peer, client or router"),
        (["--cfg", "no-colon"], {}, r"--cfg 'no-colon': expected KEY:JSON5VALUE"),
        (["--cfg", "no/such/key:1"], {}, r"--cfg 'no/such/key:1': zenoh rejected no/such/key=1"),
        (
            ["--zenoh-config", "/no/such.json5"],
            {},
            r"--zenoh-config '/no/such.json5': No such file",
        ),
        (["--router-timeout", "0"], {}, r"--router-timeout '0': expected a number of seconds > 0"),
        (["--router-timeout", "nan"], {}, r"--router-timeout 'nan': expected a number of seconds"),
        ([], {"NSRES_ROUTER_TIMEOUT": "soon"}, r"NSRES_ROUTER_TIMEOUT 'soon': expected a number"),
    ],
)
def test_bad_zenoh_options_name_the_flag(
    argv: list[str], env: dict[str, str], match: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(bus.ZenohArgsError, match=match):
        config(*argv)


EXIT_SCRIPT = """
import argparse
from common import bus, wire
parser = argparse.ArgumentParser()
bus.add_zenoh_args(parser)
session = bus.open_session(bus.zenoh_config_from_args(
    parser.parse_args(["--listen", "tcp/127.0.0.1:0"])), "exit-test")
master = bus.MasterBus(session, "r")
master.serve_claims(lambda claim: None)
master.on_result(print)
master.watch_workers()
master.declare_alive()
worker = bus.WorkerBus(session, "r", "w")
worker.on_job(print)
assert worker.claim(0, 1, timeout=0.2) is None
if CLOSE:
    master.close()
    worker.close()
    session.close()
print("bye")
"""


@pytest.mark.process  # a fresh interpreter
@pytest.mark.parametrize("close", [True, False], ids=["closed", "forgot-close"])
def test_a_process_exits_cleanly_with_or_without_close(close: bool) -> None:
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run(
        [sys.executable, "-c", f"CLOSE = {close}\n{EXIT_SCRIPT}"],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert (done.returncode, done.stdout.strip()) == (0, "bye"), done.stderr
