"""``mkdocs build --strict`` with the repository's mkdocs.yml and hook.

The site is built in ``tmp_path`` from one-line stand-ins of the hand-written pages, so this
checks the configuration, the nav, the hook and the generated reference pages (their Markdown,
anchors and links) apart from what the pages say; ``make docs`` builds the real pages.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from harness import reference
from harness.registry import all_registries

ROOT = Path(__file__).resolve().parents[2]

pytest.importorskip("mkdocs")
pytest.importorskip("material")
yaml = pytest.importorskip("yaml")


def nav_pages(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, list):
        return [page for item in node for page in nav_pages(item)]
    if isinstance(node, dict):
        return [page for value in node.values() for page in nav_pages(value)]
    return []


def site_with_stand_ins(tmp_path: Path, extra: str = "") -> Path:
    """A copy of the docs configuration whose hand-written pages are one heading each;
    ``extra`` is appended to the home page."""
    site = tmp_path / "site-src"
    (site / "docs").mkdir(parents=True)
    shutil.copy(ROOT / "mkdocs.yml", site / "mkdocs.yml")
    shutil.copytree(ROOT / "docs" / "hooks", site / "docs" / "hooks")
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))
    generated = {f"reference/{name}" for name in reference.PAGES}
    # the sections of hand-written pages that the generated pages link to
    anchors: dict[str, list[str]] = {}
    for render in reference.PAGES.values():
        for page, anchor in re.findall(r"\]\(\.\./([\w/.-]+\.md)#([\w-]+)\)", render()):
            anchors.setdefault(page, []).append(anchor)
    for page in nav_pages(config["nav"]):
        if page not in generated:
            path = site / "docs" / page
            path.parent.mkdir(parents=True, exist_ok=True)
            sections = "".join(f"\n## {a}\n" for a in dict.fromkeys(anchors.get(page, [])))
            path.write_text(f"# {page}\n{sections}" + (extra if page == "index.md" else ""),
                            encoding="utf-8")
    return site


def build(site: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict"], cwd=site,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_the_site_builds_strict_with_the_generated_pages(tmp_path: Path) -> None:
    site = site_with_stand_ins(tmp_path)
    result = build(site)
    assert result.returncode == 0, result.stderr
    html = (site / "site" / "reference" / "components" / "index.html").read_text("utf-8")
    # the build loads Bellwether's own components only; this process has the test plugin's too
    for kind, registry in all_registries().items():
        for entry in registry:
            if entry.provider.source is None:
                assert f'id="{reference.component_anchor(kind, entry.name)}"' in html
    assert 'id="env-gymnasium-cartpole-physics"' in html and 'id="env-fake-corridor"' not in html
    assert (site / "site" / "reference" / "metric-names" / "index.html").exists()
    assert not (site / "site" / "hooks").exists(), "build code is not published"


@pytest.mark.slow
def test_a_broken_anchor_fails_the_build(tmp_path: Path) -> None:
    site = site_with_stand_ins(tmp_path, "\n[dqn](reference/components.md#agent-no-such)\n")
    result = build(site)
    assert result.returncode != 0
    assert "agent-no-such" in result.stderr


@pytest.mark.slow
def test_a_hand_written_generated_page_fails_the_build(tmp_path: Path) -> None:
    site = site_with_stand_ins(tmp_path)
    (site / "docs" / "reference" / "components.md").write_text("# typed\n", encoding="utf-8")
    result = build(site)
    assert result.returncode != 0
    assert "generated at build time" in result.stderr
