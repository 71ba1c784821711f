"""The docs' generated reference pages cover every registry entry, parameter and metric name."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Literal

import pytest
from pydantic import Field

from harness import reference
from harness.metrics import names
from harness.registry import ComponentConfig, all_registries

ROOT = Path(__file__).resolve().parents[2]
ENTRIES = [(kind, entry) for kind, registry in all_registries().items() for entry in registry]


@pytest.fixture(scope="module")
def components_page() -> str:
    return reference.render_components_page()


def section(page: str, anchor: str) -> str:
    """The text under the heading with ``{ #anchor }`` up to the next heading of its level."""
    match = re.search(r"^(#+) .*\{ #" + re.escape(anchor) + r" \}$", page, re.MULTILINE)
    assert match, f"no heading {anchor!r}"
    level = len(match.group(1))
    rest = page[match.end():]
    end = re.search(r"^#{1," + str(level) + r"} ", rest, re.MULTILINE)
    return rest[:end.start()] if end else rest


def test_every_kind_has_a_section(components_page: str) -> None:
    for kind in all_registries():
        assert kind in reference.KIND_TITLES
        section(components_page, kind)


@pytest.mark.parametrize(("kind", "entry"), ENTRIES,
                         ids=[f"{kind}:{entry.name}" for kind, entry in ENTRIES])
def test_every_component_is_on_the_page_with_every_parameter(
        components_page: str, kind: str, entry) -> None:  # noqa: ANN001
    text = section(components_page, reference.component_anchor(kind, entry.name))
    assert f"`{entry.name}`" in components_page
    rows = re.findall(r"^\| `([^`]+)` \|", text, re.MULTILINE)
    assert rows == list(entry.config.model_fields), "a parameter is missing or extra"
    if not entry.config.model_fields:
        assert "No parameters" in text


def test_component_anchors_are_unique() -> None:
    anchors = [reference.component_anchor(kind, entry.name) for kind, entry in ENTRIES]
    assert len(anchors) == len(set(anchors))


class _Example(ComponentConfig):
    """Example config."""

    width: Annotated[int, Field(gt=0, le=4096)] = 64
    widths: list[Annotated[int, Field(gt=0)]] = Field(default_factory=lambda: [64, 64])
    mode: Literal["drop", "downweight"] = "drop"
    scale: float | None = None
    name: Annotated[str, Field(min_length=1)]


def test_the_params_table_states_type_default_and_allowed_values() -> None:
    rows = reference.render_params_table(_Example).splitlines()
    assert rows[0] == "| Parameter | Type | Default | Allowed |"
    assert rows[2:] == [
        "| `width` | `int` | `64` | > 0; ≤ 4096 |",
        "| `widths` | `list[int]` | `[64, 64]` | each > 0 |",
        '| `mode` | `"drop" | "downweight"` | `"drop"` |  |',
        "| `scale` | `float` | unset |  |",
        "| `name` | `str` | required | at least 1 character |",
    ]


def test_a_config_without_fields_says_so() -> None:
    class Empty(ComponentConfig):
        pass

    assert reference.render_params_table(Empty).startswith("No parameters")


def test_every_metric_name_is_on_its_page() -> None:
    page = reference.render_metric_names_page()
    listed = re.findall(r"^- `([^`]+)`$", page, re.MULTILINE)
    expected = [*names.GENERALIZATION_METRICS, *names.SECURITY_METRICS, *names.COST_METRICS,
                *(f"detect/<detector>/{m}" for m in names.DETECTOR_METRICS)]
    assert listed == expected


def test_the_module_writes_both_pages(tmp_path: Path) -> None:
    assert reference.main([str(tmp_path / "reference")]) == 0
    for name, render in reference.PAGES.items():
        assert (tmp_path / "reference" / name).read_text(encoding="utf-8") == render()


def test_the_generated_pages_are_in_the_nav_and_not_in_the_repository() -> None:
    yaml = pytest.importorskip("yaml")
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))

    def pages(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        if isinstance(node, list):
            return [p for item in node for p in pages(item)]
        if isinstance(node, dict):
            return [p for value in node.values() for p in pages(value)]
        return []

    nav = pages(config["nav"])
    for name in reference.PAGES:
        assert f"reference/{name}" in nav
        assert not (ROOT / "docs" / "reference" / name).exists(), "generated, not typed"
    assert "docs/hooks/reference.py" in config["hooks"]


def test_docstring_markup_becomes_markdown() -> None:
    assert reference._escape(":class:`~harness.x.A` of ``b`` with *c* and <d>") == \
        r"`harness.x.A` of `b` with \*c\* and \<d>"


def test_the_metric_groups_link_to_sections_of_the_metrics_page() -> None:
    headings = re.findall(r"^#+ (.+?)\s*$", (ROOT / "docs" / "metrics.md").read_text("utf-8"),
                          re.MULTILINE)
    slugs = {re.sub(r"[^\w-]", "", heading.lower().replace(" ", "-")) for heading in headings}
    for *_, sections in reference.METRIC_GROUPS:
        assert set(sections) <= slugs
