"""Suite files that are not plain TOML text, and pydantic's errors as the user's locations."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from harness.errors import ConfigError
from harness.suite import LABEL_MAX, LABEL_PATTERN, MAX_NESTING, SEEDS_ALLOWED, load_suite

BASE = """
[suite]
name = "t"
seeds = 2

[budget]
frames = 1000
eval_episodes = 1

[[env]]
id = "gymnasium/cartpole-physics"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
"""


def _error_bytes(tmp_path: Path, data: bytes) -> str:
    path = tmp_path / "suite.toml"
    path.write_bytes(data)
    with pytest.raises(ConfigError) as info:
        load_suite(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    return message


def _error(tmp_path: Path, text: str) -> str:
    return _error_bytes(tmp_path, text.encode())


def test_a_file_that_is_not_utf8_names_the_byte_and_its_line(tmp_path: Path) -> None:
    message = _error_bytes(tmp_path, BASE.encode().replace(b'name = "t"', b'name = "t\xff"'))
    assert "byte 0xff at line 3, column 10" in message
    assert "allowed: a UTF-8 text file (TOML)" in message


def test_binary_garbage_is_a_config_error(tmp_path: Path) -> None:
    message = _error_bytes(tmp_path, bytes(range(128, 256)) * 4)
    assert "not UTF-8" in message


def test_a_utf8_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + BASE.encode())
    assert load_suite(path).name == "t"


def test_two_thousand_nested_arrays_are_refused_without_recursing(tmp_path: Path) -> None:
    message = _error(tmp_path, BASE + "\n[suite.extra]\nx = " + "[" * 2000 + "]" * 2000 + "\n")
    assert f"nested at most {MAX_NESTING} deep" in message


def test_nesting_below_the_parser_limit_is_located(tmp_path: Path) -> None:
    deep = "[" * (MAX_NESTING + 5) + "1" + "]" * (MAX_NESTING + 5)
    message = _error(tmp_path, BASE.replace('id = "dqn"', f'id = "dqn"\nparams = {{ x = {deep} }}'))
    assert ": agent[0].params.x[0]" in message
    assert f"values nested more than {MAX_NESTING} deep" in message


@pytest.mark.parametrize("seeds", ["0", "1001", "-1", "[]", "[0, 0]", "[-1]", '"two"', "1.5"])
def test_bad_seeds_say_what_is_allowed(tmp_path: Path, seeds: str) -> None:
    message = _error(tmp_path, BASE.replace("seeds = 2", f"seeds = {seeds}"))
    assert ": suite.seeds: given " in message
    assert message.endswith(f"allowed: {SEEDS_ALLOWED}")
    assert SEEDS_ALLOWED == ("an integer from 1 to 1000, or a list of distinct non-negative "
                             "integers")


@pytest.mark.parametrize("seeds, expected", [("1", [0]), ("1000", list(range(1000))),
                                             ("[0, 7]", [0, 7])])
def test_seed_bounds_are_the_ones_the_message_names(tmp_path: Path, seeds: str,
                                                    expected: list[int]) -> None:
    path = tmp_path / "suite.toml"
    path.write_text(BASE.replace("seeds = 2", f"seeds = {seeds}"))
    assert load_suite(path).seeds == expected


@pytest.mark.parametrize("value, where, allowed", [
    ("0", "env[0].train_levels", "greater than 0"),
    ("[0]", "env[0].train_levels[0]", "greater than 0"),
    ('"x"', "env[0].train_levels", "a valid integer, or a valid list"),
])
def test_a_union_error_shows_the_users_path(tmp_path: Path, value: str, where: str,
                                            allowed: str) -> None:
    message = _error(tmp_path, BASE.replace("train_levels = 2", f"train_levels = {value}"))
    assert f": {where}: given " in message
    assert allowed in message
    assert "constrained" not in message and "[key]" not in message


def test_a_misspelled_key_is_named_before_the_key_it_leaves_missing(tmp_path: Path) -> None:
    message = _error(tmp_path, BASE.replace("frames = 1000", "frmes = 1000"))
    assert ": budget.frmes: given unknown key 'frmes'" in message
    assert "did you mean 'frames'?" in message
    assert "required" not in message


@pytest.mark.parametrize("text, where, suggestion", [
    ("tiers = { smok = { frames = 3000 } }", "budget.tiers.smok", "smoke"),
    ('\n[[expect]]\nmetric = "success/train"\nmin = 0.5\nwhere = { agnt = "dqn" }',
     "expect[0].where.agnt", "agent"),
])
def test_an_unknown_dict_key_is_named_with_the_keys_allowed(tmp_path: Path, text: str,
                                                            where: str, suggestion: str) -> None:
    suite = BASE.replace("eval_episodes = 1", f"eval_episodes = 1\n{text}") if text.startswith(
        "tiers") else BASE + text
    message = _error(tmp_path, suite)
    assert f": {where}: given unknown key " in message
    assert f"did you mean {suggestion!r}?" in message
    assert "[key]" not in message



def _corridor(extra: str = "") -> str:
    from conftest import TINY_SUITE

    return TINY_SUITE + extra


def _env(params: str, extra: str = "") -> str:
    return f"""
[[env]]
id = "fake/faulty"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ {params} }}
{extra}"""


def test_labels_built_from_parameter_values_follow_the_label_rule(tmp_path: Path) -> None:
    path = tmp_path / "suite.toml"
    path.write_text(_corridor(_env("min_length = 3") + _env("min_length = 4")))
    labels = [e.label for e in load_suite(path).envs]
    assert labels[1:] == ["fake/faulty[min_length=3]", "fake/faulty[min_length=4]"]
    assert all(re.fullmatch(LABEL_PATTERN, label.split("/")[-1]) for label in labels)


@pytest.mark.parametrize("value", ["=cmd|' /C calc'!A0", "a\\nb", "<b>x</b>", "a:b"])
def test_a_label_built_from_a_value_outside_the_rule_asks_for_a_name(tmp_path: Path,
                                                                     value: str) -> None:
    message = _error(tmp_path, _corridor(_env('tally_dir = "t"') + _env(f'tally_dir = "{value}"')))
    assert ": env[2].name: given nothing (the built label would be " in message
    assert "fake/faulty[tally_dir=" in message
    assert f"allowed: a name of 1 to {LABEL_MAX} characters" in message
    path = tmp_path / "named.toml"
    path.write_text(_corridor(_env('tally_dir = "t"') + _env(f'tally_dir = "{value}"',
                                                           'name = "faulty-b"')))
    assert [e.label for e in load_suite(path).envs][1:] == ["fake/faulty[tally_dir=t]",
                                                          "faulty-b"]


def test_a_built_label_longer_than_the_rule_asks_for_a_name(tmp_path: Path) -> None:
    long = "t" * (LABEL_MAX - len("fake/faulty[tally_dir=]") + 1)
    message = _error(tmp_path, _corridor(_env('tally_dir = "t"') + _env(f'tally_dir = "{long}"')))
    assert ": env[2].name: given nothing (the built label would be " in message
    assert f"1 to {LABEL_MAX} characters" in message


def test_a_sweep_label_longer_than_the_rule_asks_for_a_shorter_name(tmp_path: Path) -> None:
    name = "n" * (LABEL_MAX - 4)
    message = _error(tmp_path, _corridor().replace(
        "train_levels = 2", f"train_levels = [1, 2]\nname = \"{name}\""))
    assert ": env[0].name: given nothing (the built label would be " in message
