"""The one Registry type and ConfigError: duplicates, unknown names, located parse errors."""

from __future__ import annotations

from typing import Annotated

import pytest
from pydantic import BaseModel, Field

from harness.errors import ConfigError, MissingExtraError, did_you_mean
from harness.registry import (
    AGENTS,
    CRITICS,
    ENVS,
    ComponentConfig,
    Registry,
    all_registries,
    load_builtin_components,
)

# Importing the built-ins pulls in torch and torchrl: pay that once at collection, not in a test.
load_builtin_components()


class WidgetConfig(ComponentConfig):
    size: Annotated[int, Field(gt=0)] = 3
    colour: str = "red"
    scale: float = 1.0


class InnerConfig(ComponentConfig):
    depth: int = 1


class NestedConfig(ComponentConfig):
    inner: InnerConfig = InnerConfig()


def make_registry() -> Registry:
    registry: Registry = Registry("widget")

    @registry.register("round_widget", config=WidgetConfig)
    class RoundWidget:
        """A round widget.

        More text that the summary leaves out.
        """

    @registry.register("square_widget", config=WidgetConfig)
    class SquareWidget:
        pass

    @registry.register("nested", config=NestedConfig)
    class Nested:
        """Nested config."""

    return registry


# -- Registry ---------------------------------------------------------------------------------


def test_register_returns_the_class_and_get_finds_it() -> None:
    registry = make_registry()
    entry = registry.get("round_widget")
    assert entry.name == "round_widget"
    assert entry.cls.__name__ == "RoundWidget"
    assert entry.config is WidgetConfig
    assert entry.summary == "A round widget."
    assert registry.get("square_widget").summary == ""
    assert "round_widget" in registry and "oval_widget" not in registry
    assert len(registry) == 3
    assert registry.names() == ["nested", "round_widget", "square_widget"]
    assert [e.name for e in registry] == registry.names()


def test_a_duplicate_name_raises_and_keeps_the_first() -> None:
    registry = make_registry()
    first = registry.get("round_widget").cls
    with pytest.raises(ValueError, match="round_widget"):
        registry.register("round_widget", config=WidgetConfig)(type("Other", (), {}))
    assert registry.get("round_widget").cls is first
    assert len(registry) == 3


def test_an_unknown_name_lists_every_name_and_suggests_the_closest() -> None:
    registry = make_registry()
    with pytest.raises(ConfigError) as info:
        registry.get("round_widgit", path="agent[0].critic.id")
    err = info.value
    assert err.path == "agent[0].critic.id"
    assert err.given == "round_widgit"
    assert err.allowed == "nested, round_widget, square_widget"
    assert err.suggestion == "round_widget"
    assert str(err) == ("agent[0].critic.id: given 'round_widgit' (str); allowed: nested, "
                        "round_widget, square_widget; did you mean 'round_widget'?")


def test_an_unknown_name_far_from_all_gets_no_suggestion() -> None:
    with pytest.raises(ConfigError) as info:
        make_registry().get("zzzzzzzzzz")
    assert info.value.suggestion is None
    assert "did you mean" not in str(info.value)
    assert info.value.path == "id"


def test_an_unhashable_name_is_a_config_error_not_a_type_error() -> None:
    with pytest.raises(ConfigError) as info:
        make_registry().get(["round_widget"])  # type: ignore[arg-type]
    assert "round_widget" in info.value.allowed


def test_an_empty_registry_says_nothing_is_registered() -> None:
    with pytest.raises(ConfigError) as info:
        Registry("attack").get("reward_flip", path="attack[0].id")
    assert "(nothing is registered)" in str(info.value)


# -- Entry.parse ------------------------------------------------------------------------------


def test_parse_fills_defaults_and_accepts_none() -> None:
    entry = make_registry().get("round_widget")
    assert entry.parse(None) == WidgetConfig(size=3, colour="red", scale=1.0)
    assert entry.parse({"size": 5}).size == 5


def test_parse_unknown_key_is_located_under_the_path_with_a_suggestion() -> None:
    entry = make_registry().get("round_widget")
    with pytest.raises(ConfigError) as info:
        entry.parse({"sise": 4}, path="agent[1].params")
    err = info.value
    assert err.path == "agent[1].params.sise"
    assert "unknown key 'sise'" in str(err)
    assert err.allowed == "colour, scale, size"
    assert err.suggestion == "size"


def test_parse_out_of_range_value_says_what_was_given() -> None:
    entry = make_registry().get("round_widget")
    with pytest.raises(ConfigError) as info:
        entry.parse({"size": -2}, path="env[0].params")
    err = info.value
    assert err.path == "env[0].params.size"
    assert err.given == -2
    assert "given -2 (int)" in str(err)
    assert "greater than 0" in err.allowed


def test_parse_wrong_type_default_path_is_params() -> None:
    entry = make_registry().get("round_widget")
    with pytest.raises(ConfigError) as info:
        entry.parse({"size": "big"})
    assert info.value.path == "params.size"
    assert "'big' (str)" in str(info.value)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_parse_rejects_non_finite_floats_even_without_bounds(value: float) -> None:
    entry = make_registry().get("round_widget")
    with pytest.raises(ConfigError) as info:
        entry.parse({"scale": value}, path="agent[0].params")
    assert info.value.path == "agent[0].params.scale"
    assert "finite" in info.value.allowed


def test_parse_nested_unknown_key_lists_the_nested_models_fields() -> None:
    entry = make_registry().get("nested")
    with pytest.raises(ConfigError) as info:
        entry.parse({"inner": {"dept": 2}}, path="x.params")
    err = info.value
    assert err.path == "x.params.inner.dept"
    assert err.allowed == "depth"
    assert err.suggestion == "depth"


def test_builtin_configs_reject_unknown_keys_and_locate_them() -> None:
    with pytest.raises(ConfigError) as info:
        AGENTS.get("dqn").parse({"n_stepp": 3}, path="agent[0].params")
    assert info.value.path == "agent[0].params.n_stepp"
    assert info.value.suggestion == "n_step"
    with pytest.raises(ConfigError) as info:
        CRITICS.get("mlp").parse({"hidden": [16, 0]}, path="agent[0].critic.params")
    assert info.value.path == "agent[0].critic.params.hidden[1]"


def test_all_registries_has_every_kind_with_the_builtins() -> None:
    registries = all_registries()
    assert list(registries) == ["env", "agent", "critic", "regularizer", "attack", "detector"]
    assert "dqn" in registries["agent"]
    assert "mlp" in registries["critic"]
    assert {"gymnasium/cartpole-physics", "gymnasium/frozenlake-maps", "fake/corridor"} <= \
        set(registries["env"].names())
    assert registries["env"] is ENVS
    for kind, registry in registries.items():
        assert registry.kind == kind
        for entry in registry:
            assert issubclass(entry.config, BaseModel)


# -- ConfigError ------------------------------------------------------------------------------


def test_message_format_is_file_path_given_allowed() -> None:
    err = ConfigError("budget.frames", "many", "an integer > 0", file="suites/x.toml")
    assert str(err) == "suites/x.toml: budget.frames: given 'many' (str); allowed: an integer > 0"
    assert err.args == (str(err),)


def test_message_without_file_path_or_value() -> None:
    assert str(ConfigError("", None, "valid TOML")) == "<top>: given nothing; allowed: valid TOML"


def test_allowed_lists_are_sorted_and_suggest_the_closest_name() -> None:
    err = ConfigError("env[0].split", "interpolaton", ["iid", "interpolation", "extrapolation"],
                      file="s.toml")
    assert str(err) == ("s.toml: env[0].split: given 'interpolaton' (str); allowed: "
                        "extrapolation, iid, interpolation; did you mean 'interpolation'?")


def test_non_string_given_gets_no_suggestion_and_long_values_are_cut() -> None:
    err = ConfigError("a", 12, ["12", "13"])
    assert err.suggestion is None
    long = ConfigError("a", "x" * 500, "short")
    assert len(long.given_repr) <= 80 + len(" (str)")
    assert long.given_repr.endswith("... (str)")


def test_hint_is_appended() -> None:
    err = ConfigError("env[0].id", "highway/merge", "an installed family",
                      hint="pip install 'bellwether[highway]'")
    assert str(err).endswith("(pip install 'bellwether[highway]')")


def test_in_file_attaches_the_file_once_and_keeps_the_suggestion() -> None:
    err = ConfigError("agent[0].id", "dqm", ["dqn"])
    located = err.in_file("a.toml")
    assert located.file == "a.toml"
    assert str(located).startswith("a.toml: agent[0].id: given 'dqm' (str); allowed: dqn")
    assert located.suggestion == "dqn" and "did you mean 'dqn'" in str(located)
    assert located.in_file("b.toml").file == "a.toml"


def test_under_prefixes_the_dotted_path() -> None:
    err = ConfigError("params.size", -1, "an integer > 0", hint="h").in_file("f.toml")
    moved = err.under("env[2]")
    assert moved.path == "env[2].params.size"
    assert moved.file == "f.toml"
    assert moved.hint == "h"
    assert str(moved) == "f.toml: env[2].params.size: given -1 (int); allowed: an integer > 0 (h)"
    assert ConfigError("", 1, "x").under("suite").path == "suite"


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, ValueError)


def test_did_you_mean() -> None:
    assert did_you_mean("mlpp", ["mlp", "dueling"]) == "mlp"
    assert did_you_mean("qqqq", ["mlp", "dueling"]) is None
    assert did_you_mean("x", []) is None


def test_missing_extra_names_the_install_command() -> None:
    err = MissingExtraError("highway/merge", "highway")
    assert isinstance(err, ImportError)
    assert err.extra == "highway"
    assert "pip install 'bellwether[highway]'" in str(err)
