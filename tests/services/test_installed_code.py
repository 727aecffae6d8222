"""Which code runs: the services nsres run starts import the installed nsres whatever the
working directory, and a built package records the commit it was built from."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from services.processes import cli_argv

pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parents[2]


def test_a_service_started_inside_another_clone_runs_the_installed_code(tmp_path: Path) -> None:
    fake = tmp_path / "services"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "cli.py").write_text("print('THE CLONE RAN')\n")
    done = subprocess.run(cli_argv("spy", "--help"), cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "THE CLONE RAN" not in done.stdout and "usage: nsres spy" in done.stdout


def test_a_built_package_records_its_commit_wherever_it_runs(tmp_path: Path) -> None:
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()  # fmt: skip
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
         "-q", "-w", str(tmp_path / "wheel")],
        check=True, capture_output=True, cwd=tmp_path, timeout=600,
    )  # fmt: skip
    (wheel,) = (tmp_path / "wheel").glob("nsres-*.whl")
    installed = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(installed)
    assert (installed / "nsres" / "py.typed").is_file()  # PEP 561: the API's types reach mypy
    assert (installed / "common" / "py.typed").is_file()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = f"import sys; sys.path.insert(0, {str(installed)!r}); import common.version as v; "
    code += "print(v.SOURCE); print(v.git_commit())"
    done = subprocess.run([sys.executable, "-P", "-c", code], cwd=elsewhere, capture_output=True,
                          text=True, check=True)  # fmt: skip
    source, commit = done.stdout.split()
    assert Path(source) == installed
    assert commit.removesuffix("-dirty") == head
