"""The master's reporter: where a generation's time went, row counters, drops and the bar."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from common.algorithm.tasks import Phase
from services.master.reporter import (
    LOGGED_DROPS,
    Drops,
    Increments,
    Progress,
    Stopwatch,
    best_so_far,
    summary,
)


class FakeClock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_the_update_is_the_time_from_a_train_job_to_the_next_eval_job() -> None:
    clock = FakeClock()
    watch = Stopwatch(clock)
    watch.job_starts(Phase.EVAL)  # no train job before: no update
    watch.job_ends(Phase.EVAL)
    clock.now += 5
    watch.job_starts(Phase.TRAIN)
    clock.now += 1
    watch.job_ends(Phase.TRAIN)
    clock.now += 2.5
    watch.job_starts(Phase.EVAL)
    clock.now += 7
    watch.job_starts(Phase.EVAL)  # counted once
    assert watch.seconds["update"] == 2.5


def test_timing_adds_a_blocks_seconds_even_when_it_raises() -> None:
    clock = FakeClock()
    watch = Stopwatch(clock)
    with watch.timing("archive"):
        clock.now += 2
    with pytest.raises(RuntimeError), watch.timing("archive"):
        clock.now += 3
        raise RuntimeError
    assert watch.seconds["archive"] == 5


def test_timings_are_the_seconds_spent_since_the_mark() -> None:
    clock = FakeClock()
    watch = Stopwatch(clock)
    with watch.timing("waiting"):
        clock.now += 4  # before the mark: not this generation's
    mark = watch.mark()
    with watch.timing("waiting"):
        clock.now += 1
    with watch.timing("archive"):
        clock.now += 2
    clock.now += 0.5
    timings = watch.timings(mark, generation=3, checkpoint_s=0.25)
    assert (timings.generation, timings.wall_s, timings.checkpoint_s) == (3, 3.5, 0.25)
    assert (timings.waiting_s, timings.archive_s, timings.update_s) == (1, 2, 0)


def test_timings_give_the_cpu_of_the_waiting_and_the_train_jobs_pending_time() -> None:
    clock, cpu = FakeClock(), FakeClock()
    watch = Stopwatch(clock, cpu)
    with watch.timing("waiting"):
        cpu.now += 9  # before the mark: not this generation's
    watch.add("train_pending", 4)
    mark = watch.mark()
    with watch.timing("waiting"):
        clock.now += 2
        cpu.now += 0.5
    with watch.timing("archive"):
        cpu.now += 3  # not waiting
    watch.add("train_pending", 1.5)
    timings = watch.timings(mark, generation=1, checkpoint_s=0.0)
    assert (timings.waiting_s, timings.waiting_cpu_s, timings.train_pending_s) == (2, 0.5, 1.5)


def test_each_row_gets_the_counters_growth_since_the_last() -> None:
    rows = Increments()
    assert rows.since_last({"dropped": 2, "reassigned": 0}) == {"dropped": 2, "reassigned": 0}
    assert rows.since_last({"dropped": 5, "reassigned": 1}) == {"dropped": 3, "reassigned": 1}
    assert rows.since_last({"dropped": 5, "reassigned": 1}) == {"dropped": 0, "reassigned": 0}


def test_drops_log_the_first_few_of_each_kind_per_job(caplog: pytest.LogCaptureFixture) -> None:
    drops = Drops()
    with caplog.at_level(logging.INFO, logger="nsres.master"):
        for task in range(LOGGED_DROPS + 3):
            drops.drop(7, task, "w1", f"invalid: length {task}")
        drops.drop(7, 0, "w2", "duplicate")
        drops.new_job()
        drops.drop(8, 0, "w1", "invalid: again")
    lines = [r.getMessage() for r in caplog.records]
    invalid = [line for line in lines if "invalid" in line]
    assert len(invalid) == LOGGED_DROPS + 1  # the first job's few, and the next job's first
    assert invalid[0] == "dropped result job 7 task 0 from w1: invalid: length 0"
    assert invalid[LOGGED_DROPS - 1].endswith("(more of these in this job are only counted)")
    assert "dropped result job 7 task 0 from w2: duplicate" in lines
    drops.add(4)
    assert drops.total == LOGGED_DROPS + 3 + 2 + 4


def test_the_best_so_far_is_zero_before_any_return() -> None:
    assert best_so_far(-np.inf, []) == 0.0
    assert best_so_far(-np.inf, [-3.0, -1.0]) == -1.0
    assert best_so_far(9.0, [2.0, 3.0]) == 9.0
    assert best_so_far(1.0, [2.5]) == 2.5


def test_a_disabled_bar_refreshes_at_most_twice_a_second() -> None:
    bar = Progress(4, "gen 0 train", enabled=False)
    assert bar.due() and not bar.due()
    bar.show(done=2, steps=100, workers=3)
    bar.close()  # a disabled bar takes updates and closes without a terminal


def test_summary_line_has_returns_eval_novelty_and_archive() -> None:
    metrics = {
        "generation": 4, "parent": 1, "return_max": 30.0, "return_mean": 12.5,
        "eval_return": 20.0, "best_eval_return": 25.0, "knn_mean": 3.5, "lid_mean": 1.25,
        "archive_size": 8, "episodes": 10, "timesteps": 200, "wall_s": 2.0,
    }  # fmt: skip
    line = summary(metrics)
    for part in ("gen   4", "return max 30.0 mean 12.5", "eval 20.0 (best eval 25.0)", "knn 3.5",
                 "lid 1.25", "archive 8", "100 steps/s"):  # fmt: skip
        assert part in line
