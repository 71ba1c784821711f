"""The README's and the docs' snippets work as written.

Every fenced ``toml`` block with a ``[suite]`` table is a whole suite and must pass
``bellwether validate``; every fenced ``python`` block is run from the repository root in a
fresh interpreter (snippets may read the committed ``results/`` store, never write it). One
test per block, named by file and line.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from harness.cli import main

ROOT = Path(__file__).resolve().parents[2]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
PYTHON_TIMEOUT_S = 300
# A snippet that fails only because one of these is not installed (a lean venv without the
# extras) is skipped, as the tests of those parts are; any other missing module fails it.
OPTIONAL_MODULES = ("highway_env", "metaworld", "mujoco", "ray", "pandas")

# An opening fence: three or more backticks or tildes, the language, then any attributes
# (```python title="x" or ``` { .python }).
_FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*\{?\s*\.?(?P<lang>[\w+-]*)")


@dataclass(frozen=True)
class Snippet:
    """A fenced block: its file, the line of its opening fence, language and text."""

    path: Path
    line: int
    lang: str
    text: str

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT).as_posix()}:{self.line}"


def fenced_blocks(path: Path) -> list[Snippet]:
    """Every fenced code block of a Markdown file, nested fences (``````) kept whole."""
    blocks: list[Snippet] = []
    lines = path.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        match = _FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        fence, indent = match.group("fence"), len(match.group("indent"))
        closing = re.compile(r"^ {0,3}" + re.escape(fence[0]) + "{" + str(len(fence)) + r",}\s*$")
        body, j = [], i + 1
        while j < len(lines) and not closing.match(lines[j]):
            body.append(lines[j][indent:] if lines[j][:indent].isspace() else lines[j])
            j += 1
        blocks.append(Snippet(path, i + 1, match.group("lang").lower(), "\n".join(body) + "\n"))
        i = j + 1
    return blocks


SNIPPETS = [block for path in DOC_FILES for block in fenced_blocks(path)]
SUITES = [s for s in SNIPPETS
          if s.lang == "toml" and re.search(r"^\[suite\]\s*$", s.text, re.MULTILINE)]
PYTHON = [s for s in SNIPPETS if s.lang in ("python", "py")]


def test_fenced_blocks_are_found_with_their_lines(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("text\n\n```toml title=\"a.toml\"\n[suite]\nname = \"x\"\n```\n\n"
                    "````markdown\n```python\nnot a block\n```\n````\n\n"
                    "  ```python\n  print(1)\n  ```\n", encoding="utf-8")
    blocks = fenced_blocks(page)
    assert [(b.line, b.lang) for b in blocks] == [(3, "toml"), (8, "markdown"), (14, "python")]
    assert blocks[0].text == "[suite]\nname = \"x\"\n"
    assert blocks[2].text == "print(1)\n"


@pytest.mark.parametrize("snippet", SUITES, ids=[s.id for s in SUITES])
def test_every_suite_snippet_validates(
        snippet: Snippet, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "suite.toml"
    path.write_text(snippet.text, encoding="utf-8")
    code = main(["validate", str(path)])
    err = capsys.readouterr().err
    assert code == 0, f"{snippet.id}: bellwether validate exited {code}:\n{err}"


@pytest.mark.slow
@pytest.mark.parametrize("snippet", PYTHON, ids=[s.id for s in PYTHON])
def test_every_python_snippet_runs(snippet: Snippet) -> None:
    before = _tree_state(ROOT / "results")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    try:
        result = subprocess.run([sys.executable, "-c", snippet.text], cwd=ROOT, env=env,
                                capture_output=True, text=True, timeout=PYTHON_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{snippet.id}: still running after {PYTHON_TIMEOUT_S} s")
    missing = re.search(r"^ModuleNotFoundError: No module named '([\w.]+)'", result.stderr,
                        re.MULTILINE)
    if result.returncode and missing and missing.group(1).split(".")[0] in OPTIONAL_MODULES:
        pytest.skip(f"{snippet.id} needs {missing.group(1)}, which is not installed")
    assert result.returncode == 0, f"{snippet.id} exited {result.returncode}:\n{result.stderr}"
    assert _tree_state(ROOT / "results") == before, f"{snippet.id} wrote into results/"


def _tree_state(root: Path) -> dict[str, tuple[int, int]]:
    """Size and modification time of every file under ``root``."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()}
