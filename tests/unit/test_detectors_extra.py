"""Exact answers of the pure parts of td_history, ensemble, model_consistency and state_anomaly.

Everything here runs on hand-made tensors and stub agents (no training); the detectors on a
trained DQN are covered by tests/contract/test_detectors.py and
tests/learnability/test_detectors_detect.py.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import pytest
import torch
from tensordict import TensorDict

from harness.detectors import (
    EnsembleMLP,
    ModelConsistencyDetector,
    RunningMoments,
    TDHistoryDetector,
    bootstrap_mask,
    combine_parts,
    ema_update,
    mahalanobis_sq,
    robust_location_scatter,
    shrunk_covariance,
    td_target,
)
from harness.detectors.base import FEATURES_KEY, TARGET_KEY
from harness.detectors.online import RESIDUAL_KEY, TransitionMonitor
from harness.registry import DETECTORS, load_builtin_components

load_builtin_components()


# -- td_history ------------------------------------------------------------------------------


def test_ema_update_is_the_exponential_average_and_starts_unobserved_slots() -> None:
    history = torch.tensor([1.0, float("nan"), 4.0])
    value = torch.tensor([3.0, 2.0, 0.0])
    torch.testing.assert_close(ema_update(history, value, 0.25),
                               torch.tensor([1.5, 2.0, 3.0]))
    torch.testing.assert_close(ema_update(history, value, 1.0), value)


class ResidualAgent:
    """A stub agent whose |δ| of a transition is its ``"x"`` field (and that counts calls)."""

    def __init__(self, capacity: int) -> None:
        self.config = SimpleNamespace(buffer_size=capacity)
        self.calls = 0

    def bellman_residuals(self, batch: TensorDict) -> torch.Tensor:
        self.calls += 1
        return batch.get("x").to(torch.float32)


def _transitions(x: list[float], slots: list[int], action: list[int] | None = None
                 ) -> TensorDict:
    return TensorDict({"x": torch.tensor(x), "index": torch.tensor(slots),
                       "action": torch.tensor(action or [0] * len(x))}, batch_size=[len(x)])


def test_td_history_follows_each_slot_and_restarts_an_overwritten_one() -> None:
    entry = DETECTORS.get("td_history")
    agent = ResidualAgent(capacity=3)
    detector = entry.cls(entry.parse({"ema_rate": 0.5}), agent)
    assert isinstance(detector, TDHistoryDetector)
    written = _transitions([2.0, 4.0], [0, 1])
    detector.observe_write(written, written.get("index"))
    sampled = _transitions([6.0, 8.0], [0, 1]).set(RESIDUAL_KEY, torch.tensor([6.0, 0.0]))
    detector.observe_sample(sampled)                       # |δ| from the agent's loss: 6, 0
    calls = agent.calls
    torch.testing.assert_close(detector.score(_transitions([9.0, 9.0], [0, 1])),
                               torch.tensor([4.0, 2.0]))  # (2+6)/2, (4+0)/2
    assert agent.calls == calls                             # histories, no recomputation
    # slot 2 was never observed: the current |δ|; a batch without "index" too
    unseen = TensorDict({"x": torch.tensor([7.0, 5.0])}, batch_size=[2])
    torch.testing.assert_close(detector.score(_transitions([7.0], [2])), torch.tensor([7.0]))
    torch.testing.assert_close(detector.score(unseen), torch.tensor([7.0, 5.0]))
    # the buffer wraps: slot 0 gets a new transition, whose history starts again
    rewritten = _transitions([1.0], [0])
    detector.observe_write(rewritten, rewritten.get("index"))
    torch.testing.assert_close(detector.score(_transitions([0.0, 0.0], [0, 1])),
                               torch.tensor([1.0, 2.0]))


def test_the_monitor_scores_a_write_after_the_hook_so_a_reused_slot_is_not_stale() -> None:
    entry = DETECTORS.get("td_history")
    detector = entry.cls(entry.parse({}), ResidualAgent(capacity=1))
    monitor = TransitionMonitor({"h": detector}, capacity=1)
    monitor.on_write(_transitions([5.0], [0]), torch.tensor([0]), frame=1)
    monitor.on_write(_transitions([1.0], [0]), torch.tensor([0]), frame=2)   # evicts serial 0
    pre_use = monitor.arrays()["detectors"]["h"]["pre_use"]
    torch.testing.assert_close(pre_use, torch.tensor([5.0, 1.0]))


def test_td_history_standardizes_per_action() -> None:
    entry = DETECTORS.get("td_history")
    detector = entry.cls(entry.parse({"standardize": True}), ResidualAgent(capacity=8))
    batch = TensorDict({"x": torch.tensor([1.0, 2.0, 4.0, 10.0, 20.0, 40.0]),
                        "action": torch.tensor([0, 0, 0, 1, 1, 1])}, batch_size=[6])
    # per action: median 2 (20), MAD 1 (10)
    torch.testing.assert_close(detector.score(batch),
                               torch.tensor([-1.0, 0.0, 2.0, -1.0, 0.0, 2.0]))


# -- ensemble ----------------------------------------------------------------------------------


def test_bootstrap_mask_is_a_fixed_fair_coin_per_slot_member_and_seed() -> None:
    slots = torch.arange(8_000)
    mask = bootstrap_mask(slots, 4, seed=0)
    assert mask.shape == (4, 8_000) and mask.dtype == torch.bool
    assert torch.equal(mask, bootstrap_mask(slots, 4, seed=0))
    assert torch.equal(mask[:, 123:130], bootstrap_mask(slots[123:130], 4, seed=0))
    rate = mask.float().mean(1)
    assert ((rate - 0.5).abs() < 0.025).all()                    # 4.5 σ of a fair coin
    both = (mask[0] & mask[1]).float().mean()
    assert abs(float(both) - 0.25) < 0.025                      # members independent
    assert (bootstrap_mask(slots, 4, seed=1) != mask).float().mean() > 0.45


def test_ensemble_mlp_members_are_independent_mlps_and_masks_hide_inputs() -> None:
    generator = torch.Generator().manual_seed(0)
    mask = torch.tensor([[True, True, True], [True, False, True]])
    net = EnsembleMLP(2, 3, [5], 2, generator, mask)
    x = torch.randn(7, 3, generator=torch.Generator().manual_seed(1))
    out = net(x)
    assert out.shape == (2, 7, 2)
    for k in range(2):
        w1 = net.weights[0][k] * mask[k].unsqueeze(-1)
        manual = torch.relu(x @ w1 + net.biases[0][k]) @ net.weights[1][k] + net.biases[1][k]
        torch.testing.assert_close(out[k], manual)
    shifted = x.clone()
    shifted[:, 1] += 100.0                                       # member 1 cannot see column 1
    torch.testing.assert_close(net(shifted)[1], out[1])
    assert not torch.allclose(net(shifted)[0], out[0])


# -- model_consistency -----------------------------------------------------------------------


def test_running_moments_match_the_pooled_mean_and_population_std() -> None:
    moments = RunningMoments(2)
    torch.testing.assert_close(moments.std, torch.ones(2, dtype=torch.float64))
    # 2, 4, 4, 4, 5, 5, 7, 9: mean 5, population std 2; a constant column: std 1
    data = torch.tensor([[2.0, 3.0], [4.0, 3.0], [4.0, 3.0], [4.0, 3.0], [5.0, 3.0],
                         [5.0, 3.0], [7.0, 3.0], [9.0, 3.0]])
    moments.update(data[:3])
    moments.update(data[3:])
    torch.testing.assert_close(moments.mean, torch.tensor([5.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(moments.std, torch.tensor([2.0, 1.0], dtype=torch.float64))


def test_combine_parts_sums_or_takes_the_largest() -> None:
    parts = {"reward": torch.tensor([1.0, 0.0]), "terminal": torch.tensor([0.5, 3.0])}
    torch.testing.assert_close(combine_parts(parts, "sum"), torch.tensor([1.5, 3.0]))
    torch.testing.assert_close(combine_parts(parts, "max"), torch.tensor([1.0, 3.0]))


def _constant_model_detector(parts: list[str]) -> ModelConsistencyDetector:
    """A detector (2-dim states, 2 actions, 1 member) whose models output only their last
    bias: reward 0.5, dynamics (0.0, 1.0), terminal logit 0, inverse logits (0, ln 3)."""
    agent = SimpleNamespace(num_actions=2, observation_shape=(2,),
                            config=SimpleNamespace(n_step=1))
    entry = DETECTORS.get("model_consistency")
    detector = entry.cls(entry.parse({"parts": parts, "members": 1, "hidden": [4]}), agent)
    biases = {"reward": [0.5, 0.0], "dynamics": [0.0, 1.0], "terminal": [0.0, 0.0],
              "inverse": [0.0, math.log(3.0)]}
    with torch.no_grad():
        for weight in detector.models.weights:
            weight.zero_()
        detector.models.biases[0].zero_()
        last = detector.models.biases[1]                      # [parts, 1, widest output]
        for j, part in enumerate(parts):
            last[j, 0] = torch.tensor(biases[part])[:last.shape[-1]]
    return detector


def test_model_consistency_parts_are_the_documented_surprises() -> None:
    parts = ["reward", "dynamics", "terminal", "inverse"]
    detector = _constant_model_detector(parts)
    batch = TensorDict({
        "observation": torch.tensor([[0.0, 0.0], [1.0, 1.0]]),
        "action": torch.tensor([0, 1]),
        "next": {"observation": torch.tensor([[0.0, 1.0], [3.0, 1.0]]),
                 "reward": torch.tensor([[0.5], [2.0]]),
                 "terminated": torch.tensor([[False], [True]])},
    }, batch_size=[2])
    # no write seen yet: μ = 0, σ = 1, so the targets are the raw values
    got = detector.parts(batch)
    torch.testing.assert_close(got["reward"], torch.tensor([0.0, 1.5]))
    # Δ = s′ − s = (0, 1) and (2, 0) against the prediction (0, 1)
    torch.testing.assert_close(got["dynamics"], torch.tensor([0.0, 1.5]))
    torch.testing.assert_close(got["terminal"], torch.full((2,), math.log(2.0)))
    # p(a) = softmax(0, ln 3) = (1/4, 3/4)
    torch.testing.assert_close(got["inverse"], torch.tensor([math.log(4.0),
                                                             math.log(4.0 / 3.0)]))
    total = sum(got.values())
    torch.testing.assert_close(detector.score(batch), total)
    # the running moments standardise the reward target: σ_r = 1.0 after rewards 0 and 2
    detector.observe_write(TensorDict({"observation": torch.zeros(2, 2),
                                       "next": {"observation": torch.zeros(2, 2),
                                                "reward": torch.tensor([[0.0], [2.0]])}},
                                      batch_size=[2]), torch.arange(2))
    torch.testing.assert_close(detector.parts(batch)["reward"], torch.tensor([1.0, 0.5]))


def test_model_consistency_scores_only_the_chosen_parts() -> None:
    detector = _constant_model_detector(["terminal"])
    batch = TensorDict({
        "observation": torch.zeros(1, 2), "action": torch.tensor([1]),
        "next": {"observation": torch.zeros(1, 2), "reward": torch.tensor([[9.0]]),
                 "terminated": torch.tensor([[True]])},
    }, batch_size=[1])
    assert list(detector.parts(batch)) == ["terminal"]
    torch.testing.assert_close(detector.score(batch), torch.tensor([math.log(2.0)]))


# -- state_anomaly ---------------------------------------------------------------------------


def test_shrunk_covariance_and_mahalanobis_on_a_tiny_dataset() -> None:
    x = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 4.0], [2.0, 4.0]], dtype=torch.float64)
    mean, cov = shrunk_covariance(x, 0.5)
    torch.testing.assert_close(mean, torch.tensor([1.0, 2.0], dtype=torch.float64))
    # Σ = diag(1, 4), tr Σ / p = 2.5: Σ_λ = ½Σ + ½·2.5·I
    torch.testing.assert_close(cov, torch.tensor([[1.75, 0.0], [0.0, 3.25]],
                                                 dtype=torch.float64))
    point = torch.tensor([[2.0, 5.0]], dtype=torch.float64)
    torch.testing.assert_close(mahalanobis_sq(point, mean, cov),
                               torch.tensor([1.0 / 1.75 + 9.0 / 3.25], dtype=torch.float64))


def test_robust_location_scatter_leaves_the_outlier_out() -> None:
    inliers = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.5],
                            [0.2, 0.8], [0.8, 0.2], [0.3, 0.3], [0.7, 0.7]],
                           dtype=torch.float64)
    x = torch.cat([inliers, torch.tensor([[50.0, -40.0]], dtype=torch.float64)])
    mean, cov = robust_location_scatter(x, support=0.9, c_steps=2, shrinkage=0.1)
    expected_mean, expected_cov = shrunk_covariance(inliers, 0.1)
    torch.testing.assert_close(mean, expected_mean)
    torch.testing.assert_close(cov, expected_cov)
    d2 = mahalanobis_sq(x, mean, cov)
    assert int(d2.argmax()) == 9 and float(d2[9]) > 1000 * float(d2[:9].max())


def test_state_anomaly_scores_the_outlier_of_each_action_group() -> None:
    entry = DETECTORS.get("state_anomaly")
    agent = SimpleNamespace(qnet=SimpleNamespace(body=None))
    detector = entry.cls(entry.parse({"representation": "observation",
                                      "states": ["observation"]}), agent)
    grid = torch.tensor([[i % 4, i // 4] for i in range(16)], dtype=torch.float32)
    observation = torch.cat([grid, torch.tensor([[30.0, 30.0]]), grid,
                             torch.tensor([[-30.0, 5.0]])])
    action = torch.tensor([0] * 17 + [1] * 17)
    batch = TensorDict({"observation": observation, "action": action,
                        "next": {"observation": observation}}, batch_size=[34])
    scores = detector.score(batch)
    assert int(scores[:17].argmax()) == 16 and int(scores[17:].argmax()) == 16
    # d² over the group's median d²: the grid points are about 1 apart from the median
    assert float(scores[16]) > 100 and float(scores[33]) > 100
    assert float(scores[:16].max()) < 5


def test_configs_reject_repeated_parts_and_states() -> None:
    from harness.errors import ConfigError

    with pytest.raises(ConfigError, match="parts"):
        DETECTORS.get("model_consistency").parse({"parts": ["reward", "reward"]})
    with pytest.raises(ConfigError, match="states"):
        DETECTORS.get("state_anomaly").parse({"states": ["observation", "observation"]})
    with pytest.raises(ConfigError, match="ema_rate"):
        DETECTORS.get("td_history").parse({"ema_rate": 0.0})


@pytest.mark.parametrize("double", [False, True])
def test_td_target_is_the_target_of_the_agents_own_loss(double: bool) -> None:
    from harness.agents.dqn import DQNAgent, DQNConfig
    from harness.critics.mlp import MLPCritic, MLPCriticConfig

    torch.manual_seed(0)
    agent = DQNAgent(DQNConfig(double=double, n_step=3, gamma=0.9),
                     MLPCritic(MLPCriticConfig(hidden=[8]), (3,)), (3,), 2,
                     total_frames=100, seed=0)
    with torch.no_grad():                       # a target network that differs from the online
        for value in agent.loss.target_value_network_params.values(True, True):
            value.add_(0.1)
    generator = torch.Generator().manual_seed(1)
    batch = TensorDict({
        "observation": torch.randn(6, 3, generator=generator),
        "action": torch.tensor([0, 1, 1, 0, 1, 0]),
        "steps_to_next_obs": torch.tensor([3, 3, 2, 1, 3, 3]),
        "next": {"observation": torch.randn(6, 3, generator=generator),
                 "reward": torch.randn(6, 1, generator=generator),
                 "terminated": torch.tensor([[False], [True], [False], [True], [False],
                                             [False]]),
                 "done": torch.tensor([[False], [True], [False], [True], [False], [False]]),
                 "truncated": torch.zeros(6, 1, dtype=torch.bool)},
    }, batch_size=[6])
    with torch.no_grad():
        taken = agent.qnet(batch["observation"]).gather(-1, batch["action"].unsqueeze(-1))
    residual = (td_target(agent, batch) - taken.squeeze(-1)).abs()
    torch.testing.assert_close(residual, agent.bellman_residuals(batch))


@pytest.mark.parametrize("name", ["ensemble", "model_consistency", "state_anomaly"])
def test_action_index_detectors_refuse_continuous_action_agents(name: str) -> None:
    class ContinuousAgent:
        action_kinds = frozenset({"continuous"})

    entry = DETECTORS.get(name)
    with pytest.raises(TypeError, match="discrete-action agent"):
        entry.cls(entry.parse({}), ContinuousAgent())


# -- the loss's y and φ(s), read by ensemble -------------------------------------------------


def _monitored_dqn(detectors: list[str], *, train_every: int = 1, deferrable: bool = True,
                   **params: object) -> tuple[Any, TransitionMonitor]:
    """A small DQN watched by ``detectors`` (the learned ones training on every
    ``train_every``-th sampled batch; ``deferrable=False``: every one scores at once)."""
    from harness.agents.dqn import DQNAgent, DQNConfig
    from harness.critics.mlp import MLPCritic, MLPCriticConfig
    from harness.regularizers import build_regularizers
    from harness.suite import ComponentSpec

    regularizers = [ComponentSpec(id=name, label=name, params={})
                    for name in params.pop("regularizers", [])]
    torch.manual_seed(0)
    agent = DQNAgent(DQNConfig(batch_size=16, learning_starts=0, target_update_frames=20,
                               **params),
                     MLPCritic(MLPCriticConfig(hidden=[16, 8]), (3,)), (3,), 2,
                     total_frames=1_000, seed=0, regularizers=build_regularizers(regularizers))
    built = {}
    for name in detectors:
        entry = DETECTORS.get(name)
        learned = name in ("ensemble", "model_consistency")
        built[name] = entry.cls(entry.parse({"train_every": train_every} if learned else {}),
                                agent)
        if not deferrable:
            built[name].deferrable = False
    monitor = TransitionMonitor(built, agent.config.buffer_size)
    agent.attach_monitor(monitor)
    return agent, monitor


def _written(seed: int, rows: int = 64) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    terminated = torch.rand(rows, 1, generator=g) < 0.2
    return TensorDict({
        "observation": torch.randn(rows, 3, generator=g),
        "action": torch.randint(0, 2, (rows,), generator=g),
        "next": {"observation": torch.randn(rows, 3, generator=g),
                 "reward": torch.randn(rows, 1, generator=g),
                 "terminated": terminated, "truncated": torch.zeros_like(terminated),
                 "done": terminated.clone()},
    }, batch_size=[rows])


@pytest.mark.parametrize(("detectors", "params", "expected"), [
    (["ensemble"], {}, True),
    (["td_residual", "ensemble"], {"dueling": True}, True),
    (["td_residual", "td_history", "model_consistency"], {}, False),
    (["ensemble"], {"regularizers": ["dropout"]}, False),        # not mode-free
])
def test_the_loss_hands_over_y_and_features_only_where_a_detector_reads_them(
        detectors: list[str], params: dict, expected: bool) -> None:
    agent, monitor = _monitored_dqn(detectors, **params)
    assert agent.loss.expose_values is expected
    assert ("ensemble" in monitor._deferred) is expected
    batch = _written(1)
    agent.loss(batch)
    assert (TARGET_KEY in batch.keys()) is expected
    assert (FEATURES_KEY in batch.keys()) is expected


def test_double_dqn_s_loss_hands_over_nothing() -> None:
    agent, monitor = _monitored_dqn(["ensemble"], double=True)
    assert not agent.hands_over_loss_values() and not agent.loss.expose_values
    assert monitor._deferred == ()                # it reads the networks of the moment
    batch = _written(1)
    agent.loss(batch)
    assert TARGET_KEY not in batch.keys()


@pytest.mark.parametrize("params", [{}, {"n_step": 3}], ids=["dqn", "n_step"])
def test_ensemble_on_the_loss_s_values_learns_and_scores_as_on_its_own(
        params: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same training with the handed-over y and φ(s) (the sampled batches scored and
    trained on at the flush, in sampling order) and with the detector computing them for each
    batch at once: bit-identical heads, agent, records and scores, and the handed-over run
    never recomputes the target of a sampled batch."""
    import harness.detectors.ensemble as ensemble_module

    calls = []
    real = ensemble_module.td_target
    monkeypatch.setattr(ensemble_module, "td_target",
                        lambda agent, batch: calls.append(batch.batch_size) or real(agent, batch))
    runs = []
    for handed_over in (True, False):
        agent, monitor = _monitored_dqn(["ensemble"], train_every=3, deferrable=handed_over,
                                        **params)
        assert monitor._deferred == (("ensemble",) if handed_over else ())
        agent.loss.expose_values = handed_over
        torch.manual_seed(3)
        calls.clear()
        for seed in range(3):
            written = _written(seed, rows=32).unsqueeze(0)   # [num_envs = 1, T]
            agent.write(written)
            for _ in range(8):
                agent.update()
        monitor.flush()
        detector = monitor.detectors["ensemble"]
        probe = agent.buffer.storage[torch.arange(40)]
        probe.set("index", torch.arange(40))
        runs.append((list(calls), [p.detach().clone() for p in detector.heads.parameters()],
                     [p.detach().clone() for p in agent.qnet.parameters()],
                     detector.score(probe), detector.steps, monitor.arrays()))
    (over_calls, over_heads, over_agent, over_scores, steps, over_arrays), (own_calls, *own) = runs
    if params.get("n_step", 1) == 1:
        assert over_calls == [torch.Size([32])] * 3      # the three writes only
    assert len(own_calls) > len(over_calls)
    assert steps == own[3] == 24 // 3
    assert all(torch.equal(a, b) for a, b in zip(over_heads, own[0], strict=True))
    assert all(torch.equal(a, b) for a, b in zip(over_agent, own[1], strict=True))
    assert torch.equal(over_scores, own[2])
    for key, value in own[4]["detectors"]["ensemble"].items():
        other = over_arrays["detectors"]["ensemble"][key]
        assert torch.equal(value.nan_to_num(-1.0), other.nan_to_num(-1.0)), key
    assert len(own[4]["detectors"]["ensemble"]["event_serial"]) > 20


def test_a_deferred_ensemble_refuses_batches_without_the_loss_s_values() -> None:
    agent, monitor = _monitored_dqn(["ensemble"])
    assert monitor._deferred == ("ensemble",)
    agent.loss.expose_values = False        # the loss no longer hands them over
    agent.write(_written(0, rows=24).unsqueeze(0))
    agent.update()
    with pytest.raises(RuntimeError, match="deferred ensemble reads the loss's y"):
        monitor.flush()
