"""The README's and docs' examples run, and every ``needlenav.…`` name they mention exists.

- every ```python block of README.md and docs/**/*.md is executed (in a fresh namespace, in a
  temporary folder holding ``study/`` with two simulated insertions, for the batch example);
- the ``needlenav …`` commands of the README's ```bash blocks run in order in one folder,
  each exiting 0 (``pip install`` and the test command are what CI itself runs);
- every dotted name ``needlenav.a.b[.c]`` written in those files imports (a module, or an
  attribute of one), and every source path such as ``planning/verify.py`` exists under
  src/needlenav, so a moved module cannot leave the docs pointing at nothing.
"""

from __future__ import annotations

import importlib
import re
import shlex
from pathlib import Path

import pytest

from needlenav.cli import main

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.M | re.S)
DOTTED = re.compile(r"\bneedlenav(?:\.[A-Za-z_]\w*)+")
PARTS = "geometry|scene|planning|estimation|io|jobs|bench|report|commands"
SOURCE_PATH = re.compile(rf"(?<![\w/])(?:src/needlenav/)?((?:{PARTS})/[\w/]+\.py)")


def _blocks(language: str) -> list[tuple[str, str]]:
    out = []
    for doc in DOCS:
        for i, m in enumerate(FENCE.finditer(doc.read_text())):
            if m.group(1) == language:
                out.append((f"{doc.relative_to(ROOT)}#{i}", m.group(2)))
    return out


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("docs")
    for name, profile in (("a", "p1"), ("b", "p3")):
        assert main(["simulate", "--model", "spbn", "--profile", profile, "--out", str(root / "study" / name)]) == 0
    return root


@pytest.mark.slow
@pytest.mark.parametrize("where, code", _blocks("python"), ids=[w for w, _ in _blocks("python")])
def test_python_example_runs(where, code, workspace, monkeypatch):
    monkeypatch.chdir(workspace)
    exec(compile(code, where, "exec"), {"__name__": "__doc_example__"})


def _readme_commands() -> list[list[str]]:
    """The ``needlenav`` commands of the README's bash blocks, in order, without ``needlenav``."""
    commands = []
    for where, block in _blocks("bash"):
        if not where.startswith("README.md"):
            continue
        for line in block.splitlines():
            for part in line.split("#", 1)[0].split("&&"):
                argv = shlex.split(part)
                if argv and argv[0] == "needlenav":
                    commands.append(argv[1:])
    return commands


def test_readme_has_the_commands_this_test_runs():
    firsts = [c[0] for c in _readme_commands()]
    assert {"plan", "simulate", "estimate", "report"} <= set(firsts), firsts


@pytest.mark.slow
def test_readme_commands_run_in_order(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for argv in _readme_commands():
        assert main(argv) == 0, " ".join(argv)


def _mentions(pattern: re.Pattern) -> list[tuple[str, str]]:
    """Every distinct match of ``pattern`` in the docs, with the first file that has it."""
    seen = {}
    for doc in DOCS:
        for found in pattern.findall(doc.read_text()):
            seen.setdefault(found, str(doc.relative_to(ROOT)))
    return sorted(seen.items())


def _resolves(name: str) -> bool:
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


@pytest.mark.parametrize("name, doc", _mentions(DOTTED))
def test_dotted_name_in_docs_exists(name, doc):
    assert _resolves(name), f"{doc} mentions {name}, which does not import"


@pytest.mark.parametrize("path, doc", _mentions(SOURCE_PATH))
def test_source_path_in_docs_exists(path, doc):
    assert (ROOT / "src" / "needlenav" / path).is_file(), f"{doc} mentions {path}, which does not exist"
