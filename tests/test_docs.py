"""The documentation's snippets run, so the guide cannot rot.

Conventions for README.md and docs/**/*.md:

- A fenced block whose info string is ``python`` is run: each block on its own, in a fresh
  module namespace, with a temporary folder as the working directory. It must be fast (seconds):
  no dataset generation, no training.
- A block that is deliberately not runnable (a fragment, or code that needs a generated
  dataset, a GPU or a package that is not installed) is fenced ``python no-run``. It is
  compiled, not run, so its syntax is still checked.
- A ``yaml`` block that holds a whole suite (``name`` and ``tables``) must load as a suite.
- Shell blocks (``console``, ``bash``, ...) are not run, but every ``avatarbench <command>`` that
  a code block or inline code span names must be a subcommand of the CLI (``data`` also its
  sub-subcommand), with the ``--options`` named on the same line.
- The README's method (the block that defines ``class GrownBody``) is the file
  ``examples/grown-body/grown_body/method.py``, character for character.
- Relative links point to files that exist, and ``#anchors`` to their headings.
"""
from __future__ import annotations

import argparse
import re
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
EXAMPLE_METHOD = ROOT / "examples" / "grown-body" / "grown_body" / "method.py"
SETUP_COMMANDS = (
    "python3 -m venv .venv && .venv/bin/pip install -c requirements.lock -e . && .venv/bin/avatarbench run smoke",
    "bash .ci/run",
)


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    info: tuple[str, ...]  # the fence's info string, split: ("python", "no-run")
    code: str

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"

    @property
    def language(self) -> str:
        return self.info[0] if self.info else ""


_FENCE = re.compile(r"^(?P<indent> *)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")


def fenced_blocks(page: Path) -> list[Block]:
    """The fenced code blocks of a Markdown page (indented fences of list items included; their
    indentation is removed from the code)."""
    blocks, lines = [], page.read_text().splitlines()
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, start = len(m["indent"]), m["fence"], i
        body = []
        i += 1
        while i < len(lines) and not (lines[i].strip().startswith(fence[0] * len(fence))
                                      and not lines[i].strip().strip(fence[0])):
            body.append(lines[i][indent:] if lines[i][:indent].strip() == "" else lines[i])
            i += 1
        blocks.append(Block(page, start + 1, tuple(m["info"].split()), "\n".join(body) + "\n"))
        i += 1
    return blocks


def prose(page: Path) -> str:
    """The page without its fenced blocks."""
    text, out, inside = page.read_text().splitlines(), [], None
    for line in text:
        m = _FENCE.match(line)
        if m and inside is None:
            inside = m["fence"]
        elif inside is not None and line.strip().startswith(inside) and not line.strip().strip(inside[0]):
            inside = None
        elif inside is None:
            out.append(line)
    return "\n".join(out)


ALL_BLOCKS = [b for page in PAGES for b in fenced_blocks(page)]
PYTHON = [b for b in ALL_BLOCKS if b.language == "python"]
RUNNABLE = [b for b in PYTHON if "no-run" not in b.info]
NO_RUN = [b for b in PYTHON if "no-run" in b.info]


@pytest.mark.parametrize("block", RUNNABLE, ids=[b.where for b in RUNNABLE])
def test_python_snippet_runs(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    name = "doc_snippet_" + re.sub(r"\W", "_", block.where)
    module = types.ModuleType(name)  # a real module, so dataclasses and type hints resolve
    sys.modules[name] = module
    try:
        exec(compile(block.code, block.where, "exec"), module.__dict__)
    finally:
        del sys.modules[name]


@pytest.mark.parametrize("block", NO_RUN, ids=[b.where for b in NO_RUN])
def test_no_run_snippet_compiles(block):
    compile(block.code, block.where, "exec")


def test_the_pages_have_runnable_snippets():
    assert {b.page for b in RUNNABLE} >= {ROOT / "README.md", ROOT / "docs" / "adding-a-method.md"}


def test_readme_method_is_the_example_package_file():
    shown = [b for b in PYTHON if b.page.name == "README.md" and "class GrownBody(" in b.code]
    if not shown:
        pytest.skip("the README shows no copy of examples/grown-body's method")
    assert len(shown) == 1, f"the README shows GrownBody {len(shown)} times"
    assert shown[0].code == EXAMPLE_METHOD.read_text(), (
        f"{shown[0].where} differs from {EXAMPLE_METHOD.relative_to(ROOT)}: copy the file into the README")


def test_readme_keeps_the_two_setup_commands():
    readme = (ROOT / "README.md").read_text()
    for command in SETUP_COMMANDS:
        assert f"```bash\n{command}\n```" in readme, f"the README lost its set-up command {command!r}"
    assert (ROOT / ".ci" / "run").is_file()


def test_the_setup_commands_install_the_locked_versions():
    """The README's command and .ci/run install with requirements.lock, which pins every
    package that can move a number; this environment has exactly those versions."""
    from importlib.metadata import version

    from avatarbench.environment import SCORE_DEPENDENCIES

    assert "-c requirements.lock" in SETUP_COMMANDS[0]
    assert "pip install -q -c requirements.lock -e '.[test]'" in (ROOT / ".ci" / "run").read_text()
    from packaging.markers import Marker

    lock = (ROOT / "requirements.lock").read_text()
    pins = {name: pin for name, pin, marker in re.findall(r"^([A-Za-z0-9._-]+)==([^\s;]+)(?: ; (.*))?$", lock, re.M)
            if not marker or Marker(marker).evaluate()}  # this platform's and Python's pin of each
    assert "--exclude-newer" in lock.splitlines()[1]  # the header records the resolution's cut-off
    for name in SCORE_DEPENDENCIES:
        assert name in pins, f"requirements.lock does not pin {name}"
        assert version(name) == pins[name], (f"{name} {version(name)} is installed, the lock pins {pins[name]}: "
                                             "install with pip install -c requirements.lock")


SUITES = [b for b in ALL_BLOCKS if b.language == "yaml" and re.search(r"^name:", b.code, re.M)
          and re.search(r"^tables:", b.code, re.M)]


@pytest.mark.parametrize("block", SUITES, ids=[b.where for b in SUITES])
def test_suite_snippet_loads(block):
    from avatarbench.benchmarks.suite import load_suite_text

    suite = load_suite_text(block.code, block.where)
    assert suite.methods and suite.tables


# ----- commands ---------------------------------------------------------------------------------

def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


_MENTION = re.compile(r"(?:^|(?<=[\s/$(]))avatarbench ([a-z][\w-]*)([^\n`#]*)")


def command_mentions() -> list[tuple[str, str]]:
    """(where, "avatarbench ..." text up to the end of its line, a comment or a code span) for
    every command named in a non-Python code block or an inline code span of the pages."""
    found = []
    for page in PAGES:
        rel = page.relative_to(ROOT)
        texts = [(f"{rel}:{b.line}", b.code) for b in fenced_blocks(page) if b.language != "python"]
        texts += [(f"{rel} (inline)", span) for span in re.findall(r"`([^`\n]+)`", prose(page))]
        for where, text in texts:
            for line in text.splitlines():
                for m in _MENTION.finditer(line):
                    found.append((where, m[1], m[2]))
    return found


MENTIONS = command_mentions()


def test_the_pages_name_commands():
    assert {cmd for _, cmd, _ in MENTIONS} >= {"run", "metrics", "table", "methods", "data"}


@pytest.mark.parametrize("where,command,rest", MENTIONS, ids=[f"{w}: {c}{r}".strip() for w, c, r in MENTIONS])
def test_named_command_exists(where, command, rest):
    from avatarbench.cli import build_parser

    commands = _subparsers(build_parser())
    assert command in commands, f"{where}: `avatarbench {command}` is not a command ({', '.join(commands)})"
    parser = commands[command]
    rest = re.split(r"&&|;|\|\|", rest)[0]
    tokens = rest.split()
    nested = _subparsers(parser)
    if nested:
        sub = tokens[0].split("|")[0] if tokens else ""
        assert sub in nested, f"{where}: `avatarbench {command} {sub}` is not a command ({', '.join(nested)})"
        parser = nested[sub]
    known = _options(parser)
    for token in tokens:
        option = token.strip("[](),.;:").split("=")[0]
        if option.startswith("--"):
            assert option in known, f"{where}: `avatarbench {command}` has no option {option} ({', '.join(sorted(known))})"


# ----- links --------------------------------------------------------------------------------------

def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    return {_anchor(m[1]) for m in re.finditer(r"^#+\s+(.*)$", prose(page), re.M)}


LINKS = [(page, target) for page in PAGES
         for target in re.findall(r"\]\(([^)\s]+)\)", prose(page))
         if not re.match(r"[a-z]+:", target)]


@pytest.mark.parametrize("page,target", LINKS, ids=[f"{p.relative_to(ROOT)} -> {t}" for p, t in LINKS])
def test_relative_link_resolves(page, target):
    path, _, anchor = target.partition("#")
    dest = (page.parent / path).resolve() if path else page
    assert dest.exists(), f"{page.relative_to(ROOT)}: link to {target} points to nothing"
    if anchor and dest.suffix == ".md":
        assert anchor in _anchors(dest), f"{page.relative_to(ROOT)}: {dest.name} has no heading #{anchor}"
