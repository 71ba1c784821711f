"""The docs' generated reference pages: components and their params, and metric names.

Rendered from the registries' config models and :mod:`harness.metrics.names` at docs build
time (``docs/hooks/reference.py``), so the tables cannot drift from the code. Each function
returns Markdown for MkDocs (Python-Markdown with ``tables`` and ``attr_list``).

``python -m harness.reference DIR`` writes both pages into ``DIR`` (to read them without MkDocs).
"""

from __future__ import annotations

import json
import re
import types
import typing
from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from harness.metrics import names
from harness.registry import Entry, Registry, all_registries

KIND_TITLES = {"env": "Env families", "agent": "Agents", "critic": "Critics",
               "regularizer": "Regularizers", "attack": "Attacks", "detector": "Detectors"}
"""Section title of each registry kind, in page order."""

KIND_USAGE = {
    "env": '`[[env]] id = "NAME"`, its parameters in `params`',
    "agent": '`[[agent]] id = "NAME"`, its parameters in `params`',
    "critic": '`critic = { id = "NAME", params = {...} }` of an `[[agent]]`',
    "regularizer": '`regularizers = [{ id = "NAME", params = {...} }]` of an `[[agent]]`',
    "attack": '`[[attack]] id = "NAME"`, its parameters in `params`',
    "detector": '`[[detector]] id = "NAME"`, its parameters in `params`',
}

# Capability class attributes shown per kind (what the suite validator checks combinations on).
CAPABILITIES = {"env": ("splits", "action_kind", "observation_kind"), "agent": ("action_kinds",),
                "critic": ("observation_kinds",), "attack": ("action_kinds",),
                "detector": ("scores_at", "action_kinds")}


def component_anchor(kind: str, name: str) -> str:
    """The heading id of a component on the components page, e.g. ``critic-mlp``."""
    return f"{kind}-" + re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-")


def render_components_page(registries: Mapping[str, Registry[Any]] | None = None) -> str:
    """The whole components page: every kind's components, each with its params table."""
    registries = all_registries() if registries is None else registries
    lines = ["# Components", "",
             "Every registered component by kind, with its parameters: what a suite's `params` "
             "table of that component accepts, the default of each key it may omit, and the "
             "allowed values. Unknown keys, wrong types (`1` for `1.0` is fine, `\"1\"` is not) "
             "and values out of range are rejected by `bellwether validate`. "
             "`bellwether list` prints the same from the command line.", ""]
    for kind in KIND_TITLES:
        if kind in registries:
            lines += [render_kind(kind, registries[kind], level=2).rstrip(), ""]
    return "\n".join(lines).rstrip() + "\n"


def render_kind(kind: str, registry: Registry[Any], level: int = 2) -> str:
    """One kind's section: a heading, how a suite names it, then each component."""
    hashes = "#" * level
    lines = [f"{hashes} {KIND_TITLES.get(kind, kind)} {{ #{kind} }}", "",
             f"In a suite: {KIND_USAGE.get(kind, f'id = {chr(34)}NAME{chr(34)}')}.", ""]
    if not len(registry):
        lines.append("(none registered)")
    for entry in registry:
        lines += [render_component(kind, entry, level + 1).rstrip(), ""]
    return "\n".join(lines).rstrip() + "\n"


def render_component(kind: str, entry: Entry[Any], level: int = 3) -> str:
    """One component: heading, summary, capabilities, config docstring and params table."""
    lines = [f"{'#' * level} `{entry.name}` {{ #{component_anchor(kind, entry.name)} }}", ""]
    summary = _first_paragraph(entry.cls.__doc__)
    if summary:
        lines += [_escape(summary), ""]
    capabilities = _capabilities(kind, entry.cls)
    if capabilities:
        lines += [capabilities, ""]
    config_doc = _first_paragraph(entry.config.__doc__)
    if config_doc and entry.config.model_fields:
        lines += [_escape(config_doc), ""]
    lines.append(render_params_table(entry.config))
    return "\n".join(lines).rstrip() + "\n"


def render_params_table(config: type[BaseModel]) -> str:
    """The params of ``config`` as a Markdown table: name, type, default, allowed values and,
    when any field has one (a ``Field(description=...)`` or attribute docstring), description."""
    fields = config.model_fields
    if not fields:
        return "No parameters: `params` must be empty or omitted."
    described = any(field.description for field in fields.values())
    header = ["Parameter", "Type", "Default", "Allowed"] + (["Description"] if described else [])
    rows = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for name, field in fields.items():
        annotation = _without_none(field.annotation)
        unit = "characters" if annotation is str else "items"
        allowed = "; ".join(_constraints(field.metadata, unit) + _nested_constraints(annotation))
        cells = [f"`{name}`", f"`{type_text(annotation)}`", _default_text(field), _cell(allowed)]
        rows.append("| " + " | ".join(cells + ([_cell(field.description or "")]
                                               if described else [])) + " |")
    return "\n".join(rows)


def type_text(annotation: Any) -> str:
    """A TOML reader's name for ``annotation``: ``int``, ``list[float]``, ``"a" | "b"``."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return type_text(args[0])
    if origin is typing.Literal:
        return " | ".join(_toml(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(type_text(a) for a in args if a is not type(None))
    if origin in (list, tuple, set, frozenset):
        inner = [a for a in args if a is not Ellipsis]
        if origin is tuple and len(inner) > 1 and len(set(map(type_text, inner))) == 1:
            return f"list[{type_text(inner[0])}] of {len(inner)}"
        return f"list[{' | '.join(dict.fromkeys(type_text(a) for a in inner)) or 'any'}]"
    if origin is dict or annotation is dict:
        return f"table[{type_text(args[1])}]" if args else "table"
    if annotation is Any:
        return "any"
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "table"
    return getattr(annotation, "__name__", str(annotation))


METRIC_GROUPS = (
    ("Generalization", "generalization", names.GENERALIZATION_METRICS,
     "Per run, from the greedy evaluation on the training and the held-out test levels.",
     ("generalization",)),
    ("Security", "security", names.SECURITY_METRICS,
     "Per attacked run (`attack/*`) and per defended run (`defense/*`).",
     ("security", "defenses")),
    ("Cost and diagnostics", "cost", names.COST_METRICS,
     "Per run: wall times, throughput, Q-value diagnostics and critic size.", ("cost",)),
    ("Detection", "detection", tuple(f"detect/<detector>/{m}" for m in names.DETECTOR_METRICS),
     "Per run and per `[[detector]]` entry; `<detector>` is the entry's label (its `name`, "
     "default its id).", ("detection",)),
)
"""Title, anchor, names, scope and the metrics page's sections defining each group (a
heading that moves there fails the strict docs build)."""


def render_metric_names_page() -> str:
    """Every metric name Bellwether writes, by group, linked to the metrics page's
    definitions."""
    lines = ["# Metric names", "",
             "The names a run writes to the store, and what `[[expect]] metric` accepts: "
             "`bellwether validate` rejects any other name. Their definitions are on the "
             "[metrics](../metrics.md) page.", ""]
    for title, anchor, group, scope, sections in METRIC_GROUPS:
        links = " and ".join(f"[{section.capitalize()}](../metrics.md#{section})"
                             for section in sections)
        lines += [f"## {title} {{ #{anchor} }}", "", f"{scope} Definitions: {links}.", ""]
        lines += [f"- `{metric}`" for metric in group]
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _capabilities(kind: str, cls: Any) -> str:
    parts = []
    for attr in CAPABILITIES.get(kind, ()):
        value = getattr(cls, attr, None)
        if value is None:
            continue
        values = sorted(value) if isinstance(value, (set, frozenset)) else (
            list(value) if isinstance(value, (list, tuple)) else [value])
        parts.append(f"{attr.replace('_', ' ')}: " + ", ".join(f"`{v}`" for v in values))
    return " · ".join(parts)


def _without_none(annotation: Any) -> Any:
    """``X | None`` → ``X``: TOML has no null, an unset key takes the default."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]
    return annotation


def _constraints(metadata: list[Any], unit: str = "items") -> list[str]:
    """Human text of pydantic/annotated-types constraints (``> 0``, ``≤ 4096``, ...); lengths
    count ``unit``."""
    out = []
    for item in metadata:
        if isinstance(item, FieldInfo):
            out += _constraints(item.metadata, unit)
            continue
        for attr, text in (("gt", "> {}"), ("ge", "≥ {}"), ("lt", "< {}"), ("le", "≤ {}"),
                           ("multiple_of", "a multiple of {}"),
                           ("min_length", "at least {}"), ("max_length", "at most {}")):
            value = getattr(item, attr, None)
            if value is not None:
                counted = f" {unit.removesuffix('s') if value == 1 else unit}" \
                    if attr.endswith("length") else ""
                out.append(text.format(value) + counted)
        pattern = getattr(item, "pattern", None)
        if pattern is not None:
            out.append(f"matches `{pattern}`")
    return out


def _nested_constraints(annotation: Any) -> list[str]:
    """Constraints on list items (``each > 0``) and on union members."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        unit = "characters" if args[0] is str else "items"
        return _constraints(list(args[1:]), unit) + _nested_constraints(args[0])
    if origin in (list, tuple, set, frozenset) and args:
        inner = [c for a in dict.fromkeys(args) if a is not Ellipsis for c in
                 _nested_constraints(a)]
        return [f"each {c}" for c in dict.fromkeys(inner)]
    if origin in (typing.Union, types.UnionType):
        return [c for a in args for c in _nested_constraints(a)]
    return []


def _default_text(field: FieldInfo) -> str:
    if field.is_required():
        return "required"
    default = field.get_default(call_default_factory=True)
    if default is None:
        return "unset"
    if isinstance(default, BaseModel):
        default = default.model_dump(mode="json")
    return f"`{_toml(default)}`"


def _toml(value: Any) -> str:
    """``value`` as TOML writes it (inline tables for mappings)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple, set, frozenset)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }" \
            if value else "{}"
    return str(value)


def _first_paragraph(doc: str | None) -> str:
    paragraph = (doc or "").strip().split("\n\n")[0]
    return " ".join(line.strip() for line in paragraph.splitlines())


_CODE_SPAN = re.compile(r"(`+)(.+?)\1")


_SPHINX_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|obj|exc):`~?([^`]+)`")


def _escape(text: str) -> str:
    """Escape Markdown emphasis and HTML outside code spans; RST ``x`` and Sphinx roles
    (:class:`x`) become `x`."""
    text = _SPHINX_ROLE.sub(lambda m: f"``{m.group(1)}``", text)
    out, last = [], 0
    for match in _CODE_SPAN.finditer(text):
        out.append(re.sub(r"([*_<\\])", r"\\\1", text[last:match.start()]))
        out.append(f"`{match.group(2)}`")
        last = match.end()
    out.append(re.sub(r"([*_<\\])", r"\\\1", text[last:]))
    return "".join(out)


def _cell(text: str) -> str:
    """Text for a table cell: one line, pipes outside code spans escaped."""
    flat = _escape(" ".join(text.split()))
    pieces = re.split(r"(`[^`]*`)", flat)
    return "".join(p if p.startswith("`") else p.replace("|", "\\|") for p in pieces)


PAGES = {"components.md": render_components_page, "metric-names.md": render_metric_names_page}
"""The generated pages under ``reference/`` and what renders each."""


def main(argv: list[str] | None = None) -> int:
    """Write every page of ``PAGES`` into the directory given as the only argument."""
    import sys
    from pathlib import Path

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        sys.stderr.write("usage: python -m harness.reference DIR\n")
        return 2
    out = Path(args[0])
    out.mkdir(parents=True, exist_ok=True)
    for name, render in PAGES.items():
        (out / name).write_text(render(), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
