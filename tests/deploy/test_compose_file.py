"""compose.yaml, the Dockerfile and the compose test's preset, checked as text (no Docker).

The real validation is the CI compose stage (deploy/compose-test.sh: `docker-compose config`
and a 16-worker run); these checks only catch edits that break its assumptions early.
PyYAML is not a dependency, so services are found by indentation.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from common.config import load_config

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = (ROOT / "compose.yaml").read_text()
SERVICES = ("router", "archive", "master", "worker")


def service_block(name: str) -> str:
    """The text of one service under `services:` (two-space indented keys)."""
    body = COMPOSE.split("\nservices:\n", 1)[1].split("\nvolumes:\n", 1)[0]
    match = re.search(rf"^  {name}:\n((?:(?:    .*)?\n)*)", body + "\n", re.M)
    assert match, f"compose.yaml has no service {name!r}"
    return match.group(1)


def test_a_format_docker_compose_1_29_reads() -> None:
    assert re.search(r'^version: "2\.[1-4]"$', COMPOSE, re.M)


@pytest.mark.parametrize("name", SERVICES)
def test_every_service_has_a_healthcheck_and_the_project_image(name: str) -> None:
    block = service_block(name)
    if name != "router":
        assert "<<: *nsres" in block
    else:
        assert "image: ${NSRES_IMAGE:-nsres:latest}" in block
    assert "healthcheck:" in block and "services.inspection.health" in block
    assert f'"--role", "{name}"' in block


def test_clients_connect_to_the_router_in_client_mode_never_peer() -> None:
    anchor = COMPOSE.split("x-client-env: &client-env\n", 1)[1].split("\n\n", 1)[0]
    assert "NSRES_MODE: client" in anchor
    assert "NSRES_CONNECT: tcp/router:7447" in anchor
    for name in ("archive", "master", "worker"):
        assert "<<: *client-env" in service_block(name)
    assert not re.search(r"^\s*NSRES_MODE:\s*peer", COMPOSE, re.M)
    assert '"router", "--listen", "tcp/0.0.0.0:7447"' in service_block("router")


def test_volumes_and_restart_policies() -> None:
    assert "archive-data:/data" in service_block("archive")
    assert '"--data-dir", "/data"' in service_block("archive")
    assert "runs:/app/runs" in service_block("master")
    assert "restart: on-failure" in service_block("worker")
    assert "NSRES_PRESET: ${NSRES_PRESET:-quickstart}" in service_block("master")


def test_dockerfile_runs_nsres_as_a_non_root_user() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert dockerfile.count("FROM ${PYTHON_IMAGE}") >= 2  # multi-stage on python:3.11-slim
    assert re.search(r"^USER nsres$", dockerfile, re.M)
    assert 'ENTRYPOINT ["nsres"]' in dockerfile
    assert "WORKDIR /app" in dockerfile  # the master's runs/ volume is /app/runs


def test_the_compose_test_preset_gives_16_workers_work() -> None:
    config = load_config("compose-tiny")
    assert config.run.generations == 2
    assert config.strategy.population >= 2 * 16
    assert config.env.timestep_limit <= 200


def test_workers_follow_only_when_asked_and_are_not_pinned_to_the_masters_run_id() -> None:
    block = service_block("worker")
    assert "NSRES_FOLLOW: ${NSRES_WORKER_FOLLOW:-false}" in block
    assert "NSRES_RUN: ${NSRES_WORKER_RUN:-}" in block  # a new NSRES_RUN_ID per run: still followed


def test_every_variable_of_the_example_env_file_is_read_by_compose_yaml() -> None:
    env_file = (ROOT / "deploy" / "compose.env").read_text()
    names = re.findall(r"^([A-Z_]+)=", env_file, re.M)
    assert "NSRES_WORKER_FOLLOW" in names and "NSRES_SWEEP_PARALLEL" in names
    assert [n for n in names if "${" + n + ":" not in COMPOSE + SWEEP] == []


SWEEP = (ROOT / "deploy" / "compose.sweep.yaml").read_text()


def test_the_sweep_override_runs_a_parallel_sweep_as_a_client_on_the_pool() -> None:
    assert re.search(r'^version: "2\.[1-4]"$', SWEEP, re.M)
    block = SWEEP.split("\n  sweep:\n", 1)[1]
    assert 'command: ["sweep"]' in block
    assert "NSRES_MODE: client" in block and "NSRES_CONNECT: tcp/router:7447" in block
    assert "NSRES_PARALLEL: ${NSRES_SWEEP_PARALLEL:-2}" in block
    assert "runs:/app/runs" in block and "NSRES_OUT_DIR: /app/runs" in block
    assert "condition: service_healthy" in block and "init: true" in block
    assert "NSRES_MAX_RUNS: ${NSRES_WORKER_MAX_RUNS:-4}" in service_block("worker")
    assert "--scale worker=16" in SWEEP and "router worker sweep" in SWEEP


def test_the_image_builds_from_every_top_level_package_the_wheel_has() -> None:
    """The wheel stage copies, and .dockerignore lets through, each package folder of
    pyproject.toml and setup.py (a missing nsres/ broke the image's build once)."""
    dockerfile = (ROOT / "Dockerfile").read_text()
    allowed = (ROOT / ".dockerignore").read_text().split()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    setuptools = project["tool"]["setuptools"]
    folders = setuptools.get("package-dir", {})  # a package whose folder has another name
    for package in sorted({p.split(".")[0] for p in setuptools["packages"]}):
        top = folders.get(package, package)
        assert f"COPY {top}/ /src/{top}/" in dockerfile, top
        assert f"!{top}/" in allowed, top
    assert "setup.py" in dockerfile and "!setup.py" in allowed
