"""The nsres version and, in a git checkout, the commit: recorded in every run folder.

Runs made on different machines can then be checked to come from the same code.
"""

from __future__ import annotations

import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path

__all__ = ["describe", "git_commit", "version"]

SOURCE = Path(__file__).resolve().parent.parent


def version() -> str:
    """The installed package's version, or ``0+unknown`` when run from a bare source tree."""
    try:
        return metadata.version("nsres")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def _git(*args: str) -> str:
    """Output of one git command in the source tree (raises on any failure)."""
    done = subprocess.run(
        ["git", "-C", str(SOURCE), *args], capture_output=True, text=True, timeout=5, check=True
    )
    return done.stdout.strip()


@cache
def git_commit() -> str | None:
    """The commit of the code that runs, with ``-dirty`` when it had changes: the checkout's
    own (an editable install or a clone), else the one the build recorded; None if neither."""
    if not (SOURCE / ".git").exists():
        return _built_commit()
    try:
        head = _git("rev-parse", "HEAD")
        changes = _git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{head}-dirty" if changes else head


def _built_commit() -> str | None:
    """The commit ``setup.py`` wrote into the package when it was built, if any."""
    try:
        from common import _build  # type: ignore[attr-defined]
    except ImportError:
        return None
    return str(_build.COMMIT) or None


def describe() -> str:
    """``nsres 0.3.0`` plus ``(commit …)`` when known: what ``nsres --version`` prints."""
    commit = git_commit()
    return f"nsres {version()}" + (f" (commit {commit})" if commit else "")
