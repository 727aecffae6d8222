"""The secured bus of deploy/security/: TLS, user/password authentication and the ACL.

Certificates, passwords and filled-in configs are made by deploy/security/make-certs.sh into
tmp, and one real ``nsres router`` process runs the shipped router config on a loopback
``tls/`` endpoint.  Clients are real processes (nsres services, status, spy) or sessions
opened in this process with the shipped client configs.  Every negative check is paired
with the same action by someone allowed, so a check that passed only because nothing
happened would fail.
"""

from __future__ import annotations

import csv
import json
import queue
import re
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import bus, wire
from services.processes import free_port
from tests.support import messages
from tests.support.budgets import CARTPOLE, tiny_sweep
from tests.support.processes import ProcessGroup, nsres
from tests.support.security import WORKER_LOGINS, make_certs, open_client
from tests.support.waiting import wait_for

pytestmark = pytest.mark.process  # a router process for the module, and processes in tests

RUN = "secrun"
ACL_RUN = "aclrun"


@dataclass
class SecureBus:
    """The secured router, the configs that reach it and the sessions tests opened."""

    certs: Path
    other_ca: Path
    endpoint: str
    procs: ProcessGroup
    sessions: list[zenoh.Session] = field(default_factory=list)

    def config(self, role: str) -> Path:
        """The filled-in client config of a login (master, archive, observer, worker-<i>)."""
        return self.certs / f"{role}.json5"

    def open(self, role: str, **settings: object) -> zenoh.Session:
        """A session with the role's credentials, closed at teardown."""
        session = open_client(self.config(role), self.endpoint, **settings)
        self.sessions.append(session)
        return session

    def service(self, role: str) -> list[str]:
        """Options that connect an nsres command with the role's credentials."""
        return ["--zenoh-config", str(self.config(role)), "--connect", self.endpoint]


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureBus]:
    """make-certs.sh output, a second unrelated CA, and the secured router on tls/."""
    root = tmp_path_factory.mktemp("secure")
    certs = make_certs(root / "certs")
    other = make_certs(root / "other")
    procs = ProcessGroup(root / "logs")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    bus = SecureBus(certs, other / "ca.pem", endpoint, procs)
    try:
        procs.start(
            "router",
            nsres("router", "--zenoh-config", str(certs / "router.json5"), "--listen", endpoint),
        )
        procs.wait_log("router", "router listening", 30)
        yield bus
    finally:
        for session in bus.sessions:
            session.close()
        procs.stop_all()


def run_cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    """Run one nsres command to completion."""
    return subprocess.run(
        nsres(*args), capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL
    )


# ---------------------------------------------------------------------------- certificates


WORKERS = [f"worker-{i}" for i in range(1, WORKER_LOGINS + 1)]


def test_make_certs_writes_a_ca_a_router_certificate_and_configs(secure: SecureBus) -> None:
    names = {p.name for p in secure.certs.iterdir()}
    expected = {"ca.pem", "ca-key.pem", "router.pem", "router-key.pem", "users.txt"}
    logins = ["router", "master", "archive", "observer", *WORKERS]
    assert expected | {f"{r}.json5" for r in logins} <= names
    assert "worker.json5" not in names  # no login shared by all workers
    verify = subprocess.run(
        ["openssl", "verify", "-CAfile", str(secure.certs / "ca.pem"),
         str(secure.certs / "router.pem")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert verify.returncode == 0, verify.stderr
    users = dict(line.split(":", 1) for line in (secure.certs / "users.txt").read_text().split())
    assert set(users) == {"master", "archive", "observer", *WORKERS}
    assert len(set(users.values())) == len(users) and all(len(p) == 32 for p in users.values())
    for login in WORKERS:
        worker = (secure.certs / f"{login}.json5").read_text()
        assert f'user: "{login}", password: "{users[login]}"' in worker
        assert "CHANGE-ME" not in worker and "WORKER-ID" not in worker
        assert f'"{secure.certs}/ca.pem"' in worker
    router = (secure.certs / "router.json5").read_text()
    assert "@WORKER-" not in router.split("access_control")[1]
    assert router.count('"nsres/*/result/worker-') == WORKER_LOGINS
    assert (secure.certs / "ca-key.pem").stat().st_mode & 0o077 == 0  # keys are private


# ---------------------------------------------------------------------------- authentication


def test_valid_credentials_over_tls_connect(secure: SecureBus) -> None:
    session = secure.open("worker-1")
    assert session.info.routers_zid()


@pytest.mark.parametrize(
    "settings",
    [
        {"transport__auth__usrpwd__password": "not-the-password"},
        {"transport__auth__usrpwd__user": "mallory"},
        {"transport__auth__usrpwd__user": None, "transport__auth__usrpwd__password": None},
    ],
    ids=["wrong-password", "unknown-user", "no-credentials"],
)
def test_a_client_without_valid_credentials_is_refused(
    secure: SecureBus, settings: dict[str, object]
) -> None:
    with pytest.raises(bus.NoRouterError):
        secure.open("worker-1", timeout_ms=2000, **settings)


def test_nsres_commands_with_a_wrong_password_cannot_reach_the_router(secure: SecureBus) -> None:
    good = run_cli("status", *secure.service("observer"), "--timeout", "2")
    assert good.returncode == 1 and "no nsres run on the bus" in good.stderr, good  # connected
    bad = run_cli(
        "status", *secure.service("observer"), "--timeout", "2",
        "--cfg", 'transport/auth/usrpwd/password:"not-the-password"',
    )  # fmt: skip
    assert bad.returncode == 1, bad
    assert f"no router answered at {secure.endpoint} within 2 s" in bad.stderr


# ---------------------------------------------------------------------------- TLS


def test_a_tls_client_must_trust_the_routers_ca(secure: SecureBus) -> None:
    assert secure.open("observer").info.routers_zid()  # the CA of make-certs.sh: accepted
    with pytest.raises(bus.NoRouterError):
        secure.open(
            "observer",
            timeout_ms=2000,
            transport__link__tls__root_ca_certificate=str(secure.other_ca),
        )


def test_plain_tcp_to_the_tls_endpoint_is_refused(secure: SecureBus) -> None:
    with pytest.raises(bus.NoRouterError):
        open_client(
            secure.config("observer"), secure.endpoint.replace("tls/", "tcp/"), timeout_ms=2000
        )


# ---------------------------------------------------------------------------- a whole run


def test_a_run_with_every_role_on_its_own_credentials_completes(
    secure: SecureBus, tmp_path: Path
) -> None:
    runs, procs = tmp_path / "runs", ProcessGroup(tmp_path / "logs")
    try:
        spy_argv = nsres("spy", *secure.service("observer"), wire.run_keys(RUN),
                         "--count", "20", "--duration", "50")  # fmt: skip
        procs.start("spy", spy_argv, stderr_apart=True)
        procs.wait_log("spy", "spying on", 30, suffix="err")
        procs.start("archive", nsres("archive", *secure.service("archive"), "--run", RUN,
                                     "--data-dir", str(runs), "--keep-alive"))  # fmt: skip
        # no --worker-id: a worker takes its login as its id
        procs.start("worker", nsres("worker", *secure.service("worker-1"), "--run", RUN))
        master = ["--run-id", RUN, "--out-dir", str(runs), "--no-progress", *CARTPOLE]
        procs.start("master", nsres("master", *secure.service("master"), *master))
        assert procs.wait_exit("master", 60) == 0, procs.tails()
        rows = list(csv.DictReader((runs / RUN / "metrics.csv").open()))
        assert [int(r["generation"]) for r in rows] == [0, 1]
        assert (runs / RUN / "checkpoints" / "latest.pt").stat().st_size > 0
        episodes = procs.wait_log("worker", r"leaves after (\d+) episodes", 30)
        assert int(episodes.group(1)) > 0

        # the observer's credentials serve nsres status and nsres spy
        done = run_cli("status", *secure.service("observer"), "--run", RUN, "--json")
        assert done.returncode == 0, done
        assert json.loads(done.stdout)["archive_size"] == int(rows[-1]["archive_size"])
        assert procs.wait_exit("spy", 30) == 0, procs.tails()
        spied = procs.log("spy")
        assert re.search(rf"nsres/{RUN}/job \S+ Job run={RUN} ", spied), spied[-2000:]
        assert re.search(rf"nsres/{RUN}/result/worker-1 \S+ Result run={RUN} ", spied)
    finally:
        procs.stop_all()


def test_the_archive_login_hears_its_run_end_and_the_archive_exits(
    secure: SecureBus, tmp_path: Path
) -> None:
    runs, procs = tmp_path / "runs", ProcessGroup(tmp_path / "logs")
    try:
        procs.start("archive", nsres("archive", *secure.service("archive"), "--run", RUN,
                                     "--data-dir", str(runs)))  # fmt: skip
        procs.start("worker", nsres("worker", *secure.service("worker-1"), "--run", RUN))
        master = ["--run-id", RUN, "--out-dir", str(runs), "--no-progress", *CARTPOLE]
        procs.start("master", nsres("master", *secure.service("master"), *master))
        assert procs.wait_exit("master", 60) == 0, procs.tails()
        assert procs.wait_exit("archive", 30) == 0, procs.tails()
        assert "has ended (its master says so)" in procs.log("archive")
    finally:
        procs.stop_all()


# ---------------------------------------------------------------------------- the ACL


def a_job(job_id: int) -> wire.Job:
    """A valid Job of the ACL run."""
    return messages.job(run=ACL_RUN, job_id=job_id, theta=np.zeros(8, np.float32),
                        tasks=[wire.Task(0, 1, 1, 2)])  # fmt: skip


def test_a_worker_cannot_publish_a_job(secure: SecureBus) -> None:
    jobs: queue.SimpleQueue[int] = queue.SimpleQueue()
    victim = secure.open("worker-1")  # a worker listening for jobs, as every worker does
    victim.declare_subscriber(
        wire.job_key(ACL_RUN), lambda s: jobs.put(wire.Job.from_bytes(s.payload.to_bytes()).job_id)
    )
    master = secure.open("master")
    publisher = master.declare_publisher(wire.job_key(ACL_RUN))
    wait_for(lambda: publisher.matching_status.matching, 10, "the worker's job subscription")

    publisher.put(a_job(1).to_bytes())  # the master may publish jobs: the worker gets it
    assert jobs.get(timeout=10) == 1

    def claim(query: zenoh.Query) -> None:  # answering a claim, the master publishes job 3
        publisher.put(a_job(3).to_bytes())
        grant = wire.Grant(run=ACL_RUN, job_id=3, task_ids=[0], lease_s=60.0)
        query.reply(query.key_expr, grant.to_bytes())

    master.declare_queryable(wire.claims_key(ACL_RUN), claim)
    intruder = secure.open("worker-2")
    own_claims = wire.claim_key(ACL_RUN, "worker-2")
    querier = intruder.declare_querier(own_claims)
    wait_for(lambda: querier.matching_status.matching, 10, "the master's claim queryable")
    intruder.put(wire.job_key(ACL_RUN), a_job(2).to_bytes())  # denied by the router
    request = wire.Claim(run=ACL_RUN, worker="worker-2", job_id=3, max_tasks=1)
    replies = list(intruder.get(own_claims, payload=request.to_bytes(), timeout=10))
    assert [r.ok is not None for r in replies] == [True]  # workers may still claim
    # Job 2 went to the router before the claim that made the master publish job 3, so had
    # the router let it through, the victim would have received it before job 3.
    assert jobs.get(timeout=10) == 3
    assert jobs.empty()


def archive_size(session: zenoh.Session) -> int | None:
    """The archive's size as the given session can learn it, or None."""
    for reply in session.get(wire.archive_info_key(ACL_RUN), timeout=5):
        if reply.ok is not None:
            return wire.ArchiveInfo.from_bytes(reply.ok.payload.to_bytes()).size
    return None


def add(session: zenoh.Session, index: int) -> list[wire.ArchiveAck]:
    """Ask the archive to store a BC at ``index``; the acks that came back."""
    bcs = [np.full(4, i, np.float32) for i in range(index + 1)]
    request = messages.archive_add(ACL_RUN, bcs, index)  # stating the chain before it
    key = wire.archive_add_key(ACL_RUN)
    session.put(key, request.to_bytes())  # a put does not add either: the archive only answers
    return [
        wire.ArchiveAck.from_bytes(r.ok.payload.to_bytes())
        for r in session.get(key, payload=request.to_bytes(), timeout=5)
        if r.ok is not None
    ]


def test_a_worker_cannot_add_to_the_archive(secure: SecureBus, tmp_path: Path) -> None:
    procs = ProcessGroup(tmp_path / "logs")
    try:
        procs.start("archive", nsres("archive", *secure.service("archive"), "--run", ACL_RUN,
                                     "--data-dir", str(tmp_path / "runs")))  # fmt: skip
        observer, intruder, master = (secure.open(r) for r in ("observer", "worker-1", "master"))
        assert wait_for(lambda: archive_size(observer) == 0, 30, "the archive to answer")
        intruder_adds = add(intruder, 0)
        master_adds = add(master, 0)  # the same add by the master is stored
        assert archive_size(observer) == 1
        assert add(intruder, 1) == []
        assert archive_size(observer) == 1
    finally:
        procs.stop_all()
    assert intruder_adds == []
    assert [(a.index, a.size, a.duplicate) for a in master_adds] == [(0, 1, False)]
    assert "recorded BC 0 " in procs.log("archive")
    assert "recorded BC 1 " not in procs.log("archive")


def test_a_worker_cannot_pose_as_the_master(secure: SecureBus) -> None:
    intruder, observer = secure.open("worker-3"), secure.open("observer")
    fake = intruder.liveliness().declare_token(wire.alive_key(ACL_RUN, "master", "fake"))
    own = intruder.liveliness().declare_token(wire.alive_key(ACL_RUN, "worker", "worker-3"))

    def tokens() -> set[str]:
        replies = observer.liveliness().get(wire.alive_keys(ACL_RUN), timeout=5)
        return {str(r.ok.key_expr) for r in replies if r.ok is not None}

    # the worker token was declared after the master one, on the same link
    seen = wait_for(
        lambda: (t := tokens()) and wire.alive_key(ACL_RUN, "worker", "worker-3") in t and t,
        10,
        "the intruder's worker token",
    )
    assert seen == {wire.alive_key(ACL_RUN, "worker", "worker-3")}
    own.undeclare()
    fake.undeclare()


def test_a_starting_master_sees_another_master_of_its_run(secure: SecureBus) -> None:
    """What makes a second master of a run refuse to start (services.master.alone)
    gets through the ACL; an intruder's attempt at a master token does not."""
    first, second = secure.open("master"), secure.open("master")
    intruder = secure.open("worker-4")
    fake = intruder.liveliness().declare_token(wire.alive_key(ACL_RUN, "master", "fake"))
    serving = bus.MasterBus(first, ACL_RUN)
    serving.declare_alive()
    starting = bus.MasterBus(second, ACL_RUN)
    seen = wait_for(lambda: starting.other_masters(5.0), 10, "the first master's token")
    assert seen == {serving.ident}
    serving.close()
    wait_for(lambda: not starting.other_masters(5.0), 10, "the first master's token to go")
    starting.close()
    fake.undeclare()


def test_a_worker_login_uses_only_its_own_result_claim_and_token_keys(secure: SecureBus) -> None:
    master, observer, intruder = (secure.open(r) for r in ("master", "observer", "worker-2"))
    results: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()

    def on_result(sample: zenoh.Sample) -> None:
        result = wire.Result.from_bytes(sample.payload.to_bytes())
        results.put((str(sample.key_expr), result.worker))

    master.declare_subscriber(wire.results_key(ACL_RUN), on_result)
    claims: queue.SimpleQueue[str] = queue.SimpleQueue()

    def on_claim(query: zenoh.Query) -> None:
        claims.put(wire.Claim.from_bytes(query.payload.to_bytes()).worker)
        grant = wire.Grant(run=ACL_RUN, job_id=0, task_ids=[], lease_s=60.0)
        query.reply(query.key_expr, grant.to_bytes())

    master.declare_queryable(wire.claims_key(ACL_RUN), on_claim)
    publisher = intruder.declare_publisher(wire.result_key(ACL_RUN, "worker-2"))
    wait_for(lambda: publisher.matching_status.matching, 10, "the master's result subscriber")

    def result(worker: str) -> bytes:
        return messages.result(run=ACL_RUN, worker=worker, episode_return=1e9).to_bytes()

    intruder.put(wire.result_key(ACL_RUN, "worker-1"), result("worker-1"))  # denied
    publisher.put(result("worker-2"))  # its own: allowed, and comes after the denied one
    assert results.get(timeout=10) == (wire.result_key(ACL_RUN, "worker-2"), "worker-2")
    assert results.empty()

    def claim(as_worker: str) -> list[zenoh.Reply]:
        request = wire.Claim(run=ACL_RUN, worker=as_worker, job_id=0, max_tasks=1)
        key = wire.claim_key(ACL_RUN, as_worker)
        return list(intruder.get(key, payload=request.to_bytes(), timeout=5))

    assert claim("worker-1") == []  # denied: no reply, and the master never sees it
    assert [r.ok is not None for r in claim("worker-2")] == [True]
    assert claims.get(timeout=10) == "worker-2" and claims.empty()
    bare = wire.Claim(run=ACL_RUN, worker="worker-2", job_id=0, max_tasks=1).to_bytes()
    assert list(intruder.get(wire.claim_key(ACL_RUN), payload=bare, timeout=5)) == []

    stolen = intruder.liveliness().declare_token(wire.alive_key(ACL_RUN, "worker", "worker-1"))
    own = intruder.liveliness().declare_token(wire.alive_key(ACL_RUN, "worker", "worker-2"))

    def tokens() -> set[str]:
        replies = observer.liveliness().get(wire.alive_role_key(ACL_RUN, "worker"), timeout=5)
        return {str(r.ok.key_expr) for r in replies if r.ok is not None}

    mine = wire.alive_key(ACL_RUN, "worker", "worker-2")
    assert wait_for(lambda: (t := tokens()) and mine in t and t, 10, "worker-2's token") == {mine}
    own.undeclare()
    stolen.undeclare()


# ---------------------------------------------------------------------------- a secured sweep


SWEEP = tiny_sweep("sec", "knn")
"""Two tiny CartPole runs, one after the other."""

SWEEP_RUNS = ["sec-knn-k10-s0", "sec-knn-k10-s1"]


def test_a_sweep_runs_on_the_secured_bus_with_following_workers(
    secure: SecureBus, tmp_path: Path
) -> None:
    """``nsres sweep --connect`` with the master's and the archive's logins, served by two
    ``nsres worker --follow`` on their own logins: the ACL lets them find each run, watch
    its master's liveliness and move on to the next run by themselves."""
    out, procs = tmp_path / "out", ProcessGroup(tmp_path / "logs")
    followers = WORKERS[2:4]
    try:
        for login in followers:
            procs.start(login, nsres("worker", *secure.service(login), "--follow"))
        for login in followers:
            procs.wait_log(login, "no run .* on the bus yet", 30)
        procs.start("sweep", nsres("sweep", *secure.service("master"), "--archive-zenoh-config",
                                   str(secure.config("archive")), *SWEEP, "--out-dir",
                                   str(out)))  # fmt: skip
        assert procs.wait_exit("sweep", 240) == 0, procs.tails()
        with open(out / "sec-sweep.csv", newline="") as f:
            assert [row["status"] for row in csv.DictReader(f)] == ["ran", "ran"]
        for run in SWEEP_RUNS:
            rows = list(csv.DictReader((out / run / "metrics.csv").open()))
            assert [int(r["generation"]) for r in rows] == [0, 1, 2], run
        joined = set()
        for login in followers:
            assert procs.procs[login].poll() is None, procs.tails()  # following: still up
            joined |= set(re.findall(r"joining run (\S+) ", procs.log(login)))
        assert joined == set(SWEEP_RUNS), (joined, procs.tails())
    finally:
        procs.stop_all()
    for login in followers:
        assert procs.procs[login].returncode == 0, procs.tails()
