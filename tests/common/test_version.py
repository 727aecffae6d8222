"""The version and commit that ``nsres --version`` prints and every run folder records."""

from __future__ import annotations

import re
import tomllib

import pytest

from common import version
from services import cli


def test_version_is_the_installed_package_version() -> None:
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", version.version())


@pytest.mark.process  # asks git
def test_git_commit_in_a_checkout_names_head() -> None:
    commit = version.git_commit()
    if not (version.SOURCE / ".git").exists():
        assert commit is None
        return
    assert commit is not None and re.fullmatch(r"[0-9a-f]{40}(-dirty)?", commit)
    assert commit.split("-")[0] == version._git("rev-parse", "HEAD")


def test_nsres_version_prints_version_and_commit(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--version"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out == version.describe()
    assert out.startswith(f"nsres {version.version()}")


def test_every_run_folder_records_the_version_and_commit(tmp_path) -> None:
    import tomllib

    from common.config import load_config
    from common.storage.runfiles import RunFiles

    files, config = RunFiles(tmp_path / "r1"), load_config("quickstart")
    files.create(config)
    written = tomllib.loads(files.config_path.read_text())
    assert written["provenance"] == {
        "nsres_version": version.version(),
        "git_commit": version.git_commit() or "unknown",
    }
    assert files.load_config() == config  # the table is not part of the config
    assert load_config(str(files.config_path)).to_dict() == config.to_dict()


def _config_written_by(tmp_path, nsres_version: str, commit: str):
    """A run folder's config.toml whose [provenance] names the given code."""
    from common.config import load_config
    from common.storage.runfiles import RunFiles

    files = RunFiles(tmp_path / "r1")
    files.create(load_config("quickstart"))
    text = files.config_path.read_text().replace(
        f'git_commit = "{version.git_commit() or "unknown"}"', f'git_commit = "{commit}"'
    )
    files.config_path.write_text(
        text.replace(f'nsres_version = "{version.version()}"', f'nsres_version = "{nsres_version}"')
    )
    return files.config_path


def test_a_resumed_run_keeps_the_code_it_started_with_and_records_other_code(tmp_path) -> None:
    import tomllib

    from common.config import load_config
    from common.storage.runfiles import RunFiles

    files, config = RunFiles(tmp_path / "r1"), load_config("quickstart")
    files.create(config)
    assert files.create(config, resume=True) is None  # the same code: nothing to say
    assert _config_written_by(tmp_path, "0.1.0", "0ld") == files.config_path
    said = files.create(config, resume=True)
    here = f"nsres {version.version()} (commit {version.git_commit() or 'unknown'})"
    assert said == f"the run started with nsres 0.1.0 (commit 0ld) and resumes with {here}"
    files.create(config, resume=True)  # again with that code: recorded once
    written = tomllib.loads(files.config_path.read_text())["provenance"]
    assert written == {"nsres_version": "0.1.0", "git_commit": "0ld", "resumed_with": [here]}
    assert files.load_config() == config
    files.create(config)  # a fresh run records only its own code
    assert "resumed_with" not in tomllib.loads(files.config_path.read_text())["provenance"]


def test_the_version_is_the_same_in_pyproject_citation_and_changelog() -> None:
    root = version.SOURCE
    declared = tomllib.loads((root / "pyproject.toml").read_text())["project"]["version"]
    cited = re.search(r"^version: (\S+)$", (root / "CITATION.cff").read_text(), re.M)
    newest = re.search(r"^## (\S+)", (root / "CHANGELOG.md").read_text(), re.M)
    assert cited is not None and newest is not None
    assert declared == cited[1] == newest[1]


def _fresh_run_of(path, caplog) -> list[tuple[int, str]]:
    """What ``nsres run --config path`` logs as it resolves the config."""
    import logging

    from services.args import resolve_config
    from services.cli import build_parser

    args = build_parser("run").parse_args(["run", "--config", str(path)])
    with caplog.at_level(logging.INFO, logger="nsres.config"):
        resolve_config(args)
    return [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "nsres.config"]


def test_a_fresh_run_of_a_config_of_another_version_says_its_metrics_may_differ(
    tmp_path, caplog
) -> None:
    import logging

    path = _config_written_by(tmp_path, "0.2.0", "3d30a80")
    here = f"nsres {version.version()} (commit {version.git_commit() or 'unknown'})"
    [(level, message)] = _fresh_run_of(path, caplog)
    assert level == logging.WARNING
    assert message.startswith(f"{path} was written by nsres 0.2.0 (commit 3d30a80); this is {here}")
    assert "gives that run's metrics only if the two give the same results" in message
    assert "run its commit to repeat it exactly" in message


def test_a_config_of_another_commit_of_this_version_is_said_too(tmp_path, caplog) -> None:
    import logging

    path = _config_written_by(tmp_path, version.version(), "0ld")
    [(level, message)] = _fresh_run_of(path, caplog)
    assert level == logging.WARNING
    assert f"was written by nsres {version.version()} (commit 0ld)" in message


def test_a_config_of_this_code_or_without_provenance_says_nothing(tmp_path, caplog) -> None:
    import logging

    path = _config_written_by(tmp_path, version.version(), version.git_commit() or "unknown")
    assert _fresh_run_of(path, caplog) == []
    bare = tmp_path / "hand.toml"
    bare.write_text(path.read_text().split("[provenance]")[0])
    assert _fresh_run_of(bare, caplog) == []
    from common.storage.runfiles import say_other_code

    older = _config_written_by(tmp_path / "older", "0.2.0", "3d30a80")
    with caplog.at_level(logging.INFO, logger="nsres.config"):
        say_other_code("quickstart")  # a preset name
        say_other_code(older.with_suffix(".txt"))  # no TOML file there
        assert not [r for r in caplog.records if r.name == "nsres.config"]
        say_other_code(older)  # the control: the same call does say it for the file
    assert [r.name for r in caplog.records].count("nsres.config") == 1


def test_the_api_says_so_for_a_committed_result_of_the_older_version(caplog) -> None:
    import logging

    import nsres

    path = version.SOURCE / "docs/results/thesis-test/runs/thesis-frostbite-lid-k10-s4/config.toml"
    with caplog.at_level(logging.INFO, logger="nsres.config"):
        config = nsres.load_config(path)
    assert config.run.run_id == "thesis-frostbite-lid-k10-s4"
    [record] = [r for r in caplog.records if r.name == "nsres.config"]
    assert record.levelno == logging.WARNING
    assert "was written by nsres 0.2.0 (commit 3d30a80" in record.getMessage()


def test_a_preset_file_of_other_code_is_said_for_run_and_sweep(tmp_path, caplog) -> None:
    import logging

    from services.args import resolve_config
    from services.cli import build_parser
    from services.experiments.sweep import base_config

    path = _config_written_by(tmp_path, "0.2.0", "3d30a80")
    run = build_parser("run").parse_args(["run", "--preset", str(path)])
    sweep = build_parser("sweep").parse_args(["sweep", "--preset", str(path), "--seeds", "0"])
    for resolve in (lambda: resolve_config(run), lambda: base_config(sweep)):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="nsres.config"):
            resolve()
        [record] = [r for r in caplog.records if r.name == "nsres.config"]
        assert "was written by nsres 0.2.0 (commit 3d30a80)" in record.getMessage()
