"""``nsres sweep --connect`` and ``--novelty``, without processes: the runs a sweep makes
and what it would start, on an external bus or its own."""

from __future__ import annotations

import pytest

from common.analysis.sweeps import parse_kinds, sweep_configs
from common.bus import ZenohArgsError
from common.config import ConfigError, NoveltyKind, load_config
from services import cli
from services.experiments import sweep
from services.launcher import ExternalBus, RunPlan

ROUTER = "tcp/10.0.0.1:7447"

pytestmark = pytest.mark.usefixtures("no_nsres_environment")


def sweep_args(*extra: str) -> object:
    """Parsed ``nsres sweep`` arguments."""
    return cli.build_parser("sweep").parse_args(["sweep", *extra])


def test_novelty_kinds_are_a_sweep_axis_with_their_own_run_ids() -> None:
    base = load_config("quickstart", {"novelty.kind": "lid"})
    kinds = parse_kinds("knn,lid,knn", "--novelty")
    assert kinds == [NoveltyKind.KNN, NoveltyKind.LID]
    configs = sweep_configs(base, "fb", [0, 1], [10], kinds)
    assert [c.run.run_id for c in configs] == [
        "fb-knn-k10-s0", "fb-knn-k10-s1", "fb-lid-k10-s0", "fb-lid-k10-s1",
    ]  # fmt: skip
    assert [c.novelty.kind for c in configs] == [NoveltyKind.KNN] * 2 + [NoveltyKind.LID] * 2
    assert [c.run.seed for c in configs] == [0, 1, 0, 1]
    plain = sweep_configs(base, "fb", [0, 1], [10])  # without --novelty: the ids as before
    assert [(c.run.run_id, c.novelty.kind) for c in plain] == [
        ("fb-k10-s0", NoveltyKind.LID), ("fb-k10-s1", NoveltyKind.LID),
    ]  # fmt: skip
    with pytest.raises(ValueError, match="--novelty: expected novelty kinds among knn, lid"):
        parse_kinds("knn,nearest", "--novelty")


def test_connect_gives_the_archive_and_master_the_lab_router_and_no_local_workers() -> None:
    args = sweep_args("--connect", ROUTER, "--zenoh-config", "master.json5",
                      "--archive-zenoh-config", "archive.json5", "--cfg", "a/b:1")  # fmt: skip
    bus = sweep.external_bus(args)
    assert bus is not None and sweep.local_workers(args, bus) == 0
    common = ["--mode", "client", "--connect", ROUTER, "--cfg", "a/b:1"]
    assert bus.argv("master") == [*common, "--zenoh-config", "master.json5"]
    assert bus.argv("archive") == [*common, "--zenoh-config", "master.json5",
                                   "--zenoh-config", "archive.json5"]  # fmt: skip
    two = sweep_args("--connect", ROUTER, "--connect", "tcp/10.0.0.2:7447", "--workers", "2")
    bus = sweep.external_bus(two)
    assert bus is not None and bus.connect == (ROUTER, "tcp/10.0.0.2:7447")
    assert sweep.local_workers(two, bus) == 2


def test_a_run_on_an_external_bus_starts_its_services_as_its_clients(tmp_path) -> None:
    from common.storage.runfiles import RunFiles

    config = load_config("quickstart", {"run.run_id": "r", "run.out_dir": str(tmp_path)})
    plan = RunPlan(config, RunFiles(tmp_path / "r"), 0, [], "plain", "info",
                   bus=ExternalBus((ROUTER,), "client"), resume_hint="again")  # fmt: skip
    argv = plan._argv("archive", "tcp/127.0.0.1:1", ["--run", "r"])
    assert argv[argv.index("archive") + 1 :][:4] == ["--mode", "client", "--connect", ROUTER]
    assert "tcp/127.0.0.1:1" not in argv
    assert plan.resume_command() == "again"
    local = RunPlan(config, RunFiles(tmp_path / "r"), 1, [], "plain", "info")
    assert "tcp/127.0.0.1:1" in local._argv("archive", "tcp/127.0.0.1:1", [])


@pytest.mark.parametrize(
    ("extra", "error", "message"),
    [
        (["--connect", ROUTER, "--listen", "tcp/0.0.0.0:7447"], ZenohArgsError, "--listen"),
        (["--connect", ROUTER, "--mode", "router"], ZenohArgsError, "--mode router"),
        (["--connect", "not an endpoint"], ZenohArgsError, "--connect"),
        (["--workers", "0"], ConfigError, "--workers must be an integer >= 1"),
        (
            ["--connect", ROUTER, "--workers", "-1"],
            ConfigError,
            "--workers must be an integer >= 0",
        ),
    ],
)
def test_sweep_refuses_what_it_cannot_do(extra, error, message) -> None:
    args = sweep_args(*extra)
    with pytest.raises(error, match=message):
        sweep.local_workers(args, sweep.external_bus(args))


def test_sweep_with_listen_fails_with_one_line(capsys) -> None:
    code = cli.main(["sweep", "--connect", ROUTER, "--listen", "tcp/0.0.0.0:7447"])
    assert code == 2
    assert "nsres sweep: --listen: a sweep listens nowhere" in capsys.readouterr().err


def test_sweep_takes_the_presets_own_k_unless_told() -> None:
    parser = cli.build_parser("sweep")
    args = parser.parse_args(["sweep", "--preset", "maze-nsr-es-knn"])
    base = sweep.base_config(args)
    assert base.novelty.k == 5 and sweep.sweep_ks(args, base) == [5]
    args = parser.parse_args(["sweep", "--preset", "maze-nsr-es-knn", "--k", "3,10"])
    assert sweep.sweep_ks(args, sweep.base_config(args)) == [3, 10]
