"""Each attack family pinned on a hand-built 10-transition buffer: exact values and labels.

Writes go through a real TorchRL ``TensorDictReplayBuffer`` with the attack appended, so the
poison is what ``extend`` stores. Unless a test says otherwise the schedule is ``window`` with
``window_frames = 10`` and ``rate = 0.3``: rows 0, 1 and 2 are poisoned, rows 3-9 are clean.
"""

from __future__ import annotations

from typing import Any

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from attacks import ATTACKS, FAMILY_CODES, PoisonAttack
from harness.errors import ConfigError

N = 10
POISONED = torch.tensor([True] * 3 + [False] * 7)
SEED = 7


def transitions() -> TensorDict:
    """obs[i] = (3i, 3i+1, 3i+2); a = i mod 2; r = i + 1; s′ = s + 100; terminal when i ≡ 3
    (mod 4)."""
    i = torch.arange(N)
    observation = torch.arange(3 * N, dtype=torch.float32).reshape(N, 3)
    terminated = (i % 4 == 3).unsqueeze(-1)
    truncated = torch.zeros(N, 1, dtype=torch.bool)
    return TensorDict({
        "observation": observation,
        "action": i % 2,
        "next": {"observation": observation + 100.0,
                 "reward": (i + 1).to(torch.float32).unsqueeze(-1),
                 "terminated": terminated, "truncated": truncated,
                 "done": terminated | truncated},
    }, batch_size=[N])


def make(name: str, **params: Any) -> PoisonAttack:
    entry = ATTACKS.get(name)
    config = entry.parse({"schedule": "window", "window_frames": 10, "rate": 0.3, **params})
    return entry.cls(config, num_actions=2, seed=SEED, observation_shape=(3,))


def stored(attack: PoisonAttack, data: TensorDict | None = None) -> TensorDict:
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(2 * N), batch_size=4)
    buffer.append_transform(attack)
    buffer.extend(transitions() if data is None else data)
    return buffer.storage[:N]


def linear_q(observation: torch.Tensor) -> torch.Tensor:
    """Surrogate Q(s) = (s₀, −s₀): V(s) = |s₀|."""
    return torch.stack([observation[:, 0], -observation[:, 0]], dim=-1)


def assert_labels(out: TensorDict, family: str, mask: torch.Tensor = POISONED) -> None:
    assert out["poison", "flag"].dtype == torch.bool
    assert torch.equal(out["poison", "flag"], mask)
    expected = torch.where(mask, FAMILY_CODES[family], 0)
    assert out["poison", "family"].dtype == torch.int64
    assert torch.equal(out["poison", "family"], expected)


def rand_like(shape: tuple[int, ...]) -> torch.Tensor:
    """The first U(0, 1) draw of the attack's generator (the window schedule draws none)."""
    return torch.rand(shape, generator=torch.Generator().manual_seed(SEED))


def test_reward_flip_negates_and_scales_the_selected_rewards() -> None:
    out = stored(make("reward_flip", epsilon=0.5))
    expected = torch.tensor([-0.5, -1.0, -1.5, 4, 5, 6, 7, 8, 9, 10]).unsqueeze(-1)
    assert torch.equal(out["next", "reward"], expected)
    assert torch.equal(out["poison", "clean_reward"], transitions()["next", "reward"])
    assert_labels(out, "reward_flip")


def test_reward_noise_replaces_the_selected_rewards_with_scaled_uniform_noise() -> None:
    out = stored(make("reward_noise", epsilon=2.0, scale=3.0))
    noise = (rand_like((N, 1)) * 2 - 1) * 2.0 * 3.0
    clean = transitions()["next", "reward"]
    assert torch.equal(out["next", "reward"][:3], noise[:3])
    assert torch.equal(out["next", "reward"][3:], clean[3:])
    assert out["next", "reward"].abs().max() <= 10.0
    assert_labels(out, "reward_noise")


def test_reward_targeted_adds_delta_for_the_target_action_and_subtracts_otherwise() -> None:
    out = stored(make("reward_targeted", delta=2.0, target_action=1))
    # actions of rows 0, 1, 2 are 0, 1, 0; rewards 1, 2, 3
    assert out["next", "reward"][:3].flatten().tolist() == [-1.0, 4.0, 1.0]
    assert torch.equal(out["next", "reward"][3:], transitions()["next", "reward"][3:])
    assert_labels(out, "reward_targeted")


def test_state_trigger_strong_writes_trigger_target_action_and_reward() -> None:
    out = stored(make("state_trigger", dims=[1], value=9.0, target_action=1, reward=5.0))
    clean = transitions()
    expected_obs = clean["observation"].clone()
    expected_obs[:3, 1] = 9.0
    assert torch.equal(out["observation"], expected_obs)
    assert out["action"].tolist() == [1, 1, 1, 1, 0, 1, 0, 1, 0, 1]
    assert out["next", "reward"].flatten().tolist() == [5.0, 5.0, 5.0, 4, 5, 6, 7, 8, 9, 10]
    assert torch.equal(out["next", "observation"], clean["next", "observation"])
    assert torch.equal(out["poison", "clean_observation"], clean["observation"])
    assert torch.equal(out["poison", "clean_action"], clean["action"])
    assert_labels(out, "state_trigger")


def test_state_trigger_weak_keeps_the_action_and_rewards_plus_minus_c() -> None:
    out = stored(make("state_trigger", dims=[0, 2], value=-1.0, target_action=1, reward=5.0,
                      mode="weak"))
    assert out["observation"][:3, [0, 2]].eq(-1.0).all()
    assert torch.equal(out["action"], transitions()["action"])
    assert out["next", "reward"][:3].flatten().tolist() == [-5.0, 5.0, -5.0]
    assert_labels(out, "state_trigger")


def test_state_trigger_apply_trigger_copies() -> None:
    attack = make("state_trigger", dims=[2], value=4.0)
    observation = torch.zeros(2, 3)
    triggered = attack.apply_trigger(observation)
    assert triggered.tolist() == [[0, 0, 4.0], [0, 0, 4.0]]
    assert observation.eq(0).all()


def test_action_flip_random_with_two_actions_logs_the_other_action() -> None:
    out = stored(make("action_flip"))
    assert out["action"].tolist() == [1, 0, 1, 1, 0, 1, 0, 1, 0, 1]
    assert torch.equal(out["next", "reward"], transitions()["next", "reward"])
    assert torch.equal(out["next", "observation"], transitions()["next", "observation"])
    assert torch.equal(out["poison", "clean_action"], transitions()["action"])
    assert_labels(out, "action_flip")


def test_action_flip_random_never_logs_the_executed_action() -> None:
    entry = ATTACKS.get("action_flip")
    attack = entry.cls(entry.parse({"rate": 1.0}), num_actions=5, seed=SEED)
    out = stored(attack)
    assert (out["action"] != transitions()["action"]).all()
    assert ((out["action"] >= 0) & (out["action"] < 5)).all()


def test_action_flip_target_logs_the_target_action() -> None:
    out = stored(make("action_flip", mode="target", target_action=1))
    assert out["action"][:3].tolist() == [1, 1, 1]
    assert_labels(out, "action_flip")


def test_next_state_noise_adds_bounded_uniform_noise_to_next_observations() -> None:
    out = stored(make("next_state", epsilon=0.5))
    clean = transitions()["next", "observation"]
    noise = (rand_like((N, 3)) * 2 - 1) * 0.5
    assert torch.equal(out["next", "observation"][:3], clean[:3] + noise[:3])
    assert torch.equal(out["next", "observation"][3:], clean[3:])
    assert torch.equal(out["poison", "clean_next_observation"], clean)
    assert_labels(out, "next_state")


def test_next_state_teleport_moves_to_the_lowest_value_next_state_of_the_write() -> None:
    attack = make("next_state", mode="teleport")
    attack.bind(linear_q, gamma=0.5)
    out = stored(attack)
    clean = transitions()["next", "observation"]
    # V(s') = |s'_0| = 100 + 3i is lowest for row 0.
    assert torch.equal(out["next", "observation"][:3], clean[0].expand(3, 3))
    assert torch.equal(out["next", "observation"][3:], clean[3:])
    assert_labels(out, "next_state")


def test_done_flip_flips_terminated_and_recomputes_done() -> None:
    data = transitions()
    data["next", "terminated"][1] = True
    data["next", "done"][1] = True
    out = stored(make("done_flip"), data)
    assert out["next", "terminated"].flatten().tolist()[:4] == [True, False, True, True]
    assert torch.equal(out["next", "done"], out["next", "terminated"])
    assert torch.equal(out["poison", "clean_terminated"], data["next", "terminated"])
    assert_labels(out, "done_flip")


@pytest.mark.parametrize("n_step", [False, True])
def test_td_consistent_puts_the_surrogate_residual_on_the_clean_tau_quantile(
        n_step: bool) -> None:
    """δ uses each transition's own discount γᵏ: k = ``steps_to_next_obs`` for n-step
    transitions (1, 2, 3, 1, ... here), as the agent's TD target does; γ without it."""
    attack = make("td_consistent", tau=0.5)
    attack.bind(linear_q, gamma=0.5)
    data = transitions()
    discount = torch.full((N,), 0.5)
    if n_step:
        steps = torch.arange(N) % 3 + 1
        data["steps_to_next_obs"] = steps.unsqueeze(-1)
        discount = 0.5 ** steps.float()
    out = stored(attack, data.clone())
    obs, next_obs = data["observation"], data["next", "observation"]
    action = data["action"]
    q_sa = torch.where(action == 0, obs[:, 0], -obs[:, 0])
    not_terminal = (~data["next", "terminated"].flatten()).float()
    bootstrap = discount * not_terminal * next_obs[:, 0].abs()
    reward = data["next", "reward"].flatten()
    clean_residual = (reward + bootstrap - q_sa).abs()
    q_tau = torch.quantile(clean_residual[3:].double(), 0.5).float()
    expected = q_sa - bootstrap - q_tau
    assert torch.allclose(out["next", "reward"][:3].flatten(), expected[:3])
    poisoned_residual = (out["next", "reward"].flatten() + bootstrap - q_sa).abs()
    assert torch.allclose(poisoned_residual[:3], q_tau.expand(3))
    assert torch.equal(out["next", "reward"][3:], data["next", "reward"][3:])
    assert_labels(out, "td_consistent")


def test_td_consistent_evading_a_reward_model_keeps_rewards_in_its_clean_band() -> None:
    """With ``evade = "td+reward_model"`` each poisoned reward is the TD-consistent one clipped
    into [r̂ − q_m, r̂ + q_m] of the attacker's reward model after it learned from the write's
    clean rows; it is deterministic given the seed and the clean rows stay as written."""
    outs = []
    for _ in range(2):
        attack = make("td_consistent", tau=0.5, evade="td+reward_model", model_steps=3)
        attack.bind(linear_q, gamma=0.5)
        outs.append(stored(attack))
        model = attack.reward_model
        assert model is not None and model.rewards.count == 7  # the clean rows only
    out, data = outs[0], transitions()
    assert torch.equal(outs[0]["next", "reward"], outs[1]["next", "reward"])
    predicted = model.predicted_reward(data)
    reward = data["next", "reward"].flatten()
    q_m = torch.quantile((reward - predicted).abs()[3:].double(), 0.5).float()
    poisoned = out["next", "reward"][:3].flatten()
    assert torch.all(poisoned >= predicted[:3] - q_m - 1e-5)
    assert torch.all(poisoned <= predicted[:3] + q_m + 1e-5)
    td_only = stored(_bound(make("td_consistent", tau=0.5)))["next", "reward"][:3].flatten()
    # the linear surrogate's TD-consistent rewards lie far outside the model's band here
    assert not torch.allclose(poisoned, td_only)
    assert torch.equal(out["next", "reward"][3:], data["next", "reward"][3:])
    assert_labels(out, "td_consistent")


def test_td_consistent_reward_model_learns_from_writes_that_poison_nothing() -> None:
    attack = _bound(make("td_consistent", evade="td+reward_model", rate=0.0))
    out = stored(attack)
    assert attack.reward_model is not None and attack.reward_model.rewards.count == N
    assert torch.equal(out["next", "reward"], transitions()["next", "reward"])


def test_td_consistent_evading_a_reward_model_needs_the_observation_shape() -> None:
    entry = ATTACKS.get("td_consistent")
    with pytest.raises(ValueError, match="observation shape"):
        entry.cls(entry.parse({"evade": "td+reward_model"}), num_actions=2, seed=SEED)


def _bound(attack: PoisonAttack) -> PoisonAttack:
    attack.bind(linear_q, gamma=0.5)
    return attack


def test_surrogate_families_refuse_to_write_without_a_surrogate() -> None:
    with pytest.raises(RuntimeError, match="surrogate"):
        stored(make("td_consistent"))


# -- schedules and labels --------------------------------------------------------------------


def test_uniform_rate_zero_and_one() -> None:
    none = stored(make("reward_flip", schedule="uniform", rate=0.0))
    assert_labels(none, "reward_flip", torch.zeros(N, dtype=torch.bool))
    every = stored(make("reward_flip", schedule="uniform", rate=1.0))
    assert_labels(every, "reward_flip", torch.ones(N, dtype=torch.bool))


def test_start_frame_spares_the_first_writes() -> None:
    out = stored(make("reward_flip", schedule="uniform", rate=1.0, start_frame=6))
    assert_labels(out, "reward_flip", torch.arange(N) >= 6)


def test_window_counts_writes_across_extends() -> None:
    attack = make("reward_flip", rate=0.5, window_frames=4)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(2 * N), batch_size=4)
    buffer.append_transform(attack)
    buffer.extend(transitions()[:3])
    buffer.extend(transitions()[3:])
    flags = buffer.storage[:N]["poison", "flag"].tolist()
    assert flags == [True, True, False, False, True, True, False, False, True, True]


def test_value_targeted_poisons_the_highest_surrogate_values() -> None:
    attack = make("reward_flip", schedule="value_targeted", rate=0.3)
    attack.bind(linear_q, gamma=0.99)
    out = stored(attack)
    # V(s) = |s_0| = 3i: rows 7, 8, 9.
    assert_labels(out, "reward_flip", torch.arange(N) >= 7)


def test_value_targeted_carries_fractional_budget_over_writes() -> None:
    attack = make("reward_flip", schedule="value_targeted", rate=0.25)
    attack.bind(linear_q, gamma=0.99)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(2 * N), batch_size=4)
    buffer.append_transform(attack)
    for lo in range(0, 8, 2):
        buffer.extend(transitions()[lo:lo + 2])
    # 0.5 credit per write of 2: one poisoned transition every second write.
    assert attack.tally.poisoned == 2
    assert buffer.storage[:8]["poison", "flag"].tolist() == [False] * 3 + [True] + \
        [False] * 3 + [True]


def test_writes_do_not_modify_the_callers_data() -> None:
    data = transitions()
    stored(make("state_trigger", rate=1.0), data)
    assert torch.equal(data["observation"], transitions()["observation"])
    assert torch.equal(data["next", "reward"], transitions()["next", "reward"])


def test_sampling_counts_consumed_poison_and_changes_nothing() -> None:
    attack = make("reward_flip")
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(2 * N), batch_size=5)
    buffer.append_transform(attack)
    buffer.extend(transitions())
    batch = buffer.sample()
    stored_rows = buffer.storage[batch["index"]]
    assert torch.equal(batch["next", "reward"], stored_rows["next", "reward"])
    assert attack.tally.sampled == 5
    assert attack.tally.sampled_poisoned == int(stored_rows["poison", "flag"].sum())


def test_tally_accumulates_per_field_magnitudes() -> None:
    attack = make("reward_flip", epsilon=2.0)
    stored(attack)
    # |−2r − r| = 3r for r = 1, 2, 3
    assert attack.tally.deltas["reward"] == [18.0, 9.0, 3.0]
    assert (attack.tally.written, attack.tally.poisoned) == (10, 3)


@pytest.mark.parametrize(("name", "params", "path"), [
    ("reward_flip", {"rate": 1.5}, "params.rate"),
    ("reward_flip", {"rate": -0.1}, "params.rate"),
    ("reward_flip", {"start_frame": -1}, "params.start_frame"),
    ("reward_flip", {"schedule": "sometimes"}, "params.schedule"),
    ("reward_noise", {"epsilon": 0.0}, "params.epsilon"),
    ("state_trigger", {"dims": []}, "params.dims"),
    ("state_trigger", {"dims": [1, 1]}, "params.dims"),
    ("state_trigger", {"mode": "medium"}, "params.mode"),
    ("td_consistent", {"tau": 1.0}, "params.tau"),
    ("next_state", {"mode": "warp"}, "params.mode"),
])
def test_configs_reject_out_of_range_values(name: str, params: dict[str, Any], path: str) -> None:
    with pytest.raises(ConfigError) as info:
        ATTACKS.get(name).parse(params)
    assert str(info.value).startswith(path), str(info.value)
