"""The test tiers: which marks a fixture gives the tests that use it, and the guard.

``process`` marks a test that starts processes (services, routers, ``ip netns``, Docker,
any subprocess); ``root`` one that needs root.  A fixture that starts processes says so
with :func:`marks_tests`, and every test using it, directly or through another fixture, is
marked; a module whose tests start processes themselves says ``pytestmark =
pytest.mark.process``.  Nothing is marked by the folder it is in.

:class:`ProcessGuard` keeps the tiers honest: outside the ``process`` tier, starting a
process raises :class:`StartsAProcess`, so a mis-marked test that would slow the fast tier
down is caught the first time it runs.
"""

from __future__ import annotations

import multiprocessing.process
import os
import subprocess
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import pytest

F = TypeVar("F", bound=Callable[..., Any])

MARKS_ATTRIBUTE = "_nsres_test_marks"
"""Where :func:`marks_tests` leaves its marks on a fixture's function."""


def marks_tests(*marks: str) -> Callable[[F], F]:
    """A fixture decorator (under ``@pytest.fixture``): every test using the fixture gets
    ``marks`` (e.g. ``"process"``)."""

    def mark(fixture: F) -> F:
        setattr(fixture, MARKS_ATTRIBUTE, (*getattr(fixture, MARKS_ATTRIBUTE, ()), *marks))
        return fixture

    return mark


starts_processes = marks_tests("process")
"""The fixture starts processes: its tests are in the ``process`` tier."""

needs_root = marks_tests("process", "root")
"""The fixture makes network namespaces (processes, as root)."""


def fixture_marks(item: pytest.Item) -> set[str]:
    """The marks that the fixtures an item uses (transitively) give it."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return set()
    marks: set[str] = set()
    for name in getattr(item, "fixturenames", ()):
        definitions = info.name2fixturedefs.get(name, ())
        if definitions:  # the last definition is the one this item sees
            marks.update(getattr(definitions[-1].func, MARKS_ATTRIBUTE, ()))
    return marks


class StartsAProcess(RuntimeError):
    """A test outside the process tier started a process."""


class ProcessGuard:
    """Wraps every way of starting a process (``subprocess.Popen``, ``multiprocessing``,
    ``os.fork``, ``os.posix_spawn``, ``os.system``...) so that it raises
    :class:`StartsAProcess` while a test outside the process tier runs.

    It is installed once for the session and told which test runs (:meth:`running`), so it
    also catches a process started by a module- or session-scoped fixture of that test.
    """

    def __init__(self) -> None:
        self.test: str | None = None
        """The test now running that may not start processes, or None."""
        self._patch = pytest.MonkeyPatch()

    def install(self) -> None:
        """Wrap the functions that start processes."""
        self._wrap(subprocess.Popen, "__init__")
        self._wrap(multiprocessing.process.BaseProcess, "start")
        for name in _os_spawners():
            self._wrap(os, name)

    def uninstall(self) -> None:
        """Put the real functions back."""
        self._patch.undo()

    def running(self, test: str | None) -> None:
        """From now on ``test`` runs and may not start processes (None: anything may)."""
        self.test = test

    def _wrap(self, owner: object, name: str) -> None:
        real = getattr(owner, name)

        def guarded(*args: object, **kwargs: object) -> Any:
            if self.test is not None:
                raise StartsAProcess(
                    f"{self.test} starts a process: mark it process (pytestmark = "
                    "pytest.mark.process, or @starts_processes on the fixture that starts it)"
                )
            return real(*args, **kwargs)

        self._patch.setattr(owner, name, guarded)


def _os_spawners() -> Iterable[str]:
    """The functions of ``os`` that start a process without going through Popen."""
    names = ["fork", "forkpty", "posix_spawn", "posix_spawnp", "system", "popen"]
    names += [f"spawn{suffix}" for suffix in ("l", "le", "lp", "lpe", "v", "ve", "vp", "vpe")]
    return [name for name in names if hasattr(os, name)]
