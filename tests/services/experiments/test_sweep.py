"""``nsres sweep --connect``, ``--novelty`` and ``--parallel``, without processes: the runs a
sweep makes and what it would start, on an external bus or its own, one at a time or K at
once (with a stand-in launch: K going, resumable, stopped as a whole)."""

from __future__ import annotations

import re

import pytest

from common.analysis.sweeps import parse_kinds, sweep_configs
from common.bus import ZenohArgsError
from common.config import ConfigError, NoveltyKind, load_config, preset_path
from common.storage.runfiles import RunFiles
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


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seeds", "0-40000000"], "'0-40000000' holds more than 10,000 values"),
        (["--seeds", "0-9999,10000"], "holds more than 10,000 values"),
        (["--k", "4-1"], "the range '4-1' runs backwards; write 1-4"),
        (["--k", "10,0"], r"--k 0: novelty.k must be in \[1, 10000\], got 0"),
        (["--seeds", "0,99999999999999999999"], r"--seeds 99999999999999999999: run.seed must"),
        (["--set", "run.seed=3"], "--set run.seed: the sweep sets it for each run; use --seeds"),
        (["--set", "run.run_id=x"], "--set run.run_id: the sweep sets it .*; use --name"),
        (["--set", "run.out_dir=x"], "--set run.out_dir: .*; use --out-dir"),
        (["--k", "3", "--set", "novelty.k=5"], "--set novelty.k: .*; use --k"),
        (["--novelty", "knn", "--set", "novelty.kind=lid"], "--set novelty.kind: .*--novelty"),
    ],
)
def test_a_sweep_option_that_cannot_be_meant_is_one_line_at_once(extra, message, capsys) -> None:
    code = cli.main(["sweep", "--preset", "maze-es", "--out-dir", "/nonexistent/o", *extra])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert re.search(message, err), err


def test_a_preset_file_name_a_run_id_cannot_hold_still_names_the_runs(tmp_path) -> None:
    preset = tmp_path / ("my preset é." + "x" * 60 + ".toml")
    preset.write_text(preset_path("maze-es").read_text())
    args = sweep_args("--preset", str(preset), "--seeds", "0", "--novelty", "hybrid",
                      "--k", "1000", "--out-dir", str(tmp_path / "o"))  # fmt: skip
    (config,) = sweep.plan_sweep(args).configs
    run_id = config.run.run_id
    assert run_id.startswith("my-preset-x") and run_id.endswith("-hybrid-k1000-s0")
    assert len(run_id) <= 64 and re.fullmatch(r"[A-Za-z0-9_-]+", run_id)


def test_a_folder_named_like_a_preset_file_is_one_line(tmp_path, capsys) -> None:
    (tmp_path / "d.toml").mkdir()
    code = cli.main(["sweep", "--preset", str(tmp_path / "d.toml"), "--out-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert f"preset {tmp_path / 'd.toml'}: cannot read it: Is a directory" in err


def test_a_sweep_resumes_whatever_its_out_dir_is_spelled(tmp_path, monkeypatch) -> None:
    """swpA, swpA/, ./swpA, the absolute path and a moved folder are all the same sweep."""
    monkeypatch.chdir(tmp_path)
    args = sweep_args("--preset", "maze-es", "--seeds", "0", "--out-dir", "swpA")
    (config,) = sweep.plan_sweep(args).configs
    RunFiles(tmp_path / "swpA" / config.run.run_id).create(config)
    for spelled in ("swpA/", "./swpA", str(tmp_path / "swpA")):
        args = sweep_args("--preset", "maze-es", "--seeds", "0", "--out-dir", spelled)
        assert len(sweep.plan_sweep(args).configs) == 1
    (tmp_path / "swpA").rename(tmp_path / "moved")
    args = sweep_args("--preset", "maze-es", "--seeds", "0", "--out-dir", "moved")
    assert len(sweep.plan_sweep(args).configs) == 1
    other = sweep_args("--preset", "maze-es", "--seeds", "0", "--out-dir", "moved",
                       "--set", "strategy.sigma=0.5")  # fmt: skip
    with pytest.raises(ConfigError, match=r"holds another experiment .strategy\.sigma"):
        sweep.plan_sweep(other)


# --- --parallel K, with a stand-in launch (no processes) ------------------------------


@pytest.mark.parametrize("value", ["0", "-1", "two", "1.5", ""])
def test_a_bad_parallel_is_one_line_and_starts_nothing(value, capsys, monkeypatch) -> None:
    monkeypatch.setattr("services.launcher.launch", lambda *a, **k: pytest.fail("launched"))
    code = cli.main(["sweep", "--connect", ROUTER, "--parallel", value])
    err = capsys.readouterr().err
    assert code == 2
    assert err == f"nsres sweep: config error: --parallel must be an integer >= 1, got {value!r}\n"


def test_on_one_machine_the_runs_at_once_share_the_cores(monkeypatch) -> None:
    monkeypatch.setattr("os.cpu_count", lambda: 8)
    assert sweep.local_workers(sweep_args(), None, 1) == 8
    assert sweep.local_workers(sweep_args(), None, 3) == 2
    assert sweep.local_workers(sweep_args(), None, 16) == 1
    assert sweep.local_workers(sweep_args("--workers", "5"), None, 3) == 5


class Launches:
    """A stand-in for services.launcher.launch: each run takes ``seconds`` (or ends with
    ``codes[run]`` once ``together`` runs have started), and the most runs going at once is
    counted."""

    def __init__(
        self, seconds: float = 0.2, codes: dict[str, int] | None = None, together: int = 1
    ) -> None:
        import threading

        self.seconds, self.codes, self.together = seconds, codes or {}, together
        self.calls: list[dict[str, object]] = []
        self.going = self.most = 0
        self.lock, self.started = threading.Lock(), threading.Event()

    def __call__(self, config, workers, resume=False, cancel=None, progress=True, **_k) -> int:
        with self.lock:
            self.calls.append({"run": config.run.run_id, "resume": resume, "progress": progress,
                               "cancel": cancel is not None})  # fmt: skip
            self.going += 1
            self.most = max(self.most, self.going)
            if len(self.calls) >= self.together:
                self.started.set()
        code = self.codes.get(config.run.run_id, 0)
        if code != 0:
            self.started.wait(10.0)  # the others have started before this one ends
        if cancel is not None and code == 0:
            code = 130 if cancel.wait(self.seconds) else 0  # stopped as Ctrl-C would
        with self.lock:
            self.going -= 1
        return code


SEEDS = ["--seeds", "0-4", "--generations", "2", "--name", "par"]

ROW = {k: 1.0 for k in ("eval_return", "best_eval_return", "return_max", "knn_mean", "lid_mean",
                        "wall_s")}  # fmt: skip


def folders(
    out, generations: dict[int, list[int]], checkpoint: bool = True, budget: int = 2
) -> None:
    """Run folders of the sweep of budget generations: seed -> the generations its metrics
    hold (with a checkpoint unless told: a results copy holds config.toml and metrics.csv)."""
    from common.storage.runfiles import RunFiles

    args = sweep_args("--out-dir", str(out), *SEEDS, "--generations", str(budget))
    for config in sweep.plan_sweep(args).configs:
        rows = generations.get(config.run.seed)
        if rows is None:
            continue
        files = RunFiles(out / config.run.run_id)
        files.create(config)
        for g in rows:
            files.append_metrics({"generation": g, **ROW})
        if checkpoint:
            files.latest.parent.mkdir(parents=True, exist_ok=True)
            files.latest.write_bytes(b"a checkpoint")


def statuses(out) -> list[str]:
    import csv

    with open(out / "par-sweep.csv", newline="") as f:
        return [row["status"] for row in csv.DictReader(f)]


def test_parallel_keeps_k_runs_going_and_skips_resumes_and_starts_as_one_at_a_time(
    tmp_path, monkeypatch, capsys
) -> None:
    launches = Launches()
    monkeypatch.setattr("services.launcher.launch", launches)
    folders(tmp_path, {0: [0, 1], 2: [0]})  # s0 finished, s2 interrupted after generation 0
    code = cli.main(["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS,
                     "--parallel", "2"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert statuses(tmp_path) == ["done", "ran", "resumed", "ran", "ran"]
    assert launches.most == 2  # two at once, never more
    assert sorted((c["run"], c["resume"]) for c in launches.calls) == [
        ("par-k10-s1", False), ("par-k10-s2", True), ("par-k10-s3", False), ("par-k10-s4", False),
    ]  # fmt: skip
    assert all(c["cancel"] and not c["progress"] for c in launches.calls)  # masters to logs


def test_an_interrupted_run_stops_the_others_and_starts_no_more(
    tmp_path, monkeypatch, capsys
) -> None:
    launches = Launches(seconds=30.0, codes={"par-k10-s1": 130}, together=2)  # s1 got Ctrl-C
    monkeypatch.setattr("services.launcher.launch", launches)
    code = cli.main(["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS,
                     "--parallel", "2"])  # fmt: skip
    assert code == 130
    assert "nsres sweep: interrupted; run it again to resume" in capsys.readouterr().err
    assert sorted(c["run"] for c in launches.calls) == ["par-k10-s0", "par-k10-s1"]  # no s2-s4
    assert statuses(tmp_path) == ["failed", "failed"]  # s0 stopped too, each resumable
    launches = Launches(seconds=0.0)
    monkeypatch.setattr("services.launcher.launch", launches)
    again = cli.main(["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS,
                      "--parallel", "3"])  # fmt: skip
    assert again == 0 and statuses(tmp_path) == ["ran"] * 5


@pytest.mark.parametrize("seed", [0, 3])
def test_a_damaged_metrics_csv_is_one_line_naming_it_and_starts_no_run(
    seed: int, tmp_path, monkeypatch, capsys
) -> None:
    """Seed 3's folder damaged: named before seeds 0-2 run, not when its turn comes."""
    launches = Launches()
    monkeypatch.setattr("services.launcher.launch", launches)
    folders(tmp_path, {seed: [0, 1]})
    metrics = tmp_path / f"par-k10-s{seed}" / "metrics.csv"
    header, rest = metrics.read_text().split("\n", 1)
    metrics.write_text(f"{header}\ngarbage,not,a,row\n{rest}")  # it crashed in int(NaN)
    before = metrics.read_bytes()
    code = cli.main(["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    said = f"{metrics} line 2: generation 'garbage' is not a non-negative integer"
    assert err.splitlines()[-1].startswith(f"nsres sweep: config error: {said}")
    assert launches.calls == [] and metrics.read_bytes() == before


def test_a_finished_run_without_checkpoints_is_skipped_and_left_whole(
    tmp_path, monkeypatch, capsys
) -> None:
    """A results copy (config.toml and metrics.csv only) of a finished run: done, not
    emptied and trained again."""
    launches = Launches(seconds=0.0)
    monkeypatch.setattr("services.launcher.launch", launches)
    folders(tmp_path, {0: [0, 1]}, checkpoint=False)
    metrics = tmp_path / "par-k10-s0" / "metrics.csv"
    before = metrics.read_bytes()
    code = cli.main(["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS])
    assert code == 0, capsys.readouterr().err
    assert statuses(tmp_path) == ["done", "ran", "ran", "ran", "ran"]
    assert "par-k10-s0" not in [c["run"] for c in launches.calls]
    assert metrics.read_bytes() == before


def test_rows_without_a_checkpoint_are_refused_naming_the_folder_and_kept(
    tmp_path, monkeypatch, capsys
) -> None:
    """Rows a fresh start would throw away and a resume cannot go on from: one line, before
    any run starts, and the rows stay."""
    launches = Launches(seconds=0.0)
    monkeypatch.setattr("services.launcher.launch", launches)
    folders(tmp_path, {3: [0, 1]}, checkpoint=False, budget=3)
    metrics = tmp_path / "par-k10-s3" / "metrics.csv"
    before = metrics.read_bytes()
    argv = ["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS]
    code = cli.main([*argv, "--generations", "3"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert f"{tmp_path / 'par-k10-s3'} holds the metrics of generations 0-1 of 3 but" in err
    assert launches.calls == [] and metrics.read_bytes() == before


def test_a_lone_generation_0_row_without_a_checkpoint_is_played_again(
    tmp_path, monkeypatch, capsys
) -> None:
    """What a crash between generation 0's row and its checkpoint leaves: a fresh start,
    which plays that row again (``nsres run`` would refuse the folder)."""
    launches = Launches(seconds=0.0)
    monkeypatch.setattr("services.launcher.launch", launches)
    folders(tmp_path, {0: [0]}, checkpoint=False)
    code = cli.main(["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS])
    assert code == 0, capsys.readouterr().err
    assert launches.calls[0] == {"run": "par-k10-s0", "resume": False, "progress": True,
                                 "cancel": False}  # fmt: skip
    files = RunFiles(tmp_path / "par-k10-s0")
    assert not files.holds_run()  # so the launcher's fresh start may go on there
    files.create(load_config(files.config_path))
    assert files.read_metrics() == []  # and plays generation 0 again


def test_a_larger_budget_resumes_a_run_and_a_smaller_one_is_refused(
    tmp_path, monkeypatch, capsys
) -> None:
    """--generations 3 over a finished 2-generation run: the same experiment, resumed to 3
    (as `nsres run --resume --generations 3`); --generations 1 is refused, as there."""
    launches = Launches(seconds=0.0)
    monkeypatch.setattr("services.launcher.launch", launches)
    folders(tmp_path, {0: [0, 1]})
    argv = ["sweep", "--connect", ROUTER, "--out-dir", str(tmp_path), *SEEDS]
    assert cli.main([*argv, "--seeds", "0", "--generations", "3"]) == 0, capsys.readouterr().err
    assert [(c["run"], c["resume"]) for c in launches.calls] == [("par-k10-s0", True)]
    assert statuses(tmp_path) == ["resumed"]
    launches.calls.clear()
    capsys.readouterr()
    assert cli.main([*argv, "--seeds", "0", "--generations", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and launches.calls == [], err
    assert "nsres sweep: run.generations = 1 is fewer than the 2 generations run par-k10-s0" in err
    assert f"has done ({tmp_path / 'par-k10-s0' / 'metrics.csv'}); give --generations 2" in err
