"""The docs describe this version of the program: every ``nsres <command> --flag`` they show
is a flag of that command's parser, and every relative link and #anchor resolves. So are
the config fields they name (with the values they give), the NSRES_* variables, the
signatures of docs/api.md, the metrics columns and the key space of docs/architecture.md,
the master's line per generation and the README's lists of choices."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest

from services.args import OVERRIDE_START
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


OWN_DOCS = [p for p in DOCS if not p.relative_to(ROOT).as_posix().startswith("docs/results")]
"""The docs that describe the program; docs/results*.md also quote past states and name
code (``strategy.step_norm`` the function), so the checks below leave them out."""

SECTIONS = "env|policy|novelty|strategy|run"
CONFIG_SPAN = re.compile(rf"`((?:{SECTIONS})\.[a-z][a-z0-9_]*)(?:\s*=\s*([^`]*))?`")
"""An inline span that is a config field alone, or ``field = value``."""
CONFIG_SET = re.compile(rf"--set[ =]['\"]?((?:{SECTIONS})\.[a-z][a-z0-9_]*)=([^\s'\"`,)]*)")
CONFIG_DICT = re.compile(rf"[\"']((?:{SECTIONS})\.[a-z][a-z0-9_]*)[\"']\s*:\s*([^,}}\n]+)")
"""A field among the overrides of a Python dict, ``"run.generations": 3``."""
FILE_SUFFIXES = {"png", "svg", "py", "sh", "csv", "toml", "json", "md", "txt", "gif", "mp4"}


def config_fields_named(text: str) -> list[tuple[str, str | None]]:
    """(dotted field, the value given or None) of every config field a text names in code:
    an inline span, a ``--set``, a Python dict of overrides (``a.b=1,c.d=2`` in a span is
    each of its fields)."""
    found: list[tuple[str, str | None]] = []
    for pattern in (CONFIG_SPAN, CONFIG_SET, CONFIG_DICT):
        for key, value in pattern.findall(text):
            if key.rsplit(".", 1)[1] in FILE_SUFFIXES:  # `novelty.png`, a file
                continue
            if pattern is CONFIG_SPAN and value and re.search(r",\w+\.\w+=", value):
                items = OVERRIDE_START.split(f"{key}={value}")  # as NSRES_OVERRIDES splits
                found += [(k, v) for k, _, v in (item.partition("=") for item in items)]
                continue
            found.append((key, value or None))
    return found


def _value(text: str) -> object:
    """A value as the docs write it: a TOML or Python literal, else the text (as --set)."""
    import tomllib

    try:
        return tomllib.loads(f"v = {text.strip().replace('_', '')}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip().strip("\"'")


def config_field_problems(text: str) -> list[str]:
    """What is wrong with the config fields a text names: a field the config has not, or a
    value it refuses (a placeholder such as ``$kind`` is not checked)."""
    from common.config import Config, ConfigError, flat_config

    fields = flat_config(Config().to_dict())
    problems = []
    for key, value in config_fields_named(text):
        if key not in fields:
            problems.append(f"{key}: no such config field")
            continue
        if value is None or "$" in value or value.strip() in ("id", "name"):
            continue
        try:
            Config().replace(**{key: _value(value)})
        except ConfigError as err:
            problems.append(f"{key} = {value}: {err}")
    return problems


def test_the_docs_name_config_fields_to_check() -> None:
    named = {key for path in OWN_DOCS for key, _ in config_fields_named(path.read_text())}
    assert {"run.generations", "novelty.kind", "strategy.population", "env.id"} <= named


@pytest.mark.parametrize("path", OWN_DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_config_field_the_docs_name_exists_and_takes_the_value_shown(path: Path) -> None:
    assert not config_field_problems(path.read_text()), path.relative_to(ROOT)


def test_the_config_field_check_catches_a_missing_field_and_a_bad_value() -> None:
    assert config_field_problems("`strategy.popsize` and `--set run.generations=0`") == [
        "strategy.popsize: no such config field",
        "run.generations = 0: run.generations must be in [1, 9223372036854775807], got 0",
    ]


def _variables_of(command: str) -> dict[str, set[str]]:
    """{NSRES_<DEST>: its flags} of every option of one command's parser (``env_defaults``)."""
    parser = build_parser(command)
    sub = next(a for a in parser._actions if a.dest == "command")
    return {
        f"NSRES_{action.dest.upper()}": set(action.option_strings)
        for action in sub.choices[command]._actions
        if action.option_strings and action.dest != "help"
    }


VARIABLES = {command: _variables_of(command) for command in COMMANDS}
"""Every command's NSRES_* variables, each with the flags it stands for."""
READ_ELSEWHERE = re.compile(r"\$\{?(NSRES_[A-Z0-9_]+)|[\"'](NSRES_[A-Z0-9_]+)[\"']")
"""A variable a compose file or script interpolates, or code reads by name."""


def variables_read() -> set[str]:
    """Every NSRES_* variable something reads: an option's, or one a compose file, a deploy
    script or the code names."""
    read = {name for names in VARIABLES.values() for name in names}
    sources = [ROOT / "compose.yaml", *(ROOT / "deploy").rglob("*.yaml"),
               *(ROOT / "deploy").rglob("*.sh"), *(ROOT / "common").rglob("*.py"),
               *(ROOT / "services").rglob("*.py")]  # fmt: skip
    for path in sources:
        read |= {a or b for a, b in READ_ELSEWHERE.findall(path.read_text())}
    return read


def test_every_environment_variable_the_docs_name_is_read() -> None:
    read = variables_read()
    assert {"NSRES_DATA_DIR", "NSRES_WORKER_FOLLOW", "NSRES_CERT_DAYS"} <= read
    named = {
        (str(path.relative_to(ROOT)), name)
        for path in OWN_DOCS
        for name in re.findall(r"\bNSRES_[A-Z0-9_]*[A-Z0-9]\b", path.read_text())
    }
    assert len(named) > 30
    assert not [f"{where}: {name}" for where, name in sorted(named) if name not in read]


VARIABLE_ROW = re.compile(r"^\| *((?:`--[a-z-]+`[, ]*)+)[^|]*\| *((?:`NSRES_[A-Z_]+`[, ]*)+)", re.M)
"""A row of a table that gives flags and, in the next column, their variables."""


def test_each_flag_in_a_table_of_variables_has_the_variable_shown() -> None:
    rows = [(f, v) for path in OWN_DOCS for f, v in VARIABLE_ROW.findall(path.read_text())]
    assert len(rows) > 15
    for flags_text, names_text in rows:
        flags, names = re.findall(r"--[a-z-]+", flags_text), re.findall(r"NSRES_\w+", names_text)
        assert len(flags) == len(names), (flags, names)
        for flag, name in zip(flags, names, strict=True):
            assert any(flag in v.get(name, set()) for v in VARIABLES.values()), (
                f"no command takes {flag} from {name}"
            )


API = ROOT / "docs" / "api.md"
API_ROW = re.compile(r"^\| `(\w+)\(([^`]*)\)` \|", re.M)
"""A row of docs/api.md's table that gives a call's signature."""


def _shown(signature: inspect.Signature) -> str:
    """A signature as docs/api.md writes it: names and defaults, no annotations."""
    out: list[str] = []
    for p in signature.parameters.values():
        if p.kind is p.KEYWORD_ONLY and not any(s.startswith("*") for s in out):
            out.append("*")
        star = "*" if p.kind is p.VAR_POSITIONAL else "**" if p.kind is p.VAR_KEYWORD else ""
        default = "" if p.default is p.empty else "=" + repr(p.default).replace("'", '"')
        out.append(f"{star}{p.name}{default}")
    return ", ".join(out)


def test_every_signature_in_the_api_table_is_the_code_s() -> None:
    import nsres

    rows = API_ROW.findall(API.read_text())
    assert {name for name, _ in rows} >= {"load_config", "run_local", "Player", "register_env"}
    for name, shown in rows:
        actual = _shown(inspect.signature(getattr(nsres, name)))
        assert re.sub(r"\s+", " ", shown) == actual, (
            f"docs/api.md: {name}({shown}), code: ({actual})"
        )


ARCHITECTURE = ROOT / "docs" / "architecture.md"


def columns_listed() -> list[str]:
    """The metrics.csv columns that architecture.md's run folder lists, ``a_x/y`` as
    ``a_x`` and ``a_y``."""
    text = ARCHITECTURE.read_text()
    block = text.split("- `metrics.csv`: one row per generation", 1)[1].split("\n- `", 1)[0]
    names: list[str] = []
    for span in re.findall(r"`([a-z_/]+)`", block):
        first, *more = span.split("/")
        names.append(first)
        names += [first.rsplit("_", 1)[0] + "_" + m for m in more]
    return names


def test_the_run_folder_lists_every_metrics_column_and_no_other() -> None:
    from common.storage.runfiles import METRIC_FIELDS

    listed = columns_listed()
    assert sorted(set(listed)) == sorted(METRIC_FIELDS), set(listed) ^ set(METRIC_FIELDS)


def keys_listed() -> set[str]:
    """The keys of architecture.md's key space, each ``<part>`` as ``*``."""
    block = ARCHITECTURE.read_text().split("## Key space", 1)[1].split("```text\n", 1)[1]
    lines = block.split("```", 1)[0].splitlines()
    return {re.sub(r"<\w+>", "*", line.split()[0]) for line in lines if line.startswith("nsres/")}


def keys_built() -> set[str]:
    """Every key common.wire builds for one run R (ids and roles as ``*``)."""
    from common.wire import keys

    one = [keys.spec_key, keys.job_key, keys.current_job_key, keys.novelty_key,
           keys.archive_add_key, keys.archive_info_key, keys.archive_records_key,
           keys.archive_head_key, keys.status_key]  # fmt: skip
    by_id = [keys.claim_key, keys.result_key, keys.replica_novelty_key]
    built = {f("R") for f in one} | {f("R", "ID") for f in by_id}
    built |= {keys.alive_key("R", role, "ID").replace(f"/{role}/", "/*/") for role in keys.ROLES}
    return {key.replace("/ID", "/*") for key in built}


def test_the_key_space_is_the_keys_the_wire_builds() -> None:
    assert keys_listed() == keys_built()


NUMBER = r"[-+]?(?:\d[\d,]*(?:\.\d+)?(?:e[-+]?\d+)?|nan|inf)"


def summary_pattern() -> re.Pattern[str]:
    """The master's line per generation (``reporter.summary``), every number a wildcard."""
    from common.storage.runfiles import METRIC_FIELDS
    from services.master.reporter import summary

    line = summary(dict.fromkeys(METRIC_FIELDS, 7))
    parts = re.split(r"(\d+(?:\.\d+)?)", line)
    pattern = "".join(re.escape(p) if i % 2 == 0 else NUMBER for i, p in enumerate(parts))
    return re.compile(re.sub(r"(\\ )+", " +", pattern))


def test_every_generation_line_the_docs_show_is_the_master_s() -> None:
    pattern = summary_pattern()
    shown = [(path, m) for path in OWN_DOCS
             for m in re.findall(r"gen +\d+ parent \d+ \|[^\n`]*", path.read_text())]  # fmt: skip
    assert len(shown) >= 3
    wrong = [f"{p.relative_to(ROOT)}: {line}" for p, line in shown
             if "…" not in line and not pattern.fullmatch(line)]  # fmt: skip
    assert not wrong, wrong


CHOICES = re.compile(rf"^- `((?:{SECTIONS})\.[a-z_]+)`: ((?:`[a-z-]+`(?:\s*\|\s*)?)+)", re.M)
"""A README bullet that lists a config field's choices: ``- `novelty.kind`: `knn` | `lid```."""


def _choices(dotted: str) -> list[str]:
    """The values an enum config field takes."""
    import typing

    from common.config import Config

    section, name = dotted.split(".")
    section_type = typing.get_type_hints(Config)[section]
    return [member.value for member in typing.get_type_hints(section_type)[name]]


def test_every_list_of_choices_in_the_readme_is_complete() -> None:
    lists = CHOICES.findall(README.read_text())
    assert {field for field, _ in lists} >= {"strategy.algorithm", "novelty.kind", "novelty.bc"}
    for field, text in lists:
        assert re.findall(r"`([a-z-]+)`", text) == _choices(field), field
