"""``bellwether schema``: a valid JSON Schema of the suite format that the committed suites meet,
that rejects unknown keys, and that describes every field."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import pytest

from harness.cli import main
from harness.registry import all_registries
from harness.schema import suite_schema

jsonschema = pytest.importorskip("jsonschema")

ROOT = Path(__file__).resolve().parents[2]
SUITE_FILES = sorted((ROOT / "suites").glob("*.toml"))

MINIMAL = {
    "suite": {"name": "minimal", "seeds": 1},
    "budget": {"frames": 400},
    "env": [{"id": "fake/corridor", "split": "iid"}],
    "agent": [{"name": "dqn", "id": "dqn"}],
}


@pytest.fixture(scope="module")
def validator() -> Any:
    schema = suite_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def errors(validator: Any, data: dict[str, Any]) -> list[str]:
    return [error.message for error in validator.iter_errors(data)]


def with_(path: tuple[str | int, ...], value: Any) -> dict[str, Any]:
    """A deep copy of MINIMAL with ``value`` set at ``path``."""
    data = json.loads(json.dumps(MINIMAL))
    node: Any = data
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    return data


def test_schema_is_a_valid_draft_2020_12_schema() -> None:
    schema = suite_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)
    json.dumps(schema)  # serialisable as written by the command


@pytest.mark.parametrize("path", SUITE_FILES, ids=lambda p: p.name)
def test_every_committed_suite_validates(validator: Any, path: Path) -> None:
    with path.open("rb") as handle:
        assert errors(validator, tomllib.load(handle)) == []


def test_the_minimal_suite_validates(validator: Any) -> None:
    assert errors(validator, MINIMAL) == []


@pytest.mark.parametrize("path", [
    ("colour",), ("suite", "colour"), ("budget", "colour"), ("env", 0, "colour"),
    ("agent", 0, "colour"), ("agent", 0, "critic"), ("env", 0, "params"),
    ("agent", 0, "params"),
], ids=lambda p: ".".join(map(str, p)))
def test_an_unknown_key_is_rejected(validator: Any, path: tuple[str | int, ...]) -> None:
    # ``critic`` and ``params`` are known keys: the unknown key goes inside them
    value: Any = {"id": "mlp", "colour": 1} if path[-1] == "critic" else (
        {"colour": 1} if path[-1] == "params" else 1)
    found = errors(validator, with_(path, value))
    assert any("colour" in message for message in found), found


def test_a_known_components_params_are_typed(validator: Any) -> None:
    assert errors(validator, with_(("agent", 0, "params"), {"batch_size": 32})) == []
    assert errors(validator, with_(("agent", 0, "params"), {"batch_size": "32"}))


def test_an_unregistered_id_leaves_its_params_open(validator: Any) -> None:
    # a plugin's component: ``bellwether validate`` decides, the schema does not reject it
    data = with_(("agent", 0), {"name": "mine", "id": "not_registered", "params": {"x": 1}})
    assert errors(validator, data) == []


def test_a_missing_required_key_is_rejected(validator: Any) -> None:
    data = json.loads(json.dumps(MINIMAL))
    del data["budget"]
    assert any("budget" in message for message in errors(validator, data))


def test_every_registered_name_is_suggested_for_its_id() -> None:
    defs = suite_schema()["$defs"]
    for def_name, kind in {"EnvEntry": "env", "AgentEntry": "agent", "CriticRef": "critic",
                           "ComponentRef": "regularizer", "AttackEntry": "attack",
                           "DetectorEntry": "detector"}.items():
        id_schema = defs[def_name]["properties"]["id"]
        assert id_schema["anyOf"][0]["enum"] == all_registries()[kind].names(), def_name


def test_every_suite_field_has_a_description() -> None:
    schema = suite_schema()
    suite_defs = {name: d for name, d in schema["$defs"].items() if "." not in name}
    missing = [f"{owner}.{name}"
               for owner, node in [("SuiteModel", schema), *suite_defs.items()]
               for name, prop in node.get("properties", {}).items()
               if not prop.get("description")]
    assert missing == []


def test_the_command_writes_the_schema_to_a_file(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "editor" / "bellwether.schema.json"
    assert main(["schema", "--output", str(out)]) == 0
    assert json.loads(out.read_text(encoding="utf-8")) == suite_schema()
    assert str(out) in capsys.readouterr().out


def test_the_command_writes_the_schema_to_stdout(capsys) -> None:  # noqa: ANN001
    assert main(["schema"]) == 0
    assert json.loads(capsys.readouterr().out) == suite_schema()


def test_an_unwritable_output_exits_2(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["schema", "--output", str(blocker / "schema.json")]) == 2
    err = capsys.readouterr().err
    assert "--output" in err and str(blocker / "schema.json") in err
