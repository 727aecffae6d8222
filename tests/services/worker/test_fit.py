"""A worker checks a spec from the bus before it builds anything for it: a noise table above
its limit, more memory than the machine has, an env that would import a module or that it
does not know are each refused in one line, and a following worker goes on to other runs."""

from __future__ import annotations

import logging
import threading

import pytest
import zenoh

from common import wire
from common.bus import MasterBus, open_session, zenoh_config
from common.config import load_config
from common.protocols.following import Itinerary
from services.master.spec import make_spec
from services.processes import free_port
from services.worker import fit
from services.worker.loop import WorkerSettings
from services.worker.main import join_run
from tests.conftest import CARTPOLE
from tests.support.messages import older


@pytest.fixture
def sessions():
    """Two peer sessions linked over loopback, closed afterwards."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(zenoh_config("peer", listen=[endpoint]), "a")
    b = open_session(zenoh_config("peer", connect=[endpoint]), "b")
    yield a, b
    b.close()
    a.close()
    for thread in threading.enumerate():  # their "lost peer" lines are logged in the test,
        if thread.name in ("nsres-links-a", "nsres-links-b"):  # not after its log is closed
            thread.join(timeout=5.0)


def spec(run: str = "ok", **overrides: object):
    """The spec of a tiny CartPole run, with config overrides written into it as a rogue
    master would (the config is not built, so no table is allocated)."""
    good, _ = make_spec(load_config(None, {**CARTPOLE, "run.run_id": run}))
    config = good.config
    for dotted, value in overrides.items():
        section, field = dotted.split(".")
        config[section][field] = value
    return good


def test_a_fitting_spec_is_taken() -> None:
    assert fit.refusal(spec(), max_noise_table=2**28) is None


@pytest.mark.parametrize(
    ("overrides", "why"),
    [
        ({"strategy.noise_table_size": 2**31}, "above this worker's --max-noise-table"),
        ({"env.id": "os:system"}, "names a module to import"),
        ({"env.id": "NoSuchGame-v9"}, "neither an ALE game nor a registered gymnasium id"),
        ({"novelty.k": 0}, "its config does not load"),
    ],
)
def test_a_spec_that_asks_too_much_is_refused(overrides: dict, why: str) -> None:
    assert why in (fit.refusal(spec(**overrides), max_noise_table=2**28) or "")


def test_entry_points_and_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    assert "names a module" not in (
        fit.refusal(spec(**{"env.id": "os:system"}), 2**28, allow_entry_points=True) or ""
    )
    monkeypatch.setattr(fit, "available_mb", lambda: 10.0)
    assert "needs about" in (fit.refusal(spec(**{"strategy.noise_table_size": 2**24}), 2**28) or "")


def test_a_following_worker_skips_a_rogue_run_and_says_so_once(
    sessions: tuple[zenoh.Session, zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    rogue = spec("rogue", **{"strategy.noise_table_size": 2**31})
    master = MasterBus(sessions[0], "rogue")
    master.serve_spec(lambda: rogue)
    stopping = threading.Event()
    timer = threading.Timer(3.0, stopping.set)
    timer.start()
    settings = WorkerSettings(follow=True, query_timeout_s=0.5)
    with caplog.at_level(logging.WARNING, logger="nsres.worker"):
        joined = join_run(sessions[1], settings, "w1", stopping, Itinerary(True))
    timer.cancel()
    master.close()
    assert joined is None  # it kept looking instead of joining (and building) the rogue run
    said = [r.message for r in caplog.records if "not serving run rogue" in r.message]
    assert len(said) == 1 and "--max-noise-table" in said[0], said


def test_a_worker_says_once_that_a_run_of_another_nsres_version_is_unreadable(
    sessions: tuple[zenoh.Session, zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    payload = older(spec("old"))
    served = sessions[0].declare_queryable(
        wire.spec_key("old"), lambda query: query.reply(wire.spec_key("old"), payload)
    )
    stopping = threading.Event()
    timer = threading.Timer(3.0, stopping.set)
    timer.start()
    settings = WorkerSettings(run="old", query_timeout_s=0.5)
    with caplog.at_level(logging.INFO):
        joined = join_run(sessions[1], settings, "w1", stopping, Itinerary(False))
    timer.cancel()
    served.undeclare()
    assert joined is None
    said = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert said == [
        "worker w1: cannot serve run old: its master's spec is unreadable: unsupported schema"
        " version 1 (this build speaks v2); a run's services and the tools that attach to it"
        " must run one nsres version"
    ], said
    assert any("no run old on the bus yet; waiting" in r.getMessage() for r in caplog.records)
