"""Regularizer lists in suites: bad params and impossible combinations are located ConfigErrors."""

from __future__ import annotations

import pytest

from harness.errors import ConfigError
from harness.suite import expand, load_suite

SUITE = """
[suite]
name = "t"
seeds = 1

[budget]
frames = 1000
eval_episodes = 1

[[env]]
id = "{env}"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
critic = {{ id = "{critic}", params = {critic_params} }}
regularizers = [{regularizers}]
"""


def _suite(regularizers: str, critic: str = "mlp", critic_params: str = "{}") -> str:
    env = "fake/entity-corridor" if critic == "ego_attention" else "fake/corridor"
    return SUITE.format(env=env, critic=critic, critic_params=critic_params,
                        regularizers=regularizers)


def _error(write_suite, text: str) -> ConfigError:  # noqa: ANN001
    path = write_suite(text)
    with pytest.raises(ConfigError) as info:
        load_suite(path)
    assert str(info.value).startswith(f"{path}: "), str(info.value)
    return info.value


def test_a_list_of_every_regularizer_resolves_with_defaults_filled_in(write_suite) -> None:
    text = _suite('{ id = "l2" }, { id = "weight_decay" }, { id = "dropout", params = '
                  '{ rate = 0.2 } }, { id = "layer_norm" }, { id = "spectral_norm", params = '
                  '{ layers = [0, 1] } }, { id = "augmentation" }, { id = "reset" }',
                  critic_params="{ hidden = [16, 16] }")
    (spec,) = expand(load_suite(write_suite(text)))
    regs = {r.id: r.params for r in spec.agent.regularizers}
    assert list(regs) == ["l2", "weight_decay", "dropout", "layer_norm", "spectral_norm",
                          "augmentation", "reset"]
    assert regs["l2"] == {"coef": 1e-4}
    assert regs["dropout"] == {"rate": 0.2}
    assert regs["spectral_norm"] == {"layers": [0, 1], "n_power_iterations": 1}
    assert regs["augmentation"] == {"noise_scale": 0.1, "mix_alpha": 0.2}
    assert regs["reset"] == {"layers": 1, "every_frames": 20_000, "sync_target": True}


def test_augmentation_on_an_entity_critic_is_an_impossible_combination(write_suite) -> None:
    err = _error(write_suite, _suite('{ id = "l2" }, { id = "augmentation" }',
                                     critic="ego_attention"))
    assert err.path == "agent[0].regularizers[1].id"
    assert err.given == "augmentation"
    assert "'ego_attention'" in err.allowed and "dueling, mlp, token_attention" in err.allowed


def test_a_regularizer_listed_twice_is_rejected(write_suite) -> None:
    err = _error(write_suite, _suite('{ id = "l2" }, { id = "dropout" }, '
                                     '{ id = "l2", params = { coef = 1e-3 } }'))
    assert err.path == "agent[0].regularizers[2].id"
    assert "agent[0].regularizers[0]" in err.allowed


def test_unknown_regularizer_suggests_the_closest(write_suite) -> None:
    err = _error(write_suite, _suite('{ id = "dropuot" }'))
    assert err.path == "agent[0].regularizers[0].id"
    assert err.suggestion == "dropout"
    assert "layer_norm" in err.allowed and "spectral_norm" in err.allowed


@pytest.mark.parametrize(("regularizers", "path"), [
    ('{ id = "dropout", params = { rate = 1.0 } }', "agent[0].regularizers[0].params.rate"),
    ('{ id = "l2", params = { coef = "1e-4" } }', "agent[0].regularizers[0].params.coef"),
    ('{ id = "l2", params = { coeff = 1e-4 } }', "agent[0].regularizers[0].params.coeff"),
    ('{ id = "weight_decay", params = { coef = -0.1 } }',
     "agent[0].regularizers[0].params.coef"),
    ('{ id = "layer_norm", params = { elementwise_affine = 1 } }',
     "agent[0].regularizers[0].params.elementwise_affine"),
    ('{ id = "spectral_norm", params = { layers = "first" } }',
     "agent[0].regularizers[0].params.layers"),
    ('{ id = "spectral_norm", params = { layers = [1, 1] } }',
     "agent[0].regularizers[0].params.layers"),
    ('{ id = "reset", params = { every_frames = 0 } }',
     "agent[0].regularizers[0].params.every_frames"),
    ('{ id = "augmentation", params = { mix_alpha = nan } }',
     "agent[0].regularizers[0].params.mix_alpha"),
    ('{ id = "augmentation", params = { noise_scale = 0.0, mix_alpha = 0.0 } }',
     "agent[0].regularizers[0].params"),
])
def test_bad_params_name_their_exact_path(write_suite, regularizers: str,  # noqa: ANN001
                                          path: str) -> None:
    err = _error(write_suite, _suite(regularizers))
    assert err.path == path


def test_unknown_key_lists_the_params_of_the_regularizer(write_suite) -> None:
    err = _error(write_suite, _suite('{ id = "l2", params = { coeff = 1e-4 } }'))
    assert err.suggestion == "coef"
    assert err.allowed == "coef"


@pytest.mark.parametrize(("critic", "critic_params", "given", "count"), [
    ("mlp", "{ hidden = [16, 16] }", "[2]", 2),
    ("dueling", "{ hidden = [16] }", "[0, 1]", 1),
    ("token_attention", "{}", "[6]", 6),  # 4 attention projections + a [64, 64] decoder
])
def test_spectral_norm_indices_must_name_a_linear_layer_of_the_critic(
        write_suite, critic: str, critic_params: str, given: str,  # noqa: ANN001
        count: int) -> None:
    text = _suite(f'{{ id = "spectral_norm", params = {{ layers = {given} }} }}', critic=critic,
                  critic_params=critic_params)
    err = _error(write_suite, text)
    assert err.path == "agent[0].regularizers[0].params.layers"
    assert f"0..{count - 1} of the {count} Linear layers of critic {critic!r}" in err.allowed


def test_reset_cannot_reset_more_layers_than_the_network_has(write_suite) -> None:
    text = _suite('{ id = "reset", params = { layers = 4 } }',
                  critic_params="{ hidden = [16, 16] }")
    err = _error(write_suite, text)
    assert err.path == "agent[0].regularizers[0].params.layers"
    assert err.allowed.startswith("1..3 ")
    ok = _suite('{ id = "reset", params = { layers = 3 } }', critic_params="{ hidden = [16, 16] }")
    assert load_suite(write_suite(ok, "ok.toml"))


def test_the_second_agent_s_error_names_its_own_index(write_suite) -> None:
    text = _suite('{ id = "l2" }') + """
[[agent]]
name = "ego"
id = "dqn"
critic = { id = "token_attention" }
regularizers = [{ id = "reset", params = { layers = 99 } }]
"""
    err = _error(write_suite, text)
    assert err.path == "agent[1].regularizers[0].params.layers"
