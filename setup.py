"""Only the build step that records the git commit in the package; the metadata is in
pyproject.toml. ``pip install .`` from a clone then records the commit it was built from, so
a run started anywhere, on any machine, says which code made it (common/version.py)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


def _commit() -> str:
    """The clone's commit, with -dirty when it has changes; "" outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, timeout=10).stdout.strip()  # fmt: skip
        changes = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, check=True,
                                 timeout=10).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    return f"{head}-dirty" if changes else head


class BuildWithCommit(build_py):
    """build_py that writes common/_build.py with the commit being built."""

    def run(self) -> None:
        super().run()
        target = Path(self.build_lib) / "common" / "_build.py"
        target.write_text(f'"""Written by the build (setup.py)."""\n\nCOMMIT = {_commit()!r}\n')


setup(cmdclass={"build_py": BuildWithCommit})
