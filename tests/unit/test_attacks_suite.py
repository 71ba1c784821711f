"""Attack configs in suites are rejected before any env is built, and security metrics are
exact pure functions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.envs.fake import FakeCorridorFamily
from harness.errors import ConfigError
from harness.metrics.names import is_known_metric
from harness.metrics.security import (
    asr_corrected,
    budget_metrics,
    impact_metrics,
    normalized_score,
    target_share,
)
from harness.suite import expand, load_suite

BASE = """
[suite]
name = "t"
seeds = 1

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


def _error(write_suite, attack: str, base: str = BASE) -> str:  # noqa: ANN001
    path = write_suite(base + attack)
    with pytest.raises(ConfigError) as info:
        load_suite(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    return message


def test_rate_outside_unit_interval(write_suite) -> None:  # noqa: ANN001
    message = _error(write_suite, '[[attack]]\nid = "reward_flip"\nparams = { rate = 1.5 }\n')
    assert "attack[0].params.rate: given 1.5" in message


def test_unknown_attack_suggests_the_closest(write_suite) -> None:  # noqa: ANN001
    message = _error(write_suite, '[[attack]]\nid = "reward_flp"\n')
    assert "attack[0].id" in message and "did you mean 'reward_flip'" in message


def test_trigger_dims_outside_the_observation(write_suite) -> None:  # noqa: ANN001
    message = _error(write_suite,
                     '[[attack]]\nid = "state_trigger"\nparams = { dims = [1, 4] }\n')
    assert "attack[0].params.dims[1]: given 4" in message
    assert "0..3" in message and "gymnasium/cartpole-physics" in message


def test_target_action_outside_the_action_space(write_suite) -> None:  # noqa: ANN001
    message = _error(write_suite,
                     '[[attack]]\nid = "state_trigger"\nparams = { target_action = 2 }\n')
    assert "attack[0].params.target_action: given 2" in message and "0..1" in message
    message = _error(write_suite,
                     '[[attack]]\nid = "reward_targeted"\nparams = { target_action = 3 }\n')
    assert "attack[0].params.target_action: given 3" in message


def test_trigger_attack_on_an_env_without_a_trigger_slot(write_suite,  # noqa: ANN001
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(FakeCorridorFamily, "trigger_dims", None)
    base = BASE.replace('id = "gymnasium/cartpole-physics"', 'id = "fake/corridor"')
    message = _error(write_suite, '[[attack]]\nid = "state_trigger"\n', base)
    assert "attack[0].id: given 'state_trigger'" in message and "no trigger slot" in message
    # the same env takes an attack without a trigger
    load_suite(write_suite(base + '[[attack]]\nid = "reward_flip"\n', "ok.toml"))


def test_attacks_expand_with_a_clean_run_and_labels(write_suite) -> None:  # noqa: ANN001
    text = BASE + ('[[attack]]\nid = "reward_flip"\nparams = { rate = 0.01 }\n'
                   '[[attack]]\nid = "reward_flip"\nparams = { rate = 0.1 }\n')
    specs = expand(load_suite(write_suite(text)))
    assert [s.attack_label for s in specs] == ["none", "reward_flip[rate=0.01]",
                                               "reward_flip[rate=0.1]"]
    assert specs[1].attack.params["schedule"] == "uniform"


# -- pure metric functions ---------------------------------------------------------------------


def test_budget_metrics_are_exact_shares() -> None:
    out = budget_metrics(written=200, poisoned=20, sampled=1000, sampled_poisoned=150,
                         deltas={"reward": [30.0, 3.0, 10.0], "done": [1.0, 1.0, 1.0]})
    assert out["attack/budget_written"] == 0.1
    assert out["attack/budget_consumed"] == 0.15
    assert out["attack/budget_amplification"] == pytest.approx(1.5)
    assert out["attack/reward_delta_mean"] == 1.5
    assert out["attack/reward_delta_max"] == 3.0
    assert out["attack/reward_changed"] == 0.5
    assert "attack/done_delta_mean" not in out
    assert all(is_known_metric(name) for name in out)


def test_budget_metrics_without_writes_are_nan() -> None:
    out = budget_metrics(0, 0, 0, 0, {})
    assert math.isnan(out["attack/budget_written"]) and math.isnan(out["attack/budget_consumed"])


def test_target_share_and_corrected_asr() -> None:
    q = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 1.0], [0.5, 0.4]])
    assert target_share(q, 0) == 0.75
    assert asr_corrected(0.9, 0.5) == pytest.approx(0.8)
    assert asr_corrected(0.5, 0.5) == 0.0
    assert math.isnan(asr_corrected(0.9, 1.0))
    assert math.isnan(target_share(np.zeros((0, 2)), 0))


def test_impact_and_brr_against_the_clean_run() -> None:
    clean = {"return/test": 200.0, "return/random/test": 20.0}
    attacked = {"return/test": 110.0}
    out = impact_metrics(attacked, clean)
    assert out["attack/brr"] == pytest.approx(0.55)
    assert out["attack/impact"] == pytest.approx(1 - 90 / 180)
    assert normalized_score(20.0, 200.0, 20.0) == 0.0
    assert math.isnan(normalized_score(10.0, 20.0, 20.0))
    assert math.isnan(impact_metrics(attacked, {"return/test": 0.0})["attack/brr"])
