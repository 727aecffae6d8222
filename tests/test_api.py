"""The Python API: its public names, a run in this process read back from its folder, and
every Python block of docs/api.md and examples/custom_env.py, run as they are written."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

import pytest

import nsres

ROOT = Path(__file__).resolve().parents[1]


def test_the_public_surface_is_what_all_names() -> None:
    for name in nsres.__all__:
        assert hasattr(nsres, name), name
    assert {"load_config", "run_local", "read_run", "register_env", "register_bc"} <= set(
        nsres.__all__
    )


def test_a_local_run_writes_a_folder_that_reads_back_the_same(tmp_path: Path) -> None:
    config = nsres.load_config("maze-es", {"run.generations": 2, "run.run_id": "api"})
    seen: list[dict[str, float]] = []
    result = nsres.run_local(config, progress=seen.append, out_dir=tmp_path)
    assert seen == result.metrics and len(result.metrics) == 2
    run = nsres.read_run(tmp_path / "api")
    assert run.config.run.run_id == "api" and len(run.rows) == 2
    for name, value in result.metrics[-1].items():  # every column run_local returns
        assert run.rows[-1][name] == value, name
    assert list(run.column("generation")) == [0.0, 1.0]
    with pytest.raises(nsres.ConfigError, match="already holds a run"):
        nsres.run_local(config, out_dir=tmp_path)
    with pytest.raises(nsres.ConfigError, match=r"run\.generations must be >= 1"):
        nsres.load_config("maze-es", {"run.generations": 0})


def test_a_local_run_refuses_a_folder_a_live_run_holds(tmp_path: Path) -> None:
    from common.storage.runlock import run_lock

    config = nsres.load_config("maze-es", {"run.generations": 1, "run.run_id": "live"})
    with (
        run_lock(tmp_path / "live", "live"),
        pytest.raises(nsres.ConfigError, match="is in use by another nsres"),
    ):
        nsres.run_local(config, out_dir=tmp_path)
    assert len(nsres.run_local(config, out_dir=tmp_path).metrics) == 1  # free once it ends


def test_an_unregistered_custom_bc_is_named() -> None:
    config = nsres.load_config("maze-es", {"novelty.bc_custom": "nobody-registered-this"})
    with pytest.raises(ValueError, match="'nobody-registered-this' is not registered"):
        nsres.run_local(config)


def python_blocks(path: Path) -> list[str]:
    """The ```python blocks of a Markdown file."""
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_every_python_block_of_the_api_page_runs(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    blocks = python_blocks(ROOT / "docs" / "api.md")
    assert len(blocks) >= 2
    for block in blocks:
        exec(compile(block, "docs/api.md", "exec"), {"__name__": "__docs__"})
    assert (tmp_path / "runs" / "api-demo" / "metrics.csv").exists()


def test_the_example_runs(capsys) -> None:
    namespace = runpy.run_path(str(ROOT / "examples" / "custom_env.py"))
    rows = namespace["main"](2)
    assert len(rows) == 2 and rows[-1]["archive_size"] >= 2
