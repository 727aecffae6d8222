"""``nsres bench``: the JSON shape other tools read, and every measurement on tiny sizes.

The real sizes take minutes; here each measurement runs end to end on sizes that take
seconds, and the tests check what comes out (names, units, finite values, exactness
checks inside the measurements), never how fast anything was.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from services.bench import archive, bus, main, master, pool, report, scale, scaling, worker

TINY_MASTER = {
    "strategy.population": 8,
    "env.timestep_limit": 50,
    "strategy.noise_table_size": 2_000_000,
    "policy.ref_batch_size": 16,
}


def tiny(root: Path, **changes) -> report.BenchSettings:
    """Sizes that take seconds."""
    base = {
        "quick": True,
        "root": root,
        "worker_rounds": 1,
        "worker_block_s": 0.05,
        "scaling": {"env.timestep_limit": 40, "strategy.population": 4},
        "scaling_order": (1, 2),
        "master": TINY_MASTER,
        "fake_workers": 3,
        "fake_episode_s": 0.01,
        "master_generations": 1,
        "archive_entries": 30,
        "archive_steps": 200,
        "archive_queries": 3,
        "plain_queries": 2,
        "broadcasts": 2,
        "scale_workers": (2, 8),
        "scale_master": TINY_MASTER,
        "scale_generations": 1,
        "replica_entries": 20,
        "replica_steps": 200,
        "replica_clients": 4,
        "replica_round_s": 0.3,
        "replica_order": (1, 2),
        "pool_workers": 4,
        "pool_generations": 1,
    }
    return report.BenchSettings(**(base | changes))


def check(figures: list[report.Figure], names: tuple[str, ...], goals: bool = True) -> None:
    assert [f.name for f in figures] == list(names)
    for f in figures:
        assert not f.unavailable, f
        assert math.isfinite(f.ours) and f.ours > 0, f
        assert math.isfinite(f.reference) and f.reference > 0, f
        assert f.ratio == pytest.approx(f.ours / f.reference)
        assert f.unit and f.goal and f.reference_is
        assert isinstance(f.met, bool) or (not goals and f.met is None and f.goal == "–"), f


def fixed(name: str, ours: float = 2.0) -> report.Figure:
    return report.Figure(name, ours, 4.0, "ms", "a reference", "≤ 1", True)


def test_json_has_every_figure_with_exactly_its_four_fields(monkeypatch, capsys, tmp_path):
    stubs = {
        group: (lambda _settings, names=names: [fixed(n) for n in names])
        for group, names in report.GROUPS.items()
    }
    monkeypatch.setattr(main, "MEASURES", stubs)
    args = argparse.Namespace(quick=True, json=True, only=list(report.GROUPS), dir=str(tmp_path))
    assert main.run(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == list(report.FIGURES)
    for entry in out.values():
        assert entry == {"ours": 2.0, "reference": 4.0, "ratio": 0.5, "unit": "ms"}


def test_the_table_names_the_machine_and_every_figure(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(main, "MEASURES", {"bus": lambda _s: [fixed("theta_broadcast_ms")]})
    args = argparse.Namespace(quick=False, json=False, only=None, dir=str(tmp_path))
    assert main.run(args) == 0
    out = capsys.readouterr().out
    assert report.machine() in out and "theta_broadcast_ms" in out and "| 0.5 |" in out


def test_the_default_run_measures_every_group_and_prints_every_figure(
    monkeypatch, capsys, tmp_path
):
    stubs = {
        group: (lambda _settings, names=names: [fixed(n) for n in names])
        for group, names in report.GROUPS.items()
    }
    monkeypatch.setattr(main, "MEASURES", stubs)
    args = argparse.Namespace(quick=True, json=True, only=None, dir=str(tmp_path))
    assert main.run(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == list(report.FIGURES)
    assert {"archive_replicas_speedup", "master_ops_per_s_256", "worker_vs_emulator"} <= set(out)


def test_an_unavailable_figure_says_why_instead_of_a_number() -> None:
    figure = report.Figure(
        "archive_replicas_speedup", math.nan, 50.0, "queries/s", "one archive", "≥ 1.8", None,
        unavailable=scale.UNAVAILABLE,
    )  # fmt: skip
    entry = json.loads(json.dumps(figure.as_json(), allow_nan=False))
    assert entry == {
        "ours": None,
        "reference": 50.0,
        "ratio": None,
        "unit": "queries/s",
        "unavailable": scale.UNAVAILABLE,
    }
    row = report.table([figure], tiny(Path("/tmp")), 1.0, "0.1").splitlines()[-1]
    assert "not measured: replicas not available" in row and "| – |" in row


def test_json_gives_the_published_details_only() -> None:
    figure = report.Figure(
        "archive_replicas_speedup", 90.0, 50.0, "queries/s", "one archive", "≥ 1.8", True,
        details={"cores": 2.0, "cpu_s_per_query_a": 0.01}, published=("cpu_s_per_query_a",),
    )  # fmt: skip
    assert figure.as_json()["details"] == {"cpu_s_per_query_a": 0.01}
    assert "details" not in report.Figure("x", 1.0, 2.0, "s", "y", "–", None).as_json()


def test_the_groups_cover_the_figures_once() -> None:
    assert sorted(n for names in report.GROUPS.values() for n in names) == sorted(report.FIGURES)
    assert set(report.GROUPS) == set(main.MEASURES)


def test_worker_figures_and_the_parts_of_a_step(tmp_path) -> None:
    figures = worker.measure_worker(tiny(tmp_path))
    check(figures, report.GROUPS["worker"])
    parts = figures[0].details
    assert set(parts) == {
        "emulator_us",
        "env_us",
        "network_us",
        "ours_us",
        "vbn_ms",
        "episode_steps",
    }
    assert all(math.isfinite(v) and v > 0 for v in parts.values()), parts
    assert parts["emulator_us"] == pytest.approx(1e6 / figures[0].reference)
    (line,) = [n for n in report.notes(figures) if n.startswith("worker, µs a step")]
    assert f"ALE alone {parts['emulator_us']:.0f};" in line
    assert f"0.6× ALE allows {parts['emulator_us'] / 0.6:.0f}" in line


def test_archive_figure_checks_the_fast_path_against_the_plain_one(tmp_path) -> None:
    (figure,) = archive.measure_archive(tiny(tmp_path))
    check([figure], report.GROUPS["archive"])


@pytest.mark.process
def test_broadcast_figure(tmp_path) -> None:
    (figure,) = bus.measure_broadcast(tiny(tmp_path))
    check([figure], report.GROUPS["bus"])
    assert figure.details["arrival_ms"] > 0 and figure.details["decode_ms"] > 0


@pytest.mark.process
def test_master_figures_from_a_real_master_with_fake_workers(tmp_path) -> None:
    figures = master.measure_master(tiny(tmp_path))
    check(figures, report.GROUPS["master"])
    details = figures[0].details
    assert details["generations"] == 1
    assert 0 < details["overhead_s"] < details["generation_s"]
    parts = [details[key] for key in ("tell_s", "checkpoint_s", "archive_s")]
    assert all(part > 0 for part in parts) and sum(parts) < details["overhead_s"], details
    assert report.notes(figures)


@pytest.mark.process
def test_scaling_figure_from_real_runs(tmp_path) -> None:
    check(scaling.measure_scaling(tiny(tmp_path)), report.GROUPS["scaling"])


@pytest.mark.process
def test_the_load_rig_from_a_real_master_and_archives_with_simulated_workers(
    monkeypatch, tmp_path
) -> None:
    stub = report.Figure("pool_two_runs_vs_one", 2.0, 1.0, "episodes/s", "one run", "≥ 1.5", True)
    monkeypatch.setattr(pool, "measure_pool", lambda _settings: [stub])  # its own test below
    figures = scale.measure_scale(tiny(tmp_path))
    by_name = {f.name: f for f in figures}
    replicas = scale.replicas_available()
    names = report.GROUPS["scale"]
    two = ("archive_queries_per_s_2", "archive_replicas_speedup", "archive_replica_share_min")
    measured = names if replicas else tuple(n for n in names if n not in two)
    check([f for f in figures if not f.unavailable], measured, False)
    assert figures[-1] is stub
    top = by_name["master_ops_per_s_256"].details
    assert top["queries"] > 0 and top["query_failures"] == 0, top  # real novelty answers
    assert by_name["master_ops_per_s_256"].ours == pytest.approx(
        top["claims_per_s"] + top["results_per_s"]
    )
    assert by_name["master_ops_per_cpu_s_256"].ours > 0
    assert by_name["master_ops_per_episode_256"].ours >= 1.0  # at least the result itself
    assert 0.0 <= by_name["master_idle_fraction_256"].ours <= 1.0
    growth = by_name["master_generation_256_vs_16"]
    assert set(growth.details) == {"generation_s_2", "generation_s_8"}
    times = growth.details
    assert growth.ratio == pytest.approx(times["generation_s_8"] / times["generation_s_2"])
    if not replicas:
        assert [by_name[n].unavailable for n in two] == [scale.UNAVAILABLE] * 3
    notes = report.notes(figures)
    assert any(n.startswith("load rig, master time per generation") for n in notes), notes
    assert any(n.startswith("load rig, cores: ") for n in notes), notes
    assert any(n.startswith("load rig, idle at the most workers: ") for n in notes), notes
    if replicas:
        assert any(n.startswith("archive replicas (") for n in notes), notes
        assert by_name["archive_replica_share_min"].ours <= 0.5
        shown = by_name["archive_replicas_speedup"].as_json()["details"]  # in --json
        for name in ("single", "a", "b"):
            assert isinstance(shown[f"cpu_s_per_query_{name}"], float), shown
        assert shown["share_a"] + shown["share_b"] == pytest.approx(1.0)


@pytest.mark.process
def test_the_pool_figure_from_real_masters_on_one_simulated_pool(tmp_path) -> None:
    figures = pool.measure_pool(tiny(tmp_path))
    check(figures, ("pool_two_runs_vs_one",))
    details = figures[0].details
    episodes = TINY_MASTER["strategy.population"]  # a generation's train episodes at least
    assert details["episodes_1"] >= episodes, details
    assert details["episodes_2"] >= details["episodes_1"] + episodes, details
    assert figures[0].ours == pytest.approx(details["episodes_per_s_2"])
    assert figures[0].reference == pytest.approx(details["episodes_per_s_1"])
    for runs in (1, 2):
        assert 0.0 < details[f"cpu_busy_{runs}"] <= 1.0, details
    assert set(figures[0].as_json()["details"]) == {"cpu_busy_1", "cpu_busy_2", "cores"}
    notes = report.notes(figures)
    assert any(n.startswith("load rig, pool of 4 simulated following workers") for n in notes)
    assert any(re.search(r"cores were \d+ % busy with one run, \d+ % with two", n)
               for n in notes), notes  # fmt: skip
    routers = sorted((tmp_path / "logs").glob("pool-router-*.log"))  # its own process, as deployed
    assert [p.name.split("-")[2] for p in routers] == ["1", "2"], routers
    assert all("zenoh router listening on tcp/127.0.0.1:" in p.read_text() for p in routers)


def test_the_busy_fraction_is_taken_between_the_samples_around_the_span() -> None:
    cpu = pool.CpuBusy()
    cpu.samples = [(0.0, 0, 0), (1.0, 50, 100), (2.0, 150, 200), (3.0, 160, 300)]
    assert cpu.between(1.0, 2.0) == pytest.approx(1.0)
    assert cpu.between(1.5, 2.5) == pytest.approx(110 / 200)  # samples at 1.0 and 3.0
    assert cpu.between(0.0, 3.0) == pytest.approx(160 / 300)
    assert math.isnan(pool.CpuBusy().between(0.0, 1.0))  # no samples


@pytest.mark.process
def test_peak_rss_of_an_exited_child_is_not_this_process(tmp_path) -> None:
    """An exited, not yet reaped child has no VmHWM: it reads 0, not the bench's own peak."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        os.waitid(os.P_PID, child.pid, os.WEXITED | os.WNOWAIT)  # exited, left unreaped
        assert "zombie" in Path(f"/proc/{child.pid}/status").read_text()
        assert report.peak_rss_mb(child.pid) == 0.0
        assert report.peak_rss_mb() > 10.0
    finally:
        child.wait()
