"""The docs describe this version of the program: every ``nsres <command> --flag`` they show
is a flag of that command's parser, and every relative link and #anchor resolves."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from services.cli import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted(
    [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *(ROOT / "docs").rglob("*.md"),
     *(ROOT / "deploy").rglob("*.md")]
)  # fmt: skip
SHOWN = sorted(
    [*DOCS, *(ROOT / "deploy").rglob("*.sh"), *(ROOT / "deploy").rglob("*.json5"),
     *(ROOT / "deploy").rglob("*.service"), ROOT / "compose.yaml",
     *(ROOT / "configs").glob("*.toml")]
)  # fmt: skip
"""Files whose command lines are checked (docs, deploy scripts and configs, presets)."""

COMMAND_LINE = re.compile(
    r"\bnsres\s+(" + "|".join(map(re.escape, COMMANDS)) + r")\b((?:(?!, )[^\n`|;&)])*)"
)
COMMAND_WORD = re.compile(r"(?:^[ \t]*(?:[#$>]|//)?[ \t]*|`)nsres[ \t]+([a-z][a-z-]*)\b(.*)", re.M)
"""``nsres WORD`` where a command line starts: a line's start (after a prompt or a comment
mark) or an inline code span."""


def shown_commands(path: Path) -> list[str]:
    """The WORD of every ``nsres WORD`` command line of a file: in a Markdown file the ones
    in code (fenced blocks, inline spans); elsewhere the ones followed by a flag."""
    text = path.read_text()
    if path.suffix == ".md":
        code = re.findall(r"```.*?```", text, flags=re.S) + re.findall(r"`[^`\n]+`", text)
        return [w for block in code for w, _ in COMMAND_WORD.findall(block.replace("`", "\n"))]
    return [w for w, rest in COMMAND_WORD.findall(text) if rest.strip().startswith("-")]


FLAG = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")


def _flags_of(command: str) -> set[str]:
    """Every option string of one command's parser."""
    parser = build_parser(command)
    sub = next(a for a in parser._actions if a.dest == "command")
    return {s for action in sub.choices[command]._actions for s in action.option_strings}


FLAGS = {command: _flags_of(command) for command in COMMANDS}


def command_lines() -> list[tuple[str, str, str]]:
    """(file, command, rest of the line) of every nsres command line the files show, joined
    across shell line continuations."""
    found = []
    for path in SHOWN:
        text = path.read_text().replace("\\\n", " ")
        for match in COMMAND_LINE.finditer(text):
            found.append((str(path.relative_to(ROOT)), match[1], match[2]))
    return found


LINES = command_lines()


def test_every_command_shown_exists() -> None:
    unknown = [
        f"{path.relative_to(ROOT)}: nsres {word}"
        for path in SHOWN
        for word in shown_commands(path)
        if word not in COMMANDS
    ]
    assert not unknown, unknown


def test_the_docs_show_command_lines_to_check() -> None:
    assert len(LINES) > 50 and {c for _, c, _ in LINES} >= {"run", "sweep", "report", "worker"}


@pytest.mark.parametrize(("where", "command", "rest"), LINES, ids=lambda v: str(v)[:40])
def test_every_flag_shown_exists(where: str, command: str, rest: str) -> None:
    unknown = [f for f in FLAG.findall(rest) if f not in FLAGS[command] | {"--help"}]
    assert not unknown, f"{where}: nsres {command} has no {', '.join(unknown)}"


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\s-]", "", text)
    return re.sub(r"\s", "-", text)


def _anchors(path: Path) -> set[str]:
    """The anchors of every heading of a Markdown file."""
    headings = re.findall(r"^#{1,6}\s+(.+?)\s*$", path.read_text(), flags=re.M)
    return {_anchor(h) for h in headings}


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def links() -> list[tuple[str, str]]:
    """(file, target) of every relative link in the Markdown files."""
    out = []
    for path in DOCS:
        text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # not in code blocks
        for target in LINK.findall(text):
            if not re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                out.append((str(path.relative_to(ROOT)), target))
    return out


@pytest.mark.parametrize(("where", "target"), links(), ids=lambda v: str(v)[:50])
def test_every_relative_link_and_anchor_resolves(where: str, target: str) -> None:
    base = (ROOT / where).parent
    file, _, anchor = target.partition("#")
    path = (base / file).resolve() if file else ROOT / where
    assert path.exists(), f"{where}: {target} points at a missing file"
    if anchor and path.suffix == ".md":
        assert anchor in _anchors(path), f"{where}: {target}: no heading makes #{anchor}"


def test_the_samples_in_the_docs_are_what_docs_samples_py_wrote() -> None:
    # A sample is drawn from a real run by docs/samples.py, never edited by hand.
    import runpy

    samples = runpy.run_path(str(ROOT / "docs" / "samples.py"))
    pages = {README: {"run", "status", "spy"}, ROOT / "docs" / "experiments.md": {"report"}}
    for page, names in pages.items():
        found = {m["name"]: m["body"] for m in samples["MARK"].finditer(page.read_text())}
        assert set(found) == names, page
        for name, body in found.items():
            assert body == (ROOT / "docs" / "samples" / f"{name}.txt").read_text(), name
