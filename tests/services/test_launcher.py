"""``nsres run`` supervises what it starts, and others can attach to its router (--listen).

The supervision rules are tested on throwaway children first (fast).  Then real
``nsres run`` processes on a tiny CartPole budget: ``kill -9`` of the archive, of a worker
and of the master, each compared with an undisturbed run of the same config and seed; an
archive that can never start (the give-up rule); and an extra worker and ``nsres status``
attached through ``--listen``.  Waiting is on events (log lines, metrics rows), never sleeps.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.bus import ZenohArgsError
from common.config import load_config
from common.storage.runfiles import RunFiles
from services import launcher
from services.processes import cli_argv, free_port, spawn
from tests.support.cluster import deterministic
from tests.support.tiers import starts_processes
from tests.support.waiting import wait_for

GENERATIONS = 20
BUDGET = [
    "--set",
    "env.id=CartPole-v1",
    "--set",
    "strategy.population=10",
    "--set",
    "strategy.noise_table_size=100000",
    "--seed",
    "3",
]
"""A tiny CartPole run: about 0.2 s a generation once the services are up."""

CLI = [sys.executable, "-m", "services.cli"]


# ---------------------------------------------------------------------------- the rules


def _exits_at_once(code: int) -> launcher.Child:
    """A child that exits with code as soon as it starts."""
    argv = [sys.executable, "-I", "-S", "-c", f"raise SystemExit({code})"]
    return launcher.Child("flaky", lambda _n: subprocess.Popen(argv), restart_after_exit_0=True)


def _check_until_give_up(supervisor: launcher.Supervisor, child: launcher.Child) -> str:
    """Let child die and be restarted until the supervisor gives up; the reason."""
    supervisor.start()
    for _ in range(10):
        assert child.proc is not None
        child.proc.wait(30)
        try:
            supervisor.check()
        except launcher.GiveUp as err:
            return str(err)
    raise AssertionError("the supervisor never gave up")


@pytest.mark.process  # throwaway children
def test_a_child_that_keeps_dying_is_given_up_on_the_third_death() -> None:
    child = _exits_at_once(3)
    reason = _check_until_give_up(launcher.Supervisor([child]), child)
    assert reason == "flaky died 3 times within 60 s (last: exit code 3); giving up"
    assert child.restarts == 2


@pytest.mark.process  # throwaway children
def test_deaths_outside_the_window_are_forgotten() -> None:
    now = [0.0]
    child = _exits_at_once(1)
    supervisor = launcher.Supervisor([child], limit=3, window=60.0, clock=lambda: now[0])
    supervisor.start()
    for _ in range(5):
        assert child.proc is not None
        child.proc.wait(30)
        now[0] += 31.0  # two deaths within any 60 s, never three
        supervisor.check()
    assert child.restarts == 5
    child.proc.wait(30)


@pytest.mark.process  # throwaway children
def test_a_worker_that_leaves_with_0_is_not_restarted() -> None:
    argv = [sys.executable, "-I", "-S", "-c", "pass"]
    child = launcher.Child("worker 0", lambda _n: subprocess.Popen(argv), False)
    supervisor = launcher.Supervisor([child])
    supervisor.start()
    assert child.proc is not None
    child.proc.wait(30)
    supervisor.check()
    supervisor.check()
    assert child.finished and child.restarts == 0


def test_exit_codes_are_described_and_reported_as_a_shell_does() -> None:
    assert launcher.describe_exit(-9) == "killed by SIGKILL"
    assert launcher.describe_exit(2) == "exit code 2"
    assert launcher.shell_code(-9) == 137 and launcher.shell_code(3) == 3


def test_the_resume_command_names_everything_needed(tmp_path: Path) -> None:
    out = tmp_path / "my runs"
    config = load_config("quickstart", {"run.run_id": "r1", "run.out_dir": str(out)})
    files = RunFiles(out / "r1")
    plan = launcher.RunPlan(config, files, 3, ["tcp/0.0.0.0:7447"], "plain", "info")
    # Before the first checkpoint there is nothing to resume: the run starts again.
    assert plan.resume_command() == (
        f"nsres run --config '{files.config_path}' --workers 3 --listen tcp/0.0.0.0:7447"
    )
    files.checkpoints.mkdir(parents=True)
    files.latest.write_bytes(b"")
    assert plan.resume_command() == (
        f"nsres run --resume --run-id r1 --out-dir '{out}' --workers 3 --listen tcp/0.0.0.0:7447"
    )


def test_attach_endpoint_names_this_host_for_a_wildcard() -> None:
    assert launcher.attach_endpoint("tcp/10.1.2.3:7447") == "tcp/10.1.2.3:7447"
    ours = launcher.attach_endpoint("tcp/0.0.0.0:7447")
    assert ours == f"tcp/{launcher.this_host()}:7447" and "0.0.0.0" not in ours


def test_only_loopback_endpoints_count_as_private() -> None:
    assert launcher.is_loopback("tcp/127.0.0.1:7447") and launcher.is_loopback("tcp/[::1]:7447")
    assert launcher.is_loopback("unixsock-stream//tmp/nsres.sock")
    assert not launcher.is_loopback("tcp/0.0.0.0:7447")
    assert not launcher.is_loopback("tcp/10.0.0.1:7447")


@pytest.mark.parametrize("bad", ["tcp/0.0.0.0:0", "nonsense", "tcp/host-without-port"])
def test_check_listen_refuses_what_no_one_could_attach_to(bad: str) -> None:
    with pytest.raises(ZenohArgsError, match="--listen"):
        launcher.check_listen([bad])


# ---------------------------------------------------------------------------- real runs


def _descendants(pid: int) -> list[int]:
    """Every live descendant of pid (from /proc)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, pp in parents.items() if pp == parent]
        found += children
        frontier += children
    return found


def _cmdline(pid: int) -> list[str]:
    """A process's argv, or [] once it is gone."""
    try:
        data = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return data.decode(errors="replace").split("\0") if data else []  # a zombie has none


class Run:
    """One `nsres run` process, its stderr in a file, its run folder under tmp."""

    def __init__(self, out: Path, run_id: str, *extra: str, workers: int = 2) -> None:
        self.out, self.run_id = out, run_id
        self.files = RunFiles(out / run_id)
        self.stderr = out / f"{run_id}.stderr"
        argv = ["--workers", str(workers), "--out-dir", str(out), "--run-id", run_id]
        self.proc = spawn(cli_argv("run", *argv, *BUDGET, *extra), self.stderr)

    def output(self) -> str:
        """Everything the run printed so far (its own lines and the master's)."""
        return self.stderr.read_text(errors="replace")

    def wait_output(self, pattern: str, timeout: float = 120.0) -> re.Match:
        """Wait until the run's output matches pattern."""
        return wait_for(
            lambda: re.search(pattern, self.output()),
            timeout,
            f"{pattern!r} in the output of nsres run:\n{self.output()[-3000:]}",
        )

    def rows(self) -> list[dict[str, str]]:
        """The metrics rows written so far."""
        return self.files.read_metrics()

    def wait_rows(self, n: int, timeout: float = 120.0) -> int:
        """Wait for at least n metrics rows; how many there are."""
        wait_for(lambda: len(self.rows()) >= n, timeout, f"{n} metrics rows\n{self.output()}")
        return len(self.rows())

    def service(self, command: str, marker: str = "") -> int:
        """The pid of the service `command` (whose argv holds marker) that nsres run started."""

        def find() -> int | None:
            for pid in _descendants(self.proc.pid):
                argv = _cmdline(pid)
                at = argv.index("services.cli") + 1 if "services.cli" in argv else len(argv)
                if argv[at : at + 1] == [command] and (not marker or marker in argv):
                    return pid
            return None

        return wait_for(find, 60, f"the {command} {marker} process")

    def wait(self, timeout: float = 240.0) -> int:
        """Wait for nsres run to exit; fail with its output if it does not in time."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"nsres run still running:\n{self.output()[-3000:]}") from None

    def close(self) -> None:
        """SIGTERM the run if it is still going; SIGKILL it and its children if need be."""
        if self.proc.poll() is not None:
            return
        left = _descendants(self.proc.pid)
        self.proc.terminate()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            for pid in [self.proc.pid, *left]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            self.proc.wait()


@pytest.fixture
@starts_processes
def runs(tmp_path: Path) -> Iterator[list[Run]]:
    """The `nsres run` processes a test starts (stopped afterwards)."""
    started: list[Run] = []
    yield started
    for run in started:
        run.close()


@pytest.fixture(scope="module")
@starts_processes
def undisturbed(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, str]]:
    """The deterministic metrics of an undisturbed `nsres run` of the same budget."""
    run = Run(tmp_path_factory.mktemp("undisturbed"), "calm", "--generations", str(GENERATIONS))
    try:
        assert run.wait() == 0, run.output()[-3000:]
    finally:
        run.close()
    rows = run.rows()
    assert len(rows) == GENERATIONS
    return deterministic(rows)


def _start(runs: list[Run], tmp_path: Path, run_id: str, *extra: str, **kw: int) -> Run:
    """Start one `nsres run` of the tiny budget."""
    run = Run(tmp_path, run_id, "--generations", str(GENERATIONS), *extra, **kw)
    runs.append(run)
    return run


def test_kill_9_of_the_archive_restarts_it_and_changes_no_result(
    runs: list[Run], tmp_path: Path, undisturbed: list[dict[str, str]]
) -> None:
    run = _start(runs, tmp_path, "archive-kill")
    archive = run.service("archive")
    assert run.wait_rows(1) < GENERATIONS
    os.kill(archive, signal.SIGKILL)
    assert run.wait() == 0, run.output()[-3000:]
    assert "archive died (killed by SIGKILL); restarting it" in run.output()
    loads = re.findall(r"archive of run archive-kill: (\d+) BCs loaded", _log(run, "archive"))
    assert len(loads) == 2 and int(loads[1]) >= 4, _log(run, "archive")
    assert deterministic(run.rows()) == undisturbed


def test_kill_9_of_a_worker_restarts_it_and_changes_no_result(
    runs: list[Run], tmp_path: Path, undisturbed: list[dict[str, str]]
) -> None:
    run = _start(runs, tmp_path, "worker-kill")
    worker = run.service("worker", "local-0")
    assert run.wait_rows(1) < GENERATIONS
    os.kill(worker, signal.SIGKILL)
    run.wait_output(r"worker 0 died \(killed by SIGKILL\); restarting it")
    run.service("worker", "local-0-r1")  # the new one takes a fresh id on the bus
    assert run.wait() == 0, run.output()[-3000:]
    assert deterministic(run.rows()) == undisturbed


def test_a_killed_master_ends_the_run_with_its_code_and_the_resume_command_finishes_it(
    runs: list[Run], tmp_path: Path, undisturbed: list[dict[str, str]]
) -> None:
    run = _start(runs, tmp_path, "master-kill")
    master = run.service("master")
    assert run.wait_rows(1) < GENERATIONS
    # A row is written just before its checkpoint: kill once there is one to resume from.
    wait_for(run.files.latest.exists, 120, "the first checkpoint")
    assert len(run.rows()) < GENERATIONS
    os.kill(master, signal.SIGKILL)
    assert run.wait(60) == 128 + signal.SIGKILL
    assert "the master died (killed by SIGKILL)" in run.output()
    resume = run.wait_output(r"continue with: (nsres run --resume .*)").group(1)
    argv = shlex.split(resume)
    assert argv[:2] == ["nsres", "run"] and "--out-dir" in argv and "--workers" in argv
    # As if the run had started at another commit: the resume says so and records this one.
    started = re.sub(r'git_commit = ".*"', 'git_commit = "0ld"', run.files.config_path.read_text())
    run.files.config_path.write_text(started)
    again = subprocess.run([*CLI, *argv[1:]], capture_output=True, text=True, timeout=240)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resumed run master-kill at generation" in again.stderr
    said = r"run master-kill: the run started with nsres \S+ \(commit 0ld\) and resumes with"
    assert re.search(said, again.stderr), again.stderr[-3000:]
    assert 'git_commit = "0ld"' in run.files.config_path.read_text()
    assert deterministic(run.rows()) == undisturbed


@pytest.mark.process
def test_ctrl_c_at_the_terminal_stops_every_service_cleanly(tmp_path: Path) -> None:
    """A terminal's Ctrl-C is SIGINT to its foreground process group. Children in the
    launcher's group got it too, then the launcher's SIGTERM: a second signal, which ends a
    service at once (``leaving now``, exit 143) instead of cleanly."""
    argv = cli_argv("run", "--workers", "1", "--out-dir", str(tmp_path), "--run-id", "ctrl-c",
                    *BUDGET, "--generations", "100000")  # fmt: skip
    files, output = RunFiles(tmp_path / "ctrl-c"), tmp_path / "ctrl-c.stderr"
    # A foreground job of its own, as a terminal's shell starts it: with SIGINT at its
    # default, which a suite run in the background (`pytest &`) inherits as ignored.
    as_job = [sys.executable, "-c", "import os, signal, sys; signal.signal(signal.SIGINT,"
              " signal.SIG_DFL); os.execv(sys.argv[1], sys.argv[1:])"]  # fmt: skip
    with open(output, "ab") as out:
        job = subprocess.Popen([*as_job, *argv], stdout=out, stderr=subprocess.STDOUT,
                               stdin=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        wait_for(lambda: files.read_metrics() or job.poll() is not None, 120, "a generation")
        os.killpg(job.pid, signal.SIGINT)
        try:
            code = job.wait(120)
        except subprocess.TimeoutExpired:
            os.kill(job.pid, signal.SIGUSR1)  # where it waits: every thread's stack
            time.sleep(2)
            pytest.fail(f"nsres run still runs 120 s after Ctrl-C:\n{output.read_text()[-6000:]}")
        assert code == 130, output.read_text()[-3000:]
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(job.pid, signal.SIGKILL)
    said = output.read_text() + "".join(p.read_text() for p in sorted(files.logs.glob("*.log")))
    for service in ("master", "archive", "worker"):
        assert f"{service}: SIGTERM, stopping cleanly" in said, said[-3000:]
    assert "SIGINT" not in said and "leaving now" not in said, said[-3000:]
    assert "worker local-0 leaves after" in said, said[-3000:]


def test_an_archive_that_keeps_dying_ends_the_run_with_one_error_line(
    runs: list[Run], tmp_path: Path
) -> None:
    (tmp_path / "doomed" / "archive" / "archive.bin").mkdir(parents=True)  # cannot be opened
    run = _start(runs, tmp_path, "doomed")
    assert run.wait(180) == 1, run.output()[-3000:]
    errors = [line for line in run.output().splitlines() if "giving up" in line]
    assert len(errors) == 1, run.output()
    assert re.search(
        r"ERROR run doomed: archive died 3 times within 60 s \(last: exit code 1\); "
        r"giving up; see \S+/doomed/logs/archive\.log$",
        errors[0],
    ), errors[0]
    assert _log(run, "archive").count("cannot use --data-dir") == 3
    # It died before its first checkpoint: the line starts it again from its config.
    assert (
        f"continue with: nsres run --config {tmp_path / 'doomed' / 'config.toml'}" in run.output()
    )
    assert "Traceback" not in run.output()


def _log(run: Run, name: str) -> str:
    """A service's log in the run folder."""
    return (run.files.logs / f"{name}.log").read_text(errors="replace")


def _status(endpoint: str, run_id: str) -> dict | None:
    """`nsres status --json` through endpoint, or None if it did not answer."""
    argv = [*CLI, "status", "--mode", "client", "--connect", endpoint, "--run", run_id, "--json"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    return json.loads(done.stdout) if done.returncode == 0 else None


def test_an_extra_worker_and_status_attach_through_listen(runs: list[Run], tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = Run(tmp_path, "open", "--generations", "100000", "--listen", endpoint, workers=1)
    runs.append(run)
    run.wait_output(rf"attach with: nsres status --mode client --connect {re.escape(endpoint)}\n")
    log = tmp_path / "extra.log"
    argv = [*CLI, "worker", "--mode", "client", "--connect", endpoint, "--worker-id", "extra"]
    with open(log, "ab") as out:
        extra = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: "joining run open" in log.read_text(), 120, "the extra worker joining")

        def sees_both() -> dict | None:
            snap = _status(endpoint, "open")
            workers = (snap or {}).get("alive", {}).get("worker", [])
            return snap if {"extra", "local-0"} <= set(workers) else None

        wait_for(sees_both, 120, "nsres status seeing the extra worker")
        run.wait_rows(len(run.rows()) + 2)  # two generations with the extra worker in
        children = _descendants(run.proc.pid)
    finally:
        extra.terminate()
        extra.wait(60)
    episodes = re.search(r"worker extra leaves after (\d+) episodes", log.read_text())
    assert episodes and int(episodes.group(1)) > 0, log.read_text()
    run.proc.terminate()  # SIGTERM stops the run as Ctrl-C does, children included
    assert run.wait(60) == 130, run.output()[-3000:]
    assert "continue with: nsres run --resume --run-id open" in run.output()
    assert all(not _cmdline(pid) for pid in children), [_cmdline(p) for p in children]


@pytest.mark.process
def test_a_config_no_run_can_have_ends_in_one_line_without_a_resume_hint(tmp_path: Path) -> None:
    """θ longer than the noise table: it was the master that refused it, after every service
    had started; nsres run now counts θ first and refuses it in one line, starting nothing,
    and offers no `--resume` that would only say it again."""
    argv = [*CLI, "run", "--preset", "maze-es", "--run-id", "big", "--workers", "1",
            "--out-dir", str(tmp_path), "--set", "policy.hidden=1024,1024"]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=240)
    assert done.returncode == 2, done.stderr[-3000:]
    said = "nsres run: config error: strategy.noise_table_size (1,000,000) is smaller than θ"
    assert done.stderr.startswith(said) and done.stderr.count("\n") == 1, done.stderr[-3000:]
    assert "continue with" not in done.stderr
    assert not (tmp_path / "big").exists()
