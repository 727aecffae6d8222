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


def test_a_resumed_run_keeps_the_code_it_started_with_and_records_other_code(tmp_path) -> None:
    import tomllib

    from common.config import load_config
    from common.storage.runfiles import RunFiles

    files, config = RunFiles(tmp_path / "r1"), load_config("quickstart")
    files.create(config)
    assert files.create(config, resume=True) is None  # the same code: nothing to say
    text = files.config_path.read_text().replace(
        f'git_commit = "{version.git_commit() or "unknown"}"', 'git_commit = "0ld"'
    )
    files.config_path.write_text(text.replace(version.version(), "0.1.0"))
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
