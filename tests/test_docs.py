"""The documentation holds: every relative link and #anchor in README.md, docs/*.md and plots/README.md
resolves (GitHub's heading-anchor rules), every `sfl ...` line in their fenced code blocks names commands
and options the CLI has (read from the typer app itself), the README's command table lists every command,
and no shipped text or help text cites the internal "SPEC" (the paper and docs/ are what users have)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest
import typer

from sfl_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "plots" / "README.md"]
SHELL = {"", "bash", "sh", "shell", "console", "zsh"}
OPERATORS = {"&&", "||", "|", ";", "&", "(", ")", ";;", "|&"}
ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")


# --- reading Markdown ---------------------------------------------------------------------------------

def fenced_blocks(text: str) -> list[tuple[str, list[str]]]:
    """(info string's first word, lines) of every fenced code block."""
    blocks, fence, language, lines = [], None, "", []
    for line in text.splitlines():
        stripped = line.lstrip()
        if fence is None:
            match = re.match(r"^(`{3,}|~{3,})\s*([^\s`]*)", stripped)
            if match:
                fence, language, lines = match[1], match[2].lower(), []
        elif stripped.startswith(fence) and not stripped.strip(fence[0]).strip():
            blocks.append((language, lines))
            fence = None
        else:
            lines.append(line)
    return blocks


def prose(text: str) -> str:
    """The text outside fenced code blocks and inline code spans (where links and headings are)."""
    kept, fence = [], None
    for line in text.splitlines():
        stripped = line.lstrip()
        if fence is None:
            match = re.match(r"^(`{3,}|~{3,})", stripped)
            if match:
                fence = match[1]
                kept.append("")
                continue
            kept.append(line)
        else:
            if stripped.startswith(fence) and not stripped.strip(fence[0]).strip():
                fence = None
            kept.append("")
    return "\n".join(kept)


def without_code_spans(line: str) -> str:
    return re.sub(r"(`+)(.+?)\1", " ", line)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: its rendered text lowercased, punctuation but hyphens and underscores
    dropped, each space a hyphen."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links and images: their text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def anchors(text: str) -> set[str]:
    found, seen = set(), {}
    for line in prose(text).splitlines():
        match = re.match(r"^ {0,3}#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            base = slug(match[1])
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
        found.update(re.findall(r"<a\s+(?:name|id)=\"([^\"]+)\"", line))
    return found


def links(text: str) -> list[str]:
    targets = []
    for line in prose(text).splitlines():
        line = without_code_spans(line)
        targets += re.findall(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)", line)
        targets += re.findall(r"^\s*\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", line)
        targets += re.findall(r"(?:href|src)=\"([^\"]+)\"", line)
    return targets


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """Every relative link of the Markdown file `path` that names no file under `root`, or no anchor there."""
    problems = []
    for target in links(path.read_text()):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path
        if file_part and (root.resolve() not in resolved.parents and resolved != root.resolve()):
            problems.append(f"{path.name}: {target} leaves the repository")
            continue
        if not resolved.exists():
            problems.append(f"{path.name}: {target}: no such file")
            continue
        if anchor:
            if resolved.suffix != ".md":
                problems.append(f"{path.name}: {target}: an anchor into a file that is not Markdown")
            elif anchor not in anchors(resolved.read_text()):
                problems.append(f"{path.name}: {target}: no heading with that anchor in {resolved.name}")
    return problems


# --- `sfl ...` lines against the CLI --------------------------------------------------------------------

def shell_lines(text: str):
    """Every logical line (backslash continuations joined) of the shell-like fenced code blocks."""
    for language, lines in fenced_blocks(text):
        if language not in SHELL:
            continue
        joined = ""
        for line in lines:
            if line.rstrip().endswith("\\"):
                joined += line.rstrip()[:-1] + " "
                continue
            yield joined + line
            joined = ""
        if joined:
            yield joined


def sfl_invocations(line: str) -> list[list[str]]:
    """The argument lists of every `sfl` command in one shell line (after any VAR=value prefixes)."""
    line = re.sub(r"^\s*\$\s+", "", line)
    if not re.search(r"(^|[\s;&|(])sfl(\s|$)", line):
        return []
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    lexer.commenters = "#"
    words, invocations = list(lexer), []
    segment: list[str] = []
    for word in words + [";"]:
        if word in OPERATORS:
            while segment and ASSIGNMENT.match(segment[0]):
                segment.pop(0)
            if segment and segment[0] == "sfl":
                invocations.append(segment[1:])
            segment = []
        else:
            segment.append(word)
    return invocations


def cli_options() -> tuple[set[str], dict[str, set[str]]]:
    """The top level's options and, per command, every option name it accepts (read from the typer app)."""
    root = typer.main.get_command(app)
    context = click.Context(root, info_name="sfl")

    def names(command: click.Command) -> set[str]:
        found = set(command.get_help_option_names(context))
        for parameter in command.params:
            if parameter.param_type_name == "option":  # typer may vendor its own click: no isinstance
                found.update(parameter.opts + parameter.secondary_opts)
        return found

    return names(root), {name: names(command) for name, command in root.commands.items()}


def unknown_in_commands(text: str, top: set[str], commands: dict[str, set[str]]) -> list[str]:
    problems = []
    for line in shell_lines(text):
        for arguments in sfl_invocations(line):
            if not arguments:
                continue
            head, rest = arguments[0], arguments[1:]
            if not re.match(r"^(-|[a-z][a-z-]*$)", head):  # a table of output, e.g. `sfl   8,192  0.61`
                continue
            if head.startswith("-"):
                if head not in top:
                    problems.append(f"`sfl {head}`: sfl has no option {head}")
                continue
            if head not in commands:
                problems.append(f"`sfl {' '.join(arguments)}`: no command {head!r}")
                continue
            for word in rest:
                option = word.split("=", 1)[0]
                if re.match(r"^--?[A-Za-z]", option) and option not in commands[head]:
                    problems.append(f"`sfl {' '.join(arguments)}`: sfl {head} has no option {option}")
    return problems


@pytest.fixture(scope="module")
def options():
    return cli_options()


@pytest.mark.parametrize("path", DOCUMENTS, ids=lambda path: str(path.relative_to(ROOT)))
def test_every_relative_link_and_anchor_resolves(path):
    assert broken_links(path) == []


@pytest.mark.parametrize("path", DOCUMENTS, ids=lambda path: str(path.relative_to(ROOT)))
def test_every_sfl_command_line_names_real_commands_and_options(path, options):
    assert unknown_in_commands(path.read_text(), *options) == []


def test_the_checks_catch_what_they_are_for(tmp_path, options):
    """A broken link, a missing anchor, a link out of the repository, an unknown command and an unknown
    option are each reported; anchors follow GitHub's rules (backticks, punctuation, duplicates)."""
    (tmp_path / "other.md").write_text("# Trackers: `sfl train --log`, `sfl export`\n\n## Notes\n\n## Notes\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n[ok](other.md#trackers-sfl-train---log-sfl-export) [second](other.md#notes-1) [self](#page)\n"
        "[gone](missing.md) [no anchor](other.md#nothing) [out](../outside.md) `[not a link](missing.md)`\n\n"
        "```bash\nsfl cvar runs/a --ci 95 --compare runs/a && sfl trian --env x\n"
        "XLA_CLIENT_MEM_FRACTION=.3 sfl train --env jaxnav \\\n  --no-such-option 1   # a comment --ignored\n```\n"
        "```python\nsfl train --bogus  # not shell: not checked\n```\n")
    assert sorted(broken_links(page, root=tmp_path)) == [
        "page.md: ../outside.md leaves the repository",
        "page.md: missing.md: no such file",
        "page.md: other.md#nothing: no heading with that anchor in other.md"]
    problems = unknown_in_commands(page.read_text(), *options)
    assert len(problems) == 2
    assert "no command 'trian'" in problems[0] and "sfl train has no option --no-such-option" in problems[1]


def test_the_readme_command_table_lists_every_command(options):
    """One row per command of `sfl --help`, no more, no less."""
    readme = (ROOT / "README.md").read_text()
    rows = re.findall(r"^\|\s*`sfl ([a-z][a-z-]*)[^`]*`\s*\|", readme, re.M)
    assert sorted(set(rows)) == sorted(options[1]), "the README's command table and `sfl --help` differ"


# --- no "SPEC" ----------------------------------------------------------------------------------------

def help_texts() -> dict[str, str]:
    root = typer.main.get_command(app)
    context = click.Context(root, info_name="sfl")
    texts = {"sfl --help": root.get_help(context)}
    for name, command in root.commands.items():
        texts[f"sfl {name} --help"] = command.get_help(click.Context(command, info_name=name, parent=context))
    return texts


def test_no_spec_in_the_shipped_text_or_the_help():
    """Users never see the internal specification: text cites the paper by section or a docs page."""
    files = [*DOCUMENTS, ROOT / "levelsets" / "sources" / "README.md", ROOT / "experiments" / "laptop" / "run.sh",
             ROOT / "pyproject.toml", *sorted(path for path in (ROOT / "sfl_cli").rglob("*")
                                              if path.suffix in {".py", ".md", ".toml", ".txt", ".json"})]
    texts = {str(path.relative_to(ROOT)): path.read_text() for path in files}
    texts.update(help_texts())
    found = [f"{name}: {line.strip()}" for name, text in texts.items() for line in text.splitlines()
             if re.search(r"\bSPEC\b", line)]
    assert found == []
    assert len(help_texts()) == 1 + len(typer.main.get_command(app).commands) > 10


def test_ci_runs_the_readmes_install_and_test_commands():
    """.ci/run is what a new user types: the README's Install and Test code blocks, line for line."""
    readme = (ROOT / "README.md").read_text()
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    for section in ("Install", "Test"):
        body = re.search(rf"^## {section}\n(.*?)(?=^## )", readme, re.M | re.S)[1]
        commands = [line.strip() for language, lines in fenced_blocks(body) for line in lines if line.strip()]
        assert commands, f"the README's {section} section has no command"
        for command in commands:
            assert any(command == line or command in line.split(" && ") for line in ci), (section, command)
