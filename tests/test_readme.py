"""The README's examples stay true.

- Every ```python block runs (in a fresh namespace; the README keeps its loops short).
- Every ``skydodge ...`` command line (in a ```bash/```sh block or inline code of the README, or in
  a shell block of docs/) names commands that exist: ``skydodge <subcommand...> --help`` exits 0
  and lists every option the line uses. The commands are not run (some fly for minutes).
- README.md is at most 200 lines, and every relative link in README.md and docs/ points to a file
  that exists (and, for ``#anchor`` links into markdown, to a heading that exists).
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from functools import cache, lru_cache
from importlib.metadata import entry_points
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
README_MAX_LINES = 200

_FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
_INLINE_CODE = re.compile(r"`([^`\n]+)`")
_LINK = re.compile(r"\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def _blocks(text: str, languages: set[str]) -> list[str]:
    return [m.group(2) for m in _FENCE.finditer(text) if m.group(1).lower() in languages]


def _without_code(text: str) -> str:
    """Markdown text with fenced blocks and inline code removed (links inside code are not links)."""
    return _INLINE_CODE.sub("", _FENCE.sub("", text))


def _shell_words(line: str) -> list[str]:
    """A shell line's words, with ``&``, ``&&``, ``|``, ``;`` … as words of their own; comments dropped."""
    lex = shlex.shlex(line, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    lex.commenters = "#"
    return list(lex)


def _command_lines(text: str, inline: bool = True) -> list[str]:
    """Each ``skydodge ...`` command of a page: from its shell blocks, then (``inline``) from inline code."""
    out = []
    for block in _blocks(text, {"bash", "sh", "shell", "console"}):
        for line in block.replace("\\\n", " ").splitlines():
            segment: list[str] = []
            for word in _shell_words(line) + [";"]:
                if set(word) <= set("&|;<>()"):
                    if segment[:1] == ["skydodge"]:
                        out.append(shlex.join(segment))
                    segment = []
                else:
                    segment.append(word)
    for span in _INLINE_CODE.findall(_without_fences(text)) if inline else []:
        if span.startswith("skydodge ") or span == "skydodge":
            out.append(span)
    return out


def _without_fences(text: str) -> str:
    return _FENCE.sub("", text)


def _readme() -> str:
    return README.read_text(encoding="utf-8")


@lru_cache(maxsize=1)
def _cli() -> click.Command:
    eps = [ep for ep in entry_points(group="console_scripts") if ep.name == "skydodge"]
    assert eps, "the skydodge console script is not installed (pip install -e .)"
    return eps[0].load()


@cache
def _help(path: tuple[str, ...]) -> str:
    res = CliRunner().invoke(_cli(), [*path, "--help"])
    assert res.exit_code == 0, f"skydodge {' '.join(path)} --help exited {res.exit_code}:\n{res.output}"
    return res.output


def _split_command(line: str) -> tuple[tuple[str, ...], list[str]]:
    """``skydodge a b --x 1`` -> (("a", "b"), ["--x", "1"]), checking that each subcommand exists."""
    tokens = shlex.split(line)[1:]
    cmd, path = _cli(), []
    while isinstance(cmd, click.Group) and tokens and not tokens[0].startswith("-"):
        name = tokens.pop(0)
        assert name in cmd.commands, f"{line!r}: no command {name!r} under 'skydodge {' '.join(path)}'"
        cmd = cmd.commands[name]
        path.append(name)
    return tuple(path), tokens


def _options(tokens: list[str]) -> list[str]:
    return [t.split("=", 1)[0] for t in tokens if re.match(r"^--?[A-Za-z]", t)]


MARKDOWN = [README, *sorted(DOCS.rglob("*.md"))] if DOCS.is_dir() else [README]
COMMANDS = _command_lines(_readme())
# docs/: the commands of their shell blocks (inline code there may name a command in passing)
DOC_COMMANDS = sorted({c for md in MARKDOWN[1:] for c in _command_lines(md.read_text(encoding="utf-8"), inline=False)})
PYTHON_BLOCKS = _blocks(_readme(), {"python", "py"})


def test_readme_is_short() -> None:
    n = len(_readme().splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines; the front door stays at most {README_MAX_LINES}"


def test_readme_has_examples() -> None:
    assert PYTHON_BLOCKS, "README.md lost its Python example"
    assert any(c.startswith("skydodge fly ") for c in COMMANDS), "README.md lost its `skydodge fly` example"
    assert any(c.startswith("skydodge companion ") for c in COMMANDS), "README.md lost its companion example"


@pytest.mark.parametrize("code", PYTHON_BLOCKS, ids=[f"python-{i}" for i in range(len(PYTHON_BLOCKS))])
def test_python_example_runs(code: str) -> None:
    pytest.importorskip("gymnasium")
    pytest.importorskip("pybullet")
    for n in re.findall(r"range\((\d+)\)", code):
        assert int(n) <= 1000, "keep the README's example loops short: the test runs them"
    exec(compile(code, str(README), "exec"), {"__name__": "__readme__"})  # the README's own code


@pytest.mark.parametrize("line", list(dict.fromkeys(COMMANDS + DOC_COMMANDS)))
def test_command_line_parses(line: str) -> None:
    path, tokens = _split_command(line)
    text = _help(path)
    for opt in _options(tokens):
        assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text), (
            f"{line!r}: option {opt} is not in `skydodge {' '.join(path)} --help`")


def test_console_script_runs() -> None:
    exe = shutil.which("skydodge", path=str(Path(sys.executable).parent)) or shutil.which("skydodge")
    assert exe, "the skydodge console script is not on PATH"
    res = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    text = _without_fences(md.read_text(encoding="utf-8"))
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.+?)\s*#*\s*$", text, re.MULTILINE)}


@pytest.mark.parametrize("md", MARKDOWN, ids=[str(p.relative_to(ROOT)) for p in MARKDOWN])
def test_relative_links_exist(md: Path) -> None:
    text = _without_code(md.read_text(encoding="utf-8"))
    bad = []
    for target in _LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (md.parent / file_part).resolve() if file_part else md
        if not dest.exists():
            bad.append(f"{target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target} (no heading #{anchor})")
    assert not bad, f"{md.relative_to(ROOT)}: broken links: {bad}"
