"""JSON Schema (Draft 2020-12) of the suite format, for editors (``bellwether schema``).

Built from the suite models in :mod:`harness.suite` (their field docstrings become the
descriptions) and, for each component entry, from the registries: ``id`` suggests the
registered names and ``params`` gets the config model of the chosen id through an
``if``/``then`` on ``id``, so an editor completes and checks a component's params. An id the
registries do not know (a plugin's component) leaves ``params`` an open object: the schema
never rejects what ``bellwether validate`` may accept, while ``bellwether validate`` stays
the full check (splits, capabilities, labels, metric names).
"""

from __future__ import annotations

import copy
from typing import Any

from pydantic import BaseModel

from harness.registry import Registry, all_registries

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

# The suite model's component entries ($defs names) and the registry kind of their id.
_COMPONENT_DEFS = {"EnvEntry": "env", "AgentEntry": "agent", "CriticRef": "critic",
                   "ComponentRef": "regularizer", "AttackEntry": "attack",
                   "DetectorEntry": "detector"}


def suite_schema() -> dict[str, Any]:
    """The JSON Schema of a suite file, with per-component ``params`` schemas.

    Returns:
        A JSON-serialisable Draft 2020-12 schema; ``additionalProperties: false`` wherever the
        suite models reject unknown keys.
    """
    from harness.suite import SuiteModel

    registries = all_registries()
    schema = SuiteModel.model_json_schema()
    defs = schema.setdefault("$defs", {})
    for def_name, kind in _COMPONENT_DEFS.items():
        if def_name in defs:
            _add_component_params(defs, def_name, registries[kind])
    return {"$schema": SCHEMA_DIALECT, **schema, "title": "Bellwether suite"}


def _add_component_params(defs: dict[str, Any], def_name: str, registry: Registry[Any]) -> None:
    """Suggest ``registry``'s names for ``id`` and give ``params`` the chosen id's config."""
    entry_schema = defs[def_name]
    id_schema = entry_schema["properties"]["id"]
    names = registry.names()
    entry_schema["properties"]["id"] = {
        **{k: v for k, v in id_schema.items() if k != "type"},
        "description": id_schema.get("description", f"a registered {registry.kind}"),
        "anyOf": [{"enum": names}, {"type": "string"}],
    }
    cases = []
    for entry in registry:
        params = _inline_defs(entry.config, f"{registry.kind}.{entry.name}.", defs)
        params["description"] = (f"params of {registry.kind} {entry.name!r}"
                                 + (f": {entry.summary}" if entry.summary else ""))
        cases.append({"if": {"properties": {"id": {"const": entry.name}}, "required": ["id"]},
                      "then": {"properties": {"params": params}}})
    if cases:
        entry_schema["allOf"] = entry_schema.get("allOf", []) + cases


def _inline_defs(model: type[BaseModel], prefix: str, defs: dict[str, Any]) -> dict[str, Any]:
    """``model``'s schema with its own ``$defs`` moved into ``defs`` under ``prefix``."""
    schema = copy.deepcopy(model.model_json_schema())
    own = schema.pop("$defs", {})
    renamed = {f"#/$defs/{name}": f"#/$defs/{prefix}{name}" for name in own}

    def retarget(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: (renamed.get(v, v) if k == "$ref" else retarget(v))
                    for k, v in node.items()}
        if isinstance(node, list):
            return [retarget(v) for v in node]
        return node

    for name, sub in own.items():
        defs[f"{prefix}{name}"] = retarget(sub)
    return retarget(schema)
