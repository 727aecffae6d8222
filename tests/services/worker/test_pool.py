"""A following worker's pool of runs against masters in this process (no processes): two
runs served at once, each episode as the run alone would have it; a rogue that says it is
the newest and grants for ever does not capture the worker; a run whose master goes is
left, one whose spec cannot be built is refused, and the others go on."""

from __future__ import annotations

import itertools
import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from common import wire
from common.algorithm.tasks import Phase
from services.worker.loop import WorkerSettings
from services.worker.pool import Pool
from tests.support.masters import JobMaster, cartpole
from tests.support.waiting import wait_for

pytestmark = pytest.mark.usefixtures("no_nsres_environment")


@dataclass
class Served:
    """A pool serving on the test's second session, in a thread."""

    pool: Pool
    thread: threading.Thread

    def stop(self) -> None:
        """SIGTERM's way: the event, then the pool told."""
        self.pool.stopping.set()
        self.pool.stop()
        self.thread.join(15.0)
        assert not self.thread.is_alive()


@pytest.fixture
def serve(sessions: tuple[zenoh.Session, zenoh.Session]) -> Iterator[object]:
    """Start a pool (settings overrides as keywords); stopped at teardown."""
    started: list[Served] = []

    def start(**overrides: object) -> Served:
        settings = WorkerSettings(follow=True, query_timeout_s=2.0, idle_poll_s=0.1,
                                  **overrides)  # type: ignore[arg-type]  # fmt: skip
        pool = Pool(sessions[1], settings, "w1", threading.Event())
        served = Served(pool, threading.Thread(target=pool.serve, daemon=True))
        served.thread.start()
        started.append(served)
        return served

    yield start
    for served in started:
        if served.thread.is_alive():
            served.stop()


def switches(*masters: JobMaster) -> int:
    """How often the run of consecutive results changes, in the order they came."""
    merged = sorted((t, m.spec.run) for m in masters for t, _ in m.results)
    return sum(a[1] != b[1] for a, b in itertools.pairwise(merged))


def outcomes(master: JobMaster) -> list[tuple[float, int]]:
    """(return, length) of each task, in task order, from the first result of each."""
    first: dict[int, wire.Result] = {}
    for _, result in master.results:
        first.setdefault(result.task_id, result)
    return [(first[i].episode_return, first[i].length) for i in sorted(first)]


def test_two_runs_are_served_at_once_each_as_it_would_be_alone(sessions, serve) -> None:
    a = JobMaster(sessions[0], cartpole("pool-a", 0), tasks=12)
    b = JobMaster(sessions[0], cartpole("pool-b", 1), tasks=12)
    served = serve()
    wait_for(lambda: a.done and b.done, 60, "both runs' tasks to be played")
    assert switches(a, b) >= 8, switches(a, b)  # turns in between, not one run then the other
    assert outcomes(a) == a.alone() and outcomes(b) == b.alone()
    assert {r.worker for m in (a, b) for _, r in m.results} == {"w1"}
    served.stop()
    assert served.pool.workers == {} and served.pool.share.runs() == []
    assert served.pool.episodes >= 24


def test_a_rogue_that_says_it_is_the_newest_and_grants_for_ever_gets_only_its_share(
    sessions, serve
) -> None:
    """Same θ and episode seeds in both runs: equal turns are equal time."""
    rogue = JobMaster(sessions[0], cartpole("pool-rogue", 2), tasks=12, endless=True,
                      created=1e12)  # fmt: skip
    honest = JobMaster(sessions[0], cartpole("pool-honest", 2), tasks=12)
    serve()
    wait_for(lambda: honest.done, 60, "the honest run's tasks, beside the rogue's")
    last = max(t for t, _ in honest.results)
    meanwhile = sum(t <= last for t, _ in rogue.results)
    assert 6 <= meanwhile <= 18, meanwhile  # about one rogue task per honest one, not all
    assert outcomes(honest) == honest.alone()


def test_a_run_whose_master_goes_is_left_and_the_other_goes_on(sessions, serve, caplog) -> None:
    a = JobMaster(sessions[0], cartpole("pool-gone", 4), tasks=3, endless=True)
    b = JobMaster(sessions[0], cartpole("pool-stays", 5), tasks=3, endless=True)
    served = serve()
    wait_for(lambda: a.results and b.results, 60, "both runs to be served")
    with caplog.at_level(logging.INFO, logger="nsres.worker"):
        a.close()
        wait_for(lambda: "pool-gone" not in served.pool.workers, 20, "the run to be left")
        count = len(b.results)
        wait_for(lambda: len(b.results) > count + 3, 20, "the other run to go on")
    assert any("run pool-gone ended (its master left)" in r.message for r in caplog.records)
    assert list(served.pool.workers) == ["pool-stays"]


def test_a_spec_that_cannot_be_built_is_refused_once_and_the_others_served(
    sessions, serve, caplog
) -> None:
    broken = JobMaster(sessions[0], cartpole("pool-broken", 6), tasks=3)
    spec = broken.spec  # a θ length the run's policy does not have
    broken.spec = wire.Spec(run=spec.run, config=spec.config, num_params=spec.num_params + 1,
                            ref_batch=spec.ref_batch, created=spec.created)  # fmt: skip
    good = JobMaster(sessions[0], cartpole("pool-good", 7), tasks=6)
    with caplog.at_level(logging.WARNING, logger="nsres.worker"):
        served = serve()
        wait_for(lambda: good.done, 60, "the good run's tasks")
        wait_for(lambda: served.pool.itinerary.over, 10, "the broken run to be refused")
    said = [r.message for r in caplog.records if "cannot serve run pool-broken" in r.message]
    assert len(said) == 1 and "params" in said[0], said
    assert not broken.results and "pool-broken" not in served.pool.workers


def test_a_run_whose_env_fails_to_build_is_refused_and_the_worker_serves_the_others(
    sessions, serve, caplog, tmp_path, monkeypatch
) -> None:
    """An env module of the researcher's own (--allow-entry-points) that raises what no one
    foresaw, not a ValueError: that run is refused, the worker and its other runs go on."""
    (tmp_path / "nsres_pool_broken_env.py").write_text('raise KeyError("no data file")\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    broken = JobMaster(sessions[0], cartpole("pool-env", 10), tasks=3)
    spec = broken.spec
    config = {**spec.config, "env": {**spec.config["env"], "id": "nsres_pool_broken_env:B-v0"}}
    broken.spec = wire.Spec(run=spec.run, config=config, num_params=spec.num_params,
                            ref_batch=spec.ref_batch, created=spec.created)  # fmt: skip
    good = JobMaster(sessions[0], cartpole("pool-fine", 11), tasks=6)
    with caplog.at_level(logging.WARNING, logger="nsres.worker"):
        served = serve(allow_entry_points=True)
        wait_for(lambda: good.done, 60, "the good run's tasks")
        wait_for(lambda: served.pool.itinerary.over, 10, "the broken run to be refused")
    assert served.thread.is_alive()
    said = [r for r in caplog.records if "cannot serve run pool-env" in r.message]
    assert len(said) == 1 and "KeyError: 'no data file'" in said[0].message, said
    assert said[0].exc_info is not None  # the env's own code failed: where, for its author
    assert not broken.results and "pool-env" not in served.pool.workers


def novelty_answers(session: zenoh.Session, run: str) -> zenoh.Queryable:
    """An archive of run that answers every novelty query with KNN 1, LID 2."""

    def answer(query: zenoh.Query) -> None:
        asked = wire.NoveltyQuery.from_bytes(query.payload.to_bytes())  # type: ignore[union-attr]
        ones = np.ones(len(asked.bcs))
        reply = wire.NoveltyReply(run=run, version=asked.version, knn=ones, lid=2 * ones)
        query.reply(query.key_expr, reply.to_bytes())

    return session.declare_queryable(wire.novelty_key(run), answer)


def test_a_run_whose_archive_is_gone_does_not_hold_up_the_other_runs(sessions, serve) -> None:
    """Its episode waits for the archive's novelty in later turns of that run, not in one
    turn that blocks the worker; the archive back, the run goes on where it was."""
    stalled = JobMaster(sessions[0], cartpole("pool-noarchive", 12), tasks=4, phase=Phase.TRAIN)
    other = JobMaster(sessions[0], cartpole("pool-beside", 13), tasks=8)
    served = serve()
    wait_for(lambda: other.done, 30, "the other run's tasks, its archive aside")
    assert not stalled.results and "pool-noarchive" in served.pool.workers
    archive = novelty_answers(sessions[0], "pool-noarchive")
    wait_for(lambda: stalled.done, 30, "the run's tasks, once its archive is back")
    archive.undeclare()
    assert {(r.knn, r.lid) for _, r in stalled.results} == {(1.0, 2.0)}
    assert outcomes(stalled) == stalled.alone()


def test_with_room_for_one_run_the_next_is_joined_when_the_first_ends(sessions, serve) -> None:
    first = JobMaster(sessions[0], cartpole("pool-one", 8), tasks=4)
    second = JobMaster(sessions[0], cartpole("pool-two", 9), tasks=4)
    served = serve(max_runs=1)
    wait_for(lambda: first.done or second.done, 60, "one run's tasks")
    assert not (first.results and second.results)  # one run at a time
    done, other = (first, second) if first.done else (second, first)
    done.close()
    wait_for(lambda: other.done, 60, "the other run, joined in the room left")
    assert len(served.pool.workers) <= 1


def test_runs_with_the_same_noise_table_share_one_copy_until_the_last_goes() -> None:
    import gc

    from services.worker.pool import NoiseTables

    tables = NoiseTables()
    one, two = cartpole("n1", 0), cartpole("n2", 1)  # a sweep's runs: other seeds, same table
    other = one.replace(**{"strategy.noise_table_size": 50_000})
    shared = tables.of(one)
    assert tables.of(two) is shared and tables.of(other) is not shared
    del shared
    gc.collect()
    assert len(tables._tables) == 0  # freed with the last run that used it
