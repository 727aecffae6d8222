"""The tiers hold: a fixture that starts processes marks its tests ``process``, and a test
outside that tier which starts a process fails, whatever way it starts it."""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys

import pytest

from tests.support.tiers import StartsAProcess, needs_root, starts_processes


@pytest.fixture
@starts_processes
def pretends_to_start_processes() -> None:
    """A fixture that says it starts processes (and starts none)."""


@pytest.fixture
def uses_it(pretends_to_start_processes: None) -> None:
    """A fixture built on one that starts processes."""


@pytest.fixture
@needs_root
def pretends_to_need_root() -> None:
    """A fixture that says it makes network namespaces (and makes none)."""


def test_a_fixture_that_starts_processes_marks_its_tests(
    request: pytest.FixtureRequest, uses_it: None
) -> None:
    assert request.node.get_closest_marker("process") is not None
    assert request.node.get_closest_marker("root") is None


def test_a_fixture_that_needs_root_marks_its_tests_process_and_root(
    request: pytest.FixtureRequest, pretends_to_need_root: None
) -> None:
    assert request.node.get_closest_marker("process") is not None
    assert request.node.get_closest_marker("root") is not None


def test_a_test_is_not_marked_by_its_folder(request: pytest.FixtureRequest) -> None:
    assert request.node.get_closest_marker("process") is None
    assert request.node.get_closest_marker("xdist_group") is None


def test_the_process_tests_of_a_module_are_one_xdist_group(
    request: pytest.FixtureRequest, uses_it: None
) -> None:
    group = request.node.get_closest_marker("xdist_group")
    assert group is not None and group.args == ("process:tests/test_tiers.py",)


@pytest.mark.parametrize(
    "start",
    [
        lambda: subprocess.run([sys.executable, "-c", "pass"], check=True),
        lambda: subprocess.Popen(["true"]),
        lambda: os.system("true"),
        lambda: os.posix_spawn("/bin/true", ["true"], os.environ),
        lambda: multiprocessing.get_context("spawn").Process(target=print).start(),
        lambda: multiprocessing.get_context("fork").Process(target=print).start(),
        os.fork,
    ],
    ids=["run", "popen", "system", "posix_spawn", "mp-spawn", "mp-fork", "fork"],
)
def test_outside_the_process_tier_starting_a_process_fails_naming_the_mark(start) -> None:
    with pytest.raises(StartsAProcess, match="starts a process: mark it process"):
        start()


@pytest.mark.process
def test_inside_the_process_tier_a_process_starts() -> None:
    done = subprocess.run([sys.executable, "-c", "print('ran')"], capture_output=True, text=True)
    assert (done.returncode, done.stdout) == (0, "ran\n")
