"""The import contracts of pyproject.toml hold: common's layers import downwards only, the
algorithm loads no torch, emulator, transport or wire, only common.bus imports zenoh, and the
services do not import one another. CI also runs ``lint-imports`` itself."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_hold(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.chdir(ROOT)
    code = lint_imports(config_filename=os.fspath(ROOT / "pyproject.toml"), no_cache=True)
    assert code == 0, capsys.readouterr().out


def test_a_broken_contract_is_caught(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # The same tool on a contract the code breaks (the worker uses torch): it must say so.
    config = tmp_path / "contracts.toml"
    config.write_text(
        '[tool.importlinter]\nroot_packages = ["common"]\ninclude_external_packages = true\n'
        '[[tool.importlinter.contracts]]\nname = "no torch"\ntype = "forbidden"\n'
        'source_modules = ["common.episodes"]\nforbidden_modules = ["torch"]\n'
    )
    monkeypatch.chdir(ROOT)
    assert lint_imports(config_filename=os.fspath(config), no_cache=True) == 1


SHELL_LINES = 400
"""Most lines in a service's main.py: a shell that decodes, calls ``common`` and encodes."""


@pytest.mark.parametrize("service", ["master", "worker", "archive", "router"])
def test_each_service_main_is_a_thin_shell(service: str) -> None:
    source = ROOT / "services" / service / "main.py"
    lines = len(source.read_text().splitlines())
    assert lines < SHELL_LINES, f"{source.relative_to(ROOT)} has {lines} lines: move a protocol out"
