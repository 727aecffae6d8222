"""How the bus serves queries and takes results from peers it does not trust.

Two real zenoh sessions in this process, linked over loopback TCP, as in test_bus: deadlines
that drop abandoned queries, a bounded backlog that answers busy, concurrent serving, claim
keys, an answer preferred to an Error, results refused by size, and the worker's check of
a done status.  Waits are on events and queues with timeouts.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest
import zenoh

from common import bus, wire
from tests.support.bus import config
from tests.support.messages import job as a_job
from tests.support.messages import result as a_result

WAIT = 5.0


def novelty_query(run: str) -> wire.NoveltyQuery:
    """A valid one-BC query."""
    return wire.NoveltyQuery(run=run, version=0, k=1, bcs=[np.zeros(2, np.float32)],
                             exclude=None, lid_clip=True)  # fmt: skip


def reply(run: str) -> wire.NoveltyReply:
    """A valid answer to novelty_query."""
    return wire.NoveltyReply(run=run, version=0, knn=[1.0], lid=[0.5])


def ask_in_background(client: bus.WorkerBus, run: str, timeout: float) -> queue.Queue:
    """Send a novelty query from a thread; its answer lands in the returned queue."""
    answers: queue.Queue = queue.Queue()
    threading.Thread(
        target=lambda: answers.put(client.query_novelty(novelty_query(run), timeout)),
        daemon=True,
    ).start()
    return answers


def test_a_query_whose_caller_stopped_waiting_is_dropped_unanswered(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    archive, client = bus.ArchiveBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    entered, release, calls = threading.Event(), threading.Event(), []

    def slow(query: wire.NoveltyQuery) -> wire.NoveltyReply:
        calls.append(query)
        entered.set()
        release.wait(WAIT)
        return reply(run)

    archive.serve_novelty(slow)
    first = ask_in_background(client, run, WAIT)
    assert entered.wait(WAIT)
    abandoned = ask_in_background(client, run, 0.3)  # waits behind the first, then gives up
    assert abandoned.get(timeout=WAIT) is None
    # The archive's deadline runs from when the query reached it, a little after the client
    # sent it: let that pass too before the thread is freed to take the query.
    time.sleep(0.3)
    release.set()
    assert first.get(timeout=WAIT) == reply(run)
    wait_until = time.monotonic() + WAIT
    while not archive.expired and time.monotonic() < wait_until:
        time.sleep(0.02)
    assert archive.expired == {"novelty": 1} and len(calls) == 1
    archive.close()
    client.close()


def test_a_full_backlog_answers_busy_and_serving_threads_work_side_by_side(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    archive, client = bus.ArchiveBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    inside, release = threading.Semaphore(0), threading.Event()

    def parallel(query: wire.NoveltyQuery) -> wire.NoveltyReply:
        if not release.is_set():  # the first two stay inside until released
            inside.release()
            release.wait(WAIT)
        return reply(run)

    archive.serve_novelty(parallel, workers=2, backlog=1)
    answers = []
    for _ in range(2):  # the second enters while the first is still inside: two threads
        answers.append(ask_in_background(client, run, WAIT))
        assert inside.acquire(timeout=WAIT)
    answered: queue.Queue = queue.Queue()
    for _ in range(2):  # one waits in the backlog, the other finds it full
        threading.Thread(
            target=lambda: answered.put(client.query_novelty(novelty_query(run), 2 * WAIT)),
            daemon=True,
        ).start()
    busy = answered.get(timeout=WAIT)
    assert isinstance(busy, wire.Error) and busy.reason.startswith(wire.BUSY), busy
    assert archive.busy == {"novelty": 1}
    release.set()
    assert [a.get(timeout=WAIT) for a in answers] == [reply(run)] * 2
    assert answered.get(timeout=2 * WAIT) == reply(run)
    archive.close()
    client.close()


def test_a_claim_must_name_the_worker_of_its_key(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    claims: list[wire.Claim] = []

    def grant(claim: wire.Claim) -> wire.Grant:
        claims.append(claim)
        return wire.Grant(run=run, job_id=claim.job_id, task_ids=[], lease_s=1.0)

    master.serve_claims(grant)
    assert worker.wait_for_master(WAIT)
    assert isinstance(worker.claim(3, 1), wire.Grant)  # on nsres/R/claim/w1
    forged = wire.Claim(run=run, worker="w1", job_id=3, max_tasks=1).to_bytes()
    (answer,) = list(sessions[1].get(wire.claim_key(run, "w2"), payload=forged, timeout=WAIT))
    error = wire.Error.from_bytes(answer.err.payload.to_bytes())
    assert "claim for worker 'w1' on the key of 'w2'" in error.reason
    assert [c.worker for c in claims] == ["w1"] and master.rejected == {"claim": 1}
    master.close()
    worker.close()


def test_a_valid_answer_wins_over_an_error(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    spec = wire.Spec(run=run, config={}, num_params=4, ref_batch=None, created=1.0)
    liar, honest = bus.MasterBus(sessions[0], run), bus.MasterBus(sessions[0], run)
    liar.serve_spec(lambda: wire.Error(run=run, reason="go away"))
    honest.serve_spec(lambda: spec)
    worker = bus.WorkerBus(sessions[1], run, "w1")
    assert worker.fetch_spec(WAIT) == spec
    for client in (liar, honest, worker):
        client.close()


def test_results_too_large_or_on_another_workers_key_are_refused(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    master, worker = bus.MasterBus(sessions[0], run), bus.WorkerBus(sessions[1], run, "w1")
    results: queue.Queue[wire.Result] = queue.Queue()
    forged: queue.Queue[tuple[str, str]] = queue.Queue()
    master.on_result(results.put, 2000, lambda r, key: forged.put((r.worker, key)))
    assert worker.wait_result_listener(WAIT)

    def result(worker_id: str, bc: np.ndarray) -> bytes:
        return a_result(run=run, worker=worker_id, bc=bc).to_bytes()

    key = wire.result_key(run, "w1")
    sessions[1].put(key, result("w1", np.zeros(1000, np.float32)))  # 4 kB > 2000 bytes
    sessions[1].put(key, result("w2", np.zeros(4, np.float32)))
    sessions[1].put(key, result("w1", np.zeros(4, np.float32)))  # sentinel
    assert results.get(timeout=WAIT).worker == "w1" and results.empty()
    assert forged.get(timeout=WAIT) == ("w2", key)
    assert master.rejected == {"result": 2}
    master.close()
    worker.close()


def test_a_done_status_is_confirmed_with_the_master(
    sessions: tuple[zenoh.Session, zenoh.Session], run: str
) -> None:
    worker = bus.WorkerBus(sessions[1], run, "w1")
    assert worker.master_says_done(0.5) is True  # nobody serves the run
    master = bus.MasterBus(sessions[0], run)
    answer: list[wire.Job | wire.Error | None] = [None]
    master.serve_current_job(lambda: answer[0])
    assert worker.master_says_done(WAIT) is None  # served, but no job yet
    answer[0] = a_job(run=run, job_id=1)
    assert worker.master_says_done(WAIT) is False
    answer[0] = wire.Error(run=run, reason=f"{wire.RUN_OVER}: no more jobs")
    assert worker.master_says_done(WAIT) is True
    master.close()
    worker.close()


@pytest.mark.parametrize(
    ("attachment", "seconds"),
    [
        (None, bus.DEFAULT_DEADLINE),
        (b"2.5", 2.5),
        (b"junk", bus.DEFAULT_DEADLINE),
        (b"nan", bus.DEFAULT_DEADLINE),
        (b"-3", 0.0),
        (b"1e9", bus.MAX_DEADLINE),
        (b"2.5;worker-7", 2.5),
    ],
)
def test_a_query_states_its_own_deadline(attachment: bytes | None, seconds: float) -> None:
    class FakeQuery:
        def __init__(self) -> None:
            self.attachment = None if attachment is None else zenoh.ZBytes(attachment)

    deadline, sender = bus.query_deadline(FakeQuery(), 100.0)  # type: ignore[arg-type]
    assert deadline == 100.0 + seconds
    assert sender == ("worker-7" if attachment and b";" in attachment else "")
    capped, _ = bus.query_deadline(FakeQuery(), 100.0, longest=1.0)  # type: ignore[arg-type]
    assert capped == 100.0 + min(seconds, 1.0)


def test_limit_rx_only_lowers_the_message_limit() -> None:
    conf = config()
    assert bus.limit_rx(conf, 2**20) == 2**20
    assert bus.limit_rx(conf, 2**30) == 2**20  # never raised again
    assert bus.limit_rx(conf, 10) == 2**16  # a floor: control messages still fit
