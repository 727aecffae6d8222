"""The nsres command line: bad values fail at start naming the field; dead routers are said."""

from __future__ import annotations

import re
import socket
import subprocess
import sys

import pytest

from common.config import CONFIG_DIR
from services import cli
from services.args import resolve_config
from services.processes import free_port
from tests.support.waiting import wait_for

QUICKSTART = str(CONFIG_DIR / "quickstart.toml")


def nsres(*args: str, timeout: float = 60, imports: bool = False) -> subprocess.CompletedProcess:
    """Run `python -m services.cli ARGS` to completion; with ``imports``, under ``-X
    importtime``, whose lines in stderr name every module the command imported."""
    profile = ["-X", "importtime"] if imports else []
    return subprocess.run(
        [sys.executable, *profile, "-m", "services.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def imported_torch(stderr: str) -> bool:
    """Whether ``-X importtime`` lines in stderr show an import of torch."""
    return re.search(r"^import time:.*\| +torch$", stderr, re.M) is not None


def said(stderr: str) -> str:
    """stderr without the ``-X importtime`` lines."""
    return "".join(line for line in stderr.splitlines(True) if not line.startswith("import time:"))


@pytest.mark.process
@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["run", "--set", "strategy.population=7"], "strategy.population"),
        (["run", "--set", "strategy.sigma=-1"], "strategy.sigma"),
        (["run", "--set", "novelty.kind=cosine"], "novelty.kind"),
        (["run", "--set", "strategy.nonsense=1"], "strategy.nonsense"),
        (["run", "--set", "population"], "--set"),
        (["run", "--preset", "no-such-preset"], "no-such-preset"),
        (["run", "--workers", "0"], "--workers"),
        (["master", "--config", "/nonexistent/config.toml"], "--config"),
        (["worker", "--batch", "0"], "--batch"),
        (["worker", "--batch", "two"], "--batch"),
        (["worker", "--worker-id", "a/b"], "--worker-id"),
        (["worker", "--run", "a b"], "--run"),
        (["archive", "--replica", "a/b"], "--replica"),
        (["archive", "--run", "a/b"], "--run"),
        (["run", "--workers", "many"], "--workers"),
        (["master", "--lease", "long"], "--lease"),
        (["master", "--lease", "-1"], "--lease"),
        (["sweep", "--workers", "x"], "--workers"),
        (["health", "--role", "router", "--timeout", "soon"], "--timeout"),
        (["worker", "--connect", "not an endpoint"], "--connect"),
        (["worker", "--router-timeout", "-5"], "--router-timeout"),
        (["run", "--out-dir", "/proc/nsres-no-such-dir", "--generations", "1"], "run.out_dir"),
        (["run", "--listen", "not an endpoint"], "--listen"),
        (["run", "--listen", "tcp/0.0.0.0:0"], "--listen"),
        (["run", "--set", "env.id=Frostbyte"], "Did you mean: `Frostbite`?"),
        (["master", "--set", "env.id=no_such_module:Env-v0"], "env.id"),
        (["sweep", "--set", "env.id=NoSuchEnv-v0", "--seeds", "0"], "env.id"),
        (["run", "--set", "env.id=CartPole-v1", "--set", "policy.kind=atari-cnn"], "Atari env"),
        (["master", "--set", "env.id=CartPole-v1", "--set", "novelty.bc=ram-sequence"], "RAM"),
        (["sweep", "--set", "env.id=CartPole-v1", "--set", "novelty.bc=env-trajectory"], "behav"),
        (["run", "--set", "policy.kind=mlp"], "policy.kind = 'mlp' needs vector observations"),
        (["eval", "runs/x", "--seed", "-1"], "argument --seed: must be an integer in 0.."),
        (["replay", "runs/x", "--seed", "-1"], "argument --seed: must be an integer in 0.."),
        (["eval", "runs/x", "--episodes", "0"], "argument --episodes: must be an integer in 1.."),
        (["replay", "runs/x", "--scale", "500"], "argument --scale: must be an integer in 1..16"),
        (["replay", "runs/x", "--every", "0"], "argument --every: must be an integer >= 1"),
        (["status", "--timeout", "nan"], "argument --timeout: must be a finite number"),
        (["status", "--timeout", "inf"], "argument --timeout: must be a finite number"),
        (["health", "--role", "router", "--timeout", "nan"], "argument --timeout: must be a"),
        (["health", "--role", "router", "--timeout", "inf"], "argument --timeout: must be a"),
        (["health", "--role", "router", "--timeout", "-5"], "argument --timeout: must be a"),
        (["spy", "--duration", "nan"], "argument --duration: must be a finite number"),
        (["spy", "--interval", "inf"], "argument --interval: must be a finite number"),
        (["run", "--config", "/etc/passwd"], "--config /etc/passwd: not a TOML file"),
        (["run", "--config", "/"], "--config /: a directory, not a config file"),
        (["master", "--preset", "/"], "--preset /: a directory, not a config file"),
        (["run", "--preset", "nope", "--config", QUICKSTART], "and --preset nope name two"),
        (["run", "--run-id", ""], "--run-id is empty"),
        (["router", "--mode", "client"], "--mode client: nsres router always runs in router"),
    ],
)
def test_bad_values_fail_at_start_naming_the_field(args: list[str], named: str) -> None:
    """At once, too: before torch (a second and a half, 200 MB) is loaded."""
    result = nsres(*args, imports=True)
    stderr = said(result.stderr)
    assert result.returncode == 2, stderr
    assert named in stderr
    assert "Traceback" not in stderr
    assert not imported_torch(result.stderr)


@pytest.mark.process
def test_the_import_check_sees_torch_when_it_is_imported() -> None:
    found = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", "import torch"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert imported_torch(found.stderr), found.stderr[-2000:]


@pytest.mark.process
def test_environment_variables_set_options(tmp_path) -> None:
    env_result = subprocess.run(
        [sys.executable, "-m", "services.cli", "run"],
        capture_output=True,
        text=True,
        timeout=60,
        env={"NSRES_WORKERS": "0", "PATH": "/usr/bin:/bin"},
    )
    assert env_result.returncode == 2 and "NSRES_WORKERS (--workers)" in env_result.stderr
    listen_result = subprocess.run(
        [sys.executable, "-m", "services.cli", "run"],
        capture_output=True,
        text=True,
        timeout=60,
        env={"NSRES_LISTEN": "tcp/0.0.0.0:0", "PATH": "/usr/bin:/bin"},
    )
    assert listen_result.returncode == 2
    assert "NSRES_LISTEN (--listen) 'tcp/0.0.0.0:0'" in listen_result.stderr


@pytest.mark.process
def test_nsres_run_on_a_listen_port_in_use_says_so_in_one_line(tmp_path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        result = nsres("run", "--out-dir", str(tmp_path), "--listen", endpoint)
    assert result.returncode == 1, result.stderr
    assert "nsres run: cannot start the router on " in result.stderr
    assert endpoint in result.stderr and "Address already in use" in result.stderr
    assert "Traceback" not in result.stderr and ".rs:" not in result.stderr


@pytest.mark.process
def test_worker_with_unreachable_router_says_so_and_joins_when_it_comes_up(tmp_path) -> None:
    port = free_port()
    log = tmp_path / "worker.log"
    with open(log, "wb") as out:
        worker = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "worker",
                "--mode",
                "client",
                "--connect",
                f"tcp/127.0.0.1:{port}",
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    router = None
    try:
        wait_for(lambda: "waiting for router" in log.read_text(), 60, "a waiting line")
        assert worker.poll() is None
        router = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_for(lambda: "no run" in log.read_text(), 60, "the worker looking for a run")
    finally:
        for proc in (worker, router):
            if proc is not None:
                proc.terminate()
                proc.wait(30)
    assert worker.returncode == 0, log.read_text()


@pytest.mark.process
def test_worker_gives_up_after_the_router_timeout_with_one_line(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = nsres("worker", "--mode", "client", "--connect", endpoint, "--router-timeout", "1")
    assert result.returncode == 1, result.stderr
    assert f"no router answered at {endpoint} within 1 s" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.process
def test_rust_log_turns_on_zenohs_own_log_and_nothing_else_does(monkeypatch) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ("worker", "--mode", "client", "--connect", endpoint, "--router-timeout", "1")
    monkeypatch.delenv("RUST_LOG", raising=False)
    quiet = nsres(*args)
    monkeypatch.setenv("RUST_LOG", "zenoh=debug")
    loud = nsres(*args)
    assert quiet.returncode == loud.returncode == 1, (quiet.stderr, loud.stderr)
    zenoh_lines = [line for line in loud.stdout.splitlines() if " zenoh::" in line]
    assert zenoh_lines, loud.stdout  # e.g. "DEBUG ... zenoh::net::runtime: ..." (on stdout)
    assert "\x1b[" not in loud.stdout  # plain lines in a pipe or a log file, no ANSI colours
    assert " zenoh::" not in quiet.stdout + quiet.stderr, (quiet.stdout, quiet.stderr)
    assert f"no router answered at {endpoint} within 1 s" in loud.stderr


@pytest.mark.process
def test_a_port_in_use_is_said_in_one_line(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert router.stdout is not None
        wait_for(lambda: "listening" in router.stdout.readline(), 60, "the first router")
        result = nsres("archive", "--listen", endpoint)
    finally:
        router.terminate()
        router.wait(30)
    assert result.returncode == 1, result.stderr
    assert "Address already in use" in result.stderr and endpoint.split("/")[1] in result.stderr
    assert "Traceback" not in result.stderr and ".rs:" not in result.stderr


def test_an_archive_that_cannot_use_its_data_dir_says_so_and_exits_1(caplog) -> None:
    import argparse

    from common import bus
    from services.archive.main import ArchiveSettings, main

    parser = argparse.ArgumentParser()
    bus.add_zenoh_args(parser)
    conf = bus.zenoh_config_from_args(parser.parse_args(["--mode", "peer"]))
    settings = ArchiveSettings(run="r", data_dir="/proc/nsres-no-such-dir")
    assert main(conf, settings) == 1
    assert "cannot use --data-dir /proc/nsres-no-such-dir" in caplog.text
    caplog.clear()
    # Without a run id it says so at once too, not once a master has made the run known.
    assert main(conf, ArchiveSettings(data_dir="/proc/nsres-no-such-dir")) == 1
    assert "cannot use --data-dir /proc/nsres-no-such-dir" in caplog.text
    assert "no master on the bus yet" not in caplog.text


@pytest.mark.process
def test_nsres_run_runs_everything_with_one_command(tmp_path) -> None:
    """The command itself only starts and watches the services: it never loads torch."""
    result = nsres(
        "run",
        "--workers",
        "2",
        "--out-dir",
        str(tmp_path),
        "--run-id",
        "cli",
        "--set",
        "env.id=CartPole-v1",
        "--set",
        "strategy.population=10",
        "--set",
        "strategy.noise_table_size=100000",
        "--generations",
        "2",
        timeout=300,
        imports=True,
    )
    assert result.returncode == 0, said(result.stderr)[-3000:]
    assert not imported_torch(result.stderr)
    folder = tmp_path / "cli"
    rows = (folder / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3
    assert (folder / "checkpoints" / "latest.pt").exists()
    assert (folder / "config.toml").exists() and (folder / "archive" / "archive.bin").exists()
    assert sorted(p.name for p in (folder / "logs").iterdir()) == [
        "archive.log",
        "worker-0.log",
        "worker-1.log",
    ]


@pytest.mark.process
def test_a_second_nsres_run_of_a_live_run_is_refused_at_once_and_harms_nothing(
    tmp_path,
) -> None:
    """The same command in a second terminal, then with --resume as the refusal of a
    finished run would suggest: each is one line naming the live run's pid, exit 2. Once the
    run has finished, the same command is refused as a folder that holds a run."""
    args = ["run", "--workers", "1", "--out-dir", str(tmp_path), "--run-id", "twice",
            "--set", "env.id=CartPole-v1", "--set", "strategy.population=10",
            "--set", "strategy.noise_table_size=100000", "--generations", "30"]  # fmt: skip
    first = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for(lambda: (tmp_path / "twice" / "config.toml").exists(), 60, "the first run")
        for again in (args, [*args, "--resume"]):
            second = nsres(*again)
            assert second.returncode == 2, second.stderr
            assert second.stderr == (
                f"nsres run: config error: run.run_id 'twice': {tmp_path / 'twice'} is in use"
                f" by another nsres (pid {first.pid} on {socket.gethostname()}); wait for that"
                " run to end, or choose another --run-id or --out-dir\n"
            )
        _, stderr = first.communicate(timeout=300)
    finally:
        first.kill()
    assert first.returncode == 0, stderr[-3000:]
    metrics = (tmp_path / "twice" / "metrics.csv").read_text()
    assert [row.split(",")[0] for row in metrics.splitlines()[1:]] == [str(g) for g in range(30)]
    finished = nsres(*args)  # a fresh start on the finished run
    assert finished.returncode == 2 and "already holds a run" in finished.stderr
    assert (tmp_path / "twice" / "metrics.csv").read_text() == metrics


@pytest.mark.process
def test_an_env_this_machine_cannot_build_is_refused_before_any_service_or_folder(
    tmp_path,
) -> None:
    result = nsres("run", "--set", "env.id=NoSuchEnv-v0", "--out-dir", str(tmp_path / "runs"))
    assert result.returncode == 2, result.stderr
    assert result.stderr == (
        "nsres run: config error: env.id: unknown env id 'NoSuchEnv-v0': not an ALE game nor"
        " a gymnasium id (Environment `NoSuchEnv` doesn't exist.)\n"
    )
    assert not (tmp_path / "runs").exists()


@pytest.mark.process
@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["strategy.noise_table_size=1024"],
            "strategy.noise_table_size (1,024) is smaller than θ (1,009,058 parameters,",
        ),
        (
            ["env.id=CartPole-v1", "policy.hidden=1000000,1000000"],
            "the policy has 1,000,008,000,002 parameters (policy.hidden = [1000000, 1000000]);",
        ),
    ],
)
def test_a_theta_no_run_can_have_is_refused_before_any_service_or_folder(
    tmp_path, overrides: list[str], message: str
) -> None:
    """The master refused it (or died on torch's allocation), once the router, archive and
    workers had started and the run folder was written; still without loading torch."""
    sets = [arg for override in overrides for arg in ("--set", override)]
    result = nsres("run", *sets, "--out-dir", str(tmp_path / "runs"), imports=True)
    assert result.returncode == 2, said(result.stderr)[-3000:]
    assert said(result.stderr).startswith(f"nsres run: config error: {message}")
    assert not (tmp_path / "runs").exists()
    assert not imported_torch(result.stderr)


def test_a_repeatable_flag_replaces_its_environment_default(monkeypatch) -> None:
    """NSRES_CONNECT=a with --connect b connects to b only: the flag wins, as documented."""
    monkeypatch.setenv("NSRES_CONNECT", "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447")
    parser = cli.build_parser("worker")
    assert parser.parse_args(["worker"]).connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    args = parser.parse_args(["worker", "--connect", "tcp/b:1", "--connect", "tcp/c:2"])
    assert args.connect == ["tcp/b:1", "tcp/c:2"]


def test_nsres_overrides_keeps_a_list_value_s_commas(monkeypatch) -> None:
    """NSRES_OVERRIDES=policy.hidden=8,8 was split into 'policy.hidden=8' and '8' (a --set
    error); a comma splits it only before the next SECTION.FIELD=."""
    monkeypatch.setenv("NSRES_OVERRIDES", "policy.hidden=8,8, strategy.sigma=0.5,run.seed=2")
    args = cli.build_parser("run").parse_args(["run"])
    assert args.overrides == ["policy.hidden=8,8", " strategy.sigma=0.5", "run.seed=2"]
    assert resolve_config(args).policy.hidden == (8, 8)


@pytest.mark.usefixtures("no_nsres_environment")
@pytest.mark.parametrize(
    ("variable", "value", "argv", "said"),
    [
        ("NSRES_LOG_LEVEL", "verbose", ["report", "runs"], "--log-level: invalid choice"),
        ("NSRES_LOG_FORMAT", "xml", ["status"], "--log-format: invalid choice: 'xml'"),
        ("NSRES_COLUMN", "bogus", ["plot", "runs"], "--column: invalid choice: 'bogus'"),
        ("NSRES_FORMAT", "html", ["report", "runs"], "--format: invalid choice: 'html'"),
        ("NSRES_GENERATIONS", "abc", ["run"], "--generations: invalid int value: 'abc'"),
        ("NSRES_TIMEOUT", "nan", ["status"], "--timeout: must be a finite number of seconds"),
        ("NSRES_ROLE", "bogus", ["health"], "--role: invalid choice: 'bogus'"),
        ("NSRES_JSON", "maybe", ["eval", "runs/x"], "--json: expected one of 1, true"),
        ("NSRES_SEED", "-1", ["replay", "runs/x"], "--seed: must be an integer in 0.."),
    ],
)
def test_an_environment_variable_is_checked_as_its_flag_and_named(
    variable: str, value: str, argv: list[str], said: str, monkeypatch, capsys
) -> None:
    """NSRES_LOG_LEVEL=verbose was an AttributeError traceback, NSRES_FORMAT=html ignored."""
    monkeypatch.setenv(variable, value)
    with pytest.raises(SystemExit) as stopped:
        cli.main(argv)
    assert stopped.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"nsres {argv[0]}: {variable}={value}: {said}"), err
    assert err.count("\n") == 1


@pytest.mark.usefixtures("no_nsres_environment")
@pytest.mark.parametrize(
    ("variable", "value", "argv", "said"),
    [
        ("NSRES_WORKERS", "0", ["run"], "NSRES_WORKERS (--workers) must be an integer >= 1"),
        ("NSRES_LEASE", "-1", ["master"], "NSRES_LEASE (--lease) must be a number of seconds"),
        ("NSRES_WORKER_ID", "a/b", ["worker"], "NSRES_WORKER_ID (--worker-id): 'a/b' is not"),
        ("NSRES_CONNECT", "bogus", ["worker"], "NSRES_CONNECT 'bogus': expected PROTO/ADDRESS"),
        ("NSRES_LISTEN", "tcp/0.0.0.0:0", ["run"], "NSRES_LISTEN (--listen) 'tcp/0.0.0.0:0': "),
    ],
)
def test_a_value_checked_after_parsing_names_the_variable_it_came_from(
    variable: str, value: str, argv: list[str], said: str, monkeypatch, capsys, tmp_path
) -> None:
    """These were checked after argparse, so a bad NSRES_* value was blamed on the flag."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(variable, value)
    assert cli.main(argv) == 2
    assert said in capsys.readouterr().err


def test_the_flag_is_named_when_the_flag_gave_the_bad_value(monkeypatch, capsys) -> None:
    monkeypatch.setenv("NSRES_WORKERS", "3")
    monkeypatch.setenv("NSRES_CONNECT", "tcp/127.0.0.1:1")
    assert cli.main(["run", "--workers", "0"]) == 2
    assert "config error: --workers must be an integer >= 1" in capsys.readouterr().err
    assert cli.main(["worker", "--connect", "bogus"]) == 2
    assert "nsres worker: --connect 'bogus'" in capsys.readouterr().err


@pytest.mark.usefixtures("no_nsres_environment")
def test_an_environment_variable_stands_for_a_required_option_and_empty_is_unset(
    monkeypatch, capsys
) -> None:
    from services.inspection import health

    monkeypatch.setenv("NSRES_ROLE", "router")
    assert cli.build_parser("health").parse_args(["health"]).role == "router"
    monkeypatch.setenv("NSRES_ROLE", "bogus")  # the healthcheck's own parser checks it too
    with pytest.raises(SystemExit) as stopped:
        health.main([])
    assert stopped.value.code == 2
    assert capsys.readouterr().err.startswith("nsres health: NSRES_ROLE=bogus: --role: invalid")
    monkeypatch.setenv("NSRES_RUN_ID", "")  # compose's "no id": not an empty --run-id
    monkeypatch.setenv("NSRES_LOG_LEVEL", "")
    args = cli.build_parser("run").parse_args(["run"])
    assert args.run_id is None and args.log_level == "info"


@pytest.mark.usefixtures("no_nsres_environment")
@pytest.mark.parametrize(
    ("name", "prefix"),
    [("my preset é", "my-preset-2"), ("maze.v2", "maze-v2-2"), ("x" * 60, "x" * 48 + "-2")],
)
def test_a_preset_files_name_gives_a_valid_default_run_id(name, prefix, tmp_path) -> None:
    """It was refused as `run.run_id must match ...`, blaming an id the user never gave."""
    from common import wire
    from services.args import resolve_config

    preset = tmp_path / f"{name}.toml"
    preset.write_text((CONFIG_DIR / "quickstart.toml").read_text())
    config = resolve_config(cli.build_parser("run").parse_args(["run", "--preset", str(preset)]))
    assert config.run.run_id.startswith(prefix)
    assert wire.check_run(config.run.run_id) == config.run.run_id


@pytest.mark.usefixtures("no_nsres_environment")
def test_a_config_or_preset_that_is_a_directory_is_one_line(tmp_path, capsys) -> None:
    """A directory named d.toml was an IsADirectoryError traceback."""
    folder = tmp_path / "d.toml"
    folder.mkdir()
    for flag in ("--config", "--preset"):
        assert cli.main(["run", flag, str(folder), "--out-dir", str(tmp_path / "runs")]) == 2
        err = capsys.readouterr().err
        assert err == f"nsres run: config error: {flag} {folder}: a directory, not a config file\n"
    assert not (tmp_path / "runs").exists()
