"""nsres spy, nsres status and the zenoh-cli msgpack decoder, against real processes.

A module-wide live run (router, archive, master, one worker; CartPole with a generation
budget far beyond the test, so the run is still going whenever it is looked at) is watched
by a spy started before the services.  The zenoh-cli test runs the installed ``zenoh``
command as a subprocess; a missing zenoh-cli fails the test (it is in the test extras).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import bus, wire
from services.inspection import spy, status
from services.processes import free_port
from tests.support import messages
from tests.support.bus import client_session
from tests.support.processes import ProcessGroup, nsres
from tests.support.tiers import starts_processes
from tests.support.waiting import wait_for

RUN = "spyrun"
SPY_COUNT = 60
GARBAGE = b"\xc1garbage"
GARBAGE_KEY = f"{wire.PREFIX}/{RUN}/garbage"
"""A key under the run that is of no nsres kind."""
LINE = re.compile(r"^\d\d:\d\d:\d\d\.\d{3} (?P<key>nsres/\S+) (?P<rest>.*)$")
DATA = re.compile(r"^(?P<size>\d+B|[\d.]+[kMG]B) (?P<what>.*)$")


def a_status(run: str = RUN, **fields: object) -> wire.Status:
    """A valid Status."""
    values = {
        "generation": 3,
        "phase": "train",
        "done": 2,
        "total": 10,
        "workers": 1,
        "eligible": 1,
        "archive_size": 4,
        "last_returns": [1.5, 2.0],
        "best_return": 9.0,
    }
    return wire.Status(run=run, **{**values, **fields})


def put_when_heard(session: zenoh.Session, key: str, payloads: list[bytes]) -> None:
    """Wait until a remote subscriber matches ``key``, then put each payload there."""
    publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: publisher.matching_status.matching, 20, f"a subscriber on {key}")
    for payload in payloads:
        publisher.put(payload)
    publisher.undeclare()


# ---------------------------------------------------------------------------- pure parts


def test_describe_sample_decodes_and_summarises_arrays() -> None:
    theta = np.arange(6, dtype=np.float32)
    job = messages.job(run=RUN, job_id=1, theta=theta, tasks=[wire.Task(0, 5, 1, 9)])
    payload = job.to_bytes()
    text = spy.describe_sample(wire.job_key(RUN), payload)
    assert text.startswith(f"{len(payload)}B Job run={RUN} job_id=1 ")
    assert f"theta=float32[6]#{wire.digest(theta)}" in text
    assert "foreign" not in text


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "payload is empty"),
        (b"\xc1", "not valid msgpack"),
        (b"\x93\x01\x02\x03", "expected a msgpack map"),
        (b"\x82\xa1v\x02\xa4type\xa3Foo", "unknown message type"),  # schema v2
    ],
)
def test_describe_sample_says_why_a_payload_is_undecodable(payload: bytes, reason: str) -> None:
    text = spy.describe_sample(wire.job_key(RUN), payload)
    assert text.startswith(f"{len(payload)}B undecodable: ")
    assert reason in text


def test_describe_sample_flags_a_message_for_another_run() -> None:
    text = spy.describe_sample(wire.status_key(RUN), a_status(run="other").to_bytes())
    assert "Status run=other" in text
    assert text.endswith("(foreign: message is for run other)")


def test_the_message_lines_of_docs_inspect_name_every_field_in_order() -> None:
    """docs/inspect.md's spy and zenoh-cli lines show each message as describe prints it:
    its fields, in order (its Spec line lacked bc_form)."""
    doc = (Path(__file__).parents[3] / "docs" / "inspect.md").read_text()
    shown = re.findall(r"^(?:\S+ )?nsres/\S+ (?:\S+B )?([A-Z]\w+) (.*)$", doc, flags=re.MULTILINE)
    assert {kind for kind, _ in shown} >= {"Spec", "Job", "Result", "Status"}, shown
    for kind, fields in shown:
        names = [f.name for f in dataclasses.fields(wire.MESSAGE_TYPES[kind])]
        assert re.findall(r"(?:^| )(\w+)=", fields) == names, (kind, fields)


def test_human_size() -> None:
    assert [spy.human_size(n) for n in (0, 999, 1000, 18_432, 2_500_000, 7e12)] == [
        "0B", "999B", "1kB", "18.4kB", "2.5MB", "7e+03GB",
    ]  # fmt: skip


def test_rate_table_reports_per_key_rates_and_restarts() -> None:
    table = spy.RateTable(since=100.0)
    for _ in range(4):
        table.add("nsres/r/result/w1", 250)
    table.add("nsres/r/job", 20_000)
    lines = table.report(102.0)
    assert lines[0] == "--- rates over 2.0 s: 5 messages, 21kB on 2 keys ---"
    assert lines[1].split() == ["0.5", "msg/s", "10kB/s", "nsres/r/job"]
    assert lines[2].split() == ["2.0", "msg/s", "500B/s", "nsres/r/result/w1"]
    assert table.report(103.0)[0] == "--- rates over 1.0 s: 0 messages, 0B on 0 keys ---"


def test_render_shows_every_part() -> None:
    snap = status.Snapshot(
        run=RUN,
        experiment={"env": "CartPole-v1", "algorithm": "nsr-es", "generations": 5},
        alive={"worker": ["w2", "w1"], "master": ["m"], "archive": ["a"]},
        archive_size=7,
        status=status.status_dict(a_status(last_returns=[1.0, 3.0])),
    )
    text = status.render(snap)
    assert "run          spyrun  (CartPole-v1, nsr-es, 5 generations)" in text
    assert "generation   3 of 5, phase train" in text
    assert "episodes     2 / 10 done" in text
    assert "workers      2 alive: w1, w2" in text
    assert "archive size 7 BCs" in text
    assert "last returns 1 3; mean 2, best episode so far 9" in text


def test_status_says_a_runs_master_speaks_another_nsres_version(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """A master of another wire schema answers: status names the run and why it cannot read
    it, where it said "no master answered" beside a master it listed as alive."""
    spec = wire.Spec(
        run="old", config={"env": {"id": "CartPole-v1"}}, num_params=4, ref_batch=None, created=1.0
    )
    payload = messages.older(spec)
    served = sessions[0].declare_queryable(
        wire.spec_key("old"), lambda query: query.reply(wire.spec_key("old"), payload)
    )
    try:
        offers = bus.find_runs(sessions[1], 5.0, "old")  # waits until its master is seen
        readable = bus.find_runs(sessions[1], 1.0).specs
        snap = status.snapshot(bus.ObserverBus(sessions[1]), None, 1.0)
    finally:
        served.undeclare()
    assert offers.specs == [] and set(offers.unreadable) == {"old"}, offers
    assert readable == []
    why = "unsupported schema version 1 (this build speaks v2)"
    assert snap.run == "old" and (snap.unreadable or "").startswith(why), snap
    lines = status.render(snap).splitlines()
    assert lines[0] == "run          old  (its master's spec is unreadable)"
    assert lines[1].strip().startswith(why)
    assert "must run one nsres version" in lines[1]
    assert lines[2] == "generation   ? (unreadable too)"


def test_status_shows_the_masters_status_while_the_archive_does_not_answer(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """An archive that holds its info query (stopped, stuck) takes the whole --timeout; the
    Statuses the master published meanwhile are shown, where status said "no Status from the
    master" beside them (the budget was spent, and what had come in was left unread)."""
    spec = wire.Spec(
        run=RUN, config={"env": {"id": "CartPole-v1"}}, num_params=4, ref_batch=None, created=1.0
    )
    held: list[zenoh.Query] = []  # a query kept unanswered waits for its whole timeout
    served = [
        sessions[0].declare_queryable(
            wire.spec_key(RUN), lambda query: query.reply(wire.spec_key(RUN), spec.to_bytes())
        ),
        sessions[0].declare_queryable(wire.archive_info_key(RUN), held.append),
    ]
    publishing = threading.Event()
    stop = threading.Event()

    def publish() -> None:
        while not stop.wait(0.05):
            sessions[0].put(wire.status_key(RUN), a_status(generation=7).to_bytes())
            publishing.set()

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        assert bus.find_runs(sessions[1], 5.0, RUN).specs  # the spec is seen before timing
        assert publishing.wait(5.0)
        snap = status.snapshot(bus.ObserverBus(sessions[1]), RUN, 1.0)
    finally:
        stop.set()
        publisher.join(5.0)
        for declared in served:
            declared.undeclare()
    assert held, "the archive info query never reached the stuck queryable"
    assert snap.archive_size is None
    assert snap.status is not None and snap.status["generation"] == 7, snap
    assert "generation   7, phase train" in status.render(snap)


def test_msgpack_decoder_is_registered_for_zenoh_cli() -> None:
    found = {e.name: e.value for e in entry_points(group="zenoh_cli.codecs.decoders")}
    assert found.get("msgpack") == "common.wire:zenoh_cli_decoder"
    decoder = entry_points(group="zenoh_cli.codecs.decoders")["msgpack"].load()
    assert decoder("nsres/r/status", a_status().to_bytes()).startswith(f"Status run={RUN} ")
    assert decoder("nsres/r/status", b"\xc1").startswith("<rejected: not valid msgpack")
    assert decoder(wire.status_key(RUN), a_status().to_bytes()).endswith("best_return=9")
    flagged = decoder(wire.status_key("other"), a_status().to_bytes())  # as the spy does
    assert flagged.endswith(f"best_return=9  (foreign: message is for run {RUN})"), flagged


# ---------------------------------------------------------------------------- nothing there


@pytest.fixture
@starts_processes
def empty_router(tmp_path: Path) -> Iterator[tuple[ProcessGroup, str]]:
    """A router process with nothing else on it."""
    procs = ProcessGroup(tmp_path / "logs")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        procs.start("router", nsres("router", "--listen", endpoint))
        procs.wait_log("router", "router listening", 30)
        yield procs, endpoint
    finally:
        procs.stop_all()


def run_cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    """Run one nsres command to completion."""
    return subprocess.run(
        nsres(*args), capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL
    )


@pytest.mark.process
def test_status_and_spy_say_clearly_that_no_router_answers() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    done = run_cli("status", "--mode", "client", "--connect", endpoint, "--timeout", "1")
    assert done.returncode == 1, done
    assert f"nsres status: no router answered at {endpoint} within 1 s" in done.stderr
    done = run_cli("spy", "--mode", "client", "--connect", endpoint, "--duration", "1")
    assert done.returncode == 1, done
    assert f"nsres spy: no router answered at {endpoint} within 1 s" in done.stderr
    assert done.stdout == ""


def test_status_says_clearly_that_no_run_is_on_the_bus(
    empty_router: tuple[ProcessGroup, str],
) -> None:
    _, endpoint = empty_router
    doc = " ".join((Path(__file__).parents[3] / "docs" / "inspect.md").read_text().split())
    done = run_cli("status", "--mode", "client", "--connect", endpoint, "--timeout", "3")
    assert done.returncode == 1, done
    assert "nsres status: no nsres run on the bus: no master answered on nsres/*/spec" in (
        done.stderr
    )
    assert f"`{done.stderr.strip()}`" in doc  # docs/inspect.md quotes it as it is
    done = run_cli("status", "--mode", "client", "--connect", endpoint, "--run", "nope")
    assert done.returncode == 1, done
    assert "nothing on the bus answered for run nope" in done.stderr
    assert f"`{done.stderr.strip().replace('nope', 'ID')}`" in doc


def test_spy_stops_after_its_duration_on_a_quiet_bus(
    empty_router: tuple[ProcessGroup, str],
) -> None:
    _, endpoint = empty_router
    done = run_cli("spy", "--mode", "client", "--connect", endpoint, "--duration", "1", "--rates")
    assert done.returncode == 0, done
    assert done.stdout.splitlines()[-1].endswith("0 messages, 0B on 0 keys ---")


# ---------------------------------------------------------------------------- zenoh-cli


def zenoh_cli() -> str:
    """Path of the zenoh-cli ``zenoh`` command; fails (not skips) when it is missing."""
    path = shutil.which("zenoh", path=str(Path(sys.executable).parent)) or shutil.which("zenoh")
    if path is None:
        pytest.fail(
            "zenoh-cli is not installed (no `zenoh` command next to this Python or on PATH): "
            "pip install 'zenoh-cli==0.7.0', which the project's test extras include"
        )
    return path


def test_zenoh_cli_prints_decoded_messages(empty_router: tuple[ProcessGroup, str]) -> None:
    procs, endpoint = empty_router
    argv = [
        zenoh_cli(), "--mode", "client", "--connect", endpoint,
        "--cfg", "scouting/multicast/enabled:false",
        "subscribe", "-k", wire.all_keys(), "--decoder", "msgpack", "--line", "{key} {value}",
    ]  # fmt: skip
    procs.start("zenoh-cli", argv, stderr_apart=True)
    session = client_session(endpoint)
    try:
        put_when_heard(session, wire.status_key(RUN), [a_status().to_bytes()])
        put_when_heard(session, wire.job_key(RUN), [GARBAGE])
        lines = wait_for(
            lambda: (t := procs.log("zenoh-cli")).count("\n") >= 2 and t.splitlines(),
            20,
            lambda: f"two lines from zenoh-cli\n{procs.tails()}",
        )
    finally:
        session.close()
    assert lines[0].startswith(f"{wire.status_key(RUN)} Status run={RUN} generation=3 phase=train ")
    assert "last_returns=[1.5, 2]" in lines[0]
    assert lines[1].startswith(f"{wire.job_key(RUN)} <rejected: not valid msgpack")


# ---------------------------------------------------------------------------- a live run


@dataclass
class Live:
    """A run in progress and the spy that watched it start."""

    procs: ProcessGroup
    endpoint: str
    root: Path

    @property
    def client(self) -> list[str]:
        """Options that connect a command to the router."""
        return ["--mode", "client", "--connect", self.endpoint]


@pytest.fixture(scope="module")
@starts_processes
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    """Router, spy, archive, master and worker spy-w1 of a run that outlasts the tests."""
    root = tmp_path_factory.mktemp("live")
    procs = ProcessGroup(root / "logs")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    live = Live(procs, endpoint, root)
    runs = str(root / "runs")
    session = None
    try:
        procs.start("router", nsres("router", "--listen", endpoint))
        procs.wait_log("router", "router listening", 30)
        spy_argv = nsres("spy", *live.client, "--count", str(SPY_COUNT), "--duration", "50",
                         "--rates", "--interval", "1")  # fmt: skip
        procs.start("spy", spy_argv, stderr_apart=True)
        session = client_session(endpoint)
        put_when_heard(session, GARBAGE_KEY, [GARBAGE])
        put_when_heard(session, wire.status_key(RUN), [a_status(run="other").to_bytes()])
        procs.start("archive", nsres("archive", *live.client, "--run", RUN, "--data-dir", runs))
        procs.start("worker", nsres("worker", *live.client, "--run", RUN, "--worker-id", "spy-w1"))
        procs.start(
            "master",
            nsres("master", *live.client, "--run-id", RUN, "--out-dir", runs, "--no-progress",
                  "--set", "env.id=CartPole-v1", "--set", "strategy.population=10",
                  "--set", "strategy.noise_table_size=100000", "--set", "run.generations=100000"),
        )  # fmt: skip
        yield live
    finally:
        if session is not None:
            session.close()
        if "worker" in procs.procs:  # first, while the master still answers its claims
            procs.stop("worker")
        procs.stop_all()


def spy_lines(live: Live) -> list[str]:
    """The spy's output once it has stopped by itself."""
    code = live.procs.wait_exit("spy", 55)
    assert code == 0, live.procs.tails()
    return live.procs.log("spy").splitlines()


def test_spy_prints_one_readable_line_per_message(live: Live) -> None:
    lines = spy_lines(live)
    events = [LINE.match(line) for line in lines if not line.startswith(("---", " "))]
    assert all(events), [line for line in lines if not LINE.match(line)][:5]
    data = [m for m in events if m and "liveliness: " not in m["rest"]]
    assert len(data) == SPY_COUNT  # --count N stops after exactly N messages
    assert all(DATA.match(m["rest"]) for m in data), [m["rest"] for m in data][:3]
    by_key: dict[str, list[str]] = {}
    for m in data:
        by_key.setdefault(m["key"], []).append(DATA.match(m["rest"])["what"])

    garbage = spy.describe_sample("k", GARBAGE).split(" ", 1)[1]
    assert garbage.startswith("undecodable: not valid msgpack")
    assert by_key[GARBAGE_KEY] == [garbage]
    assert by_key[wire.status_key(RUN)][0].endswith("(foreign: message is for run other)")
    spec = by_key[wire.spec_key(RUN)][0]
    assert re.fullmatch(rf"Spec run={RUN} config=\{{\d+ keys\}}#[0-9a-f]{{8}} num_params=\d+ "
                        r"ref_batch=None created=\S+ bc_form='float32\[4\]'",
                        spec), spec  # fmt: skip
    num_params = int(re.search(r"num_params=(\d+)", spec)[1])
    jobs = by_key[wire.job_key(RUN)]
    assert all(re.search(rf" theta=float32\[{num_params}\]#[0-9a-f]{{8}} ", j) for j in jobs)
    assert jobs[0].startswith(f"Job run={RUN} job_id=0 generation=0 phase=init ")
    results = by_key[wire.result_key(RUN, "spy-w1")]
    assert all(r.startswith(f"Result run={RUN} worker=spy-w1 ") for r in results)
    assert all(re.search(r" bc=float32\[4\]#[0-9a-f]{8}\(16B\) ", r) for r in results)

    alive = {m["key"].split("/")[3] for m in events if m and m["rest"] == "liveliness: alive"}
    assert alive == {"master", "archive", "worker"}
    rates = [line for line in lines if line.startswith("--- rates over ")]
    assert rates, lines[-5:]
    assert any(line.endswith(f"  nsres/{RUN}/result/spy-w1") for line in lines if "msg/s" in line)


def live_status(live: Live) -> dict:
    """``nsres status --json`` once the master reports returns of a training generation."""

    def ask() -> dict | None:
        done = run_cli("status", *live.client, "--json")
        if done.returncode != 0:
            return None
        snap = json.loads(done.stdout)
        good = snap["status"] and snap["status"]["last_returns"] and snap["alive"].get("worker")
        return snap if good else None

    return wait_for(ask, 45, lambda: f"a status with returns\n{live.procs.tails()}")


def test_status_reports_the_live_run(live: Live) -> None:
    snap = live_status(live)
    assert snap["run"] == RUN  # found without --run: the newest run on the bus
    assert snap["experiment"]["env"] == "CartPole-v1"
    assert snap["experiment"]["population"] == 10
    assert snap["experiment"]["generations"] == 100000
    assert snap["alive"]["worker"] == ["spy-w1"]
    assert len(snap["alive"]["master"]) == 1
    assert len(snap["alive"]["archive"]) == 1
    assert snap["archive_size"] >= 3  # the initial meta-population is in the archive
    progress = snap["status"]
    assert progress["phase"] in ("init", "train", "eval")
    assert 0 <= progress["done"] <= progress["total"]
    returns = progress["last_returns"]
    assert all(1 <= r <= 500 and math.isfinite(r) for r in returns)  # CartPole-v1 episodes
    assert progress["best_return"] >= max(returns)

    done = run_cli("status", *live.client, "--run", RUN)
    assert done.returncode == 0, done
    assert done.stdout.startswith(f"run          {RUN}  (CartPole-v1, nsr-es, ")
    assert "workers      1 alive: spy-w1\n" in done.stdout
    assert re.search(r"^archive size \d+ BCs$", done.stdout, re.M), done.stdout
    assert re.search(r"^generation   \d+ of 100000, phase \w+$", done.stdout, re.M)
