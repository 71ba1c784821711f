"""DQN's loss path: ``TargetForwardTD0`` against TorchRL's own ``TD0Estimator``, and
``DirectDQNLoss``'s forward against ``DQNLoss.forward``.

The harness replaces DQNLoss's TD(0) estimator (not double) by one that runs a copy of the
Q-network holding the target parameter tensors, instead of swapping them into the actor, and
runs the online Q-network directly instead of through the actor. Every test compares with what
TorchRL's own code computes from the same loss, batch and parameters, exactly (``torch.equal``):
value targets through the things that change the target parameters or how the network computes
(updates and hard target syncs, n-step returns, a dueling head, train-mode dropout and spectral
norm, a reset, replaced target tensors, eval mode, a checkpoint restore), and losses, gradients
and ``td_error`` through the same setups, priority weights, ``reduction="none"`` and smooth L1;
and the same with the TD target and features written out for the online detectors.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import DQNLoss
from torchrl.objectives.value import TD0Estimator

from harness.agents import DQNAgent, DQNConfig
from harness.agents.dqn import DirectDQNLoss, TargetForwardTD0, mode_free
from harness.checkpoint import restore, state_of
from harness.critics import MLPCritic, MLPCriticConfig
from harness.detectors.base import FEATURES_KEY, TARGET_KEY
from harness.regularizers import build_regularizers
from harness.suite import ComponentSpec

OBS = 3
ACTIONS = 2
ROWS = 64


def regularizer(name: str, **params: object) -> ComponentSpec:
    return ComponentSpec(id=name, label=name, params=params)


def make_agent(*, regularizers: list[ComponentSpec] = (), **params: object) -> DQNAgent:
    torch.manual_seed(0)
    config = DQNConfig(batch_size=16, learning_starts=0, target_update_frames=20,
                       train_every_frames=10, **params)
    body = MLPCritic(MLPCriticConfig(hidden=[16, 8]), (OBS,))
    return DQNAgent(config, body, (OBS,), ACTIONS, total_frames=1_000, seed=0,
                    regularizers=build_regularizers(regularizers))


def transitions(seed: int = 1, n_step: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    terminated = torch.rand(ROWS, 1, generator=g) < 0.2
    batch = TensorDict({
        "observation": torch.randn(ROWS, OBS, generator=g),
        "action": torch.randint(0, ACTIONS, (ROWS,), generator=g),
        "next": {"observation": torch.randn(ROWS, OBS, generator=g),
                 "reward": torch.randn(ROWS, 1, generator=g),
                 "terminated": terminated, "truncated": torch.zeros_like(terminated),
                 "done": terminated.clone()},
    }, batch_size=[ROWS])
    if n_step > 1:
        batch.set("steps_to_next_obs", torch.randint(1, n_step + 1, (ROWS, 1), generator=g))
    return batch


def torchrl_estimator(agent: DQNAgent) -> TD0Estimator:
    fast = agent.loss.value_estimator
    assert isinstance(fast, TargetForwardTD0)
    default = TD0Estimator(gamma=float(fast.gamma), value_network=agent.loss.value_network)
    default.set_keys(**dataclasses.asdict(fast.tensor_keys))
    return default


def assert_same_target(agent: DQNAgent, batch: TensorDict) -> None:
    """Both estimators' value targets from the same loss state (a train-mode spectral norm
    updates its power-iteration vectors in each forward) and the same torch seed."""
    params = agent.loss.target_value_network_params
    state = copy.deepcopy(agent.loss.state_dict())
    targets = []
    for estimator in (agent.loss.value_estimator, torchrl_estimator(agent)):
        agent.loss.load_state_dict(state)
        torch.manual_seed(7)
        with torch.no_grad():
            targets.append(estimator.value_estimate(batch.clone(), target_params=params))
    assert torch.equal(targets[0], targets[1])


def train(agent: DQNAgent, updates: int) -> None:
    if not len(agent.buffer):
        agent.buffer.extend(transitions(seed=2))
    for _ in range(updates):
        agent.update()


def test_the_agent_installs_it_only_for_dqn_loss_without_double() -> None:
    assert isinstance(make_agent().loss.value_estimator, TargetForwardTD0)
    assert not isinstance(make_agent(double=True).loss.value_estimator, TargetForwardTD0)


def test_the_copy_is_not_part_of_the_loss_state() -> None:
    agent = make_agent()
    default_keys = set(make_agent().loss.state_dict())
    agent.loss.make_value_estimator(gamma=0.99)
    assert set(agent.loss.state_dict()) == default_keys


@pytest.mark.parametrize("params", [{}, {"dueling": True}, {"n_step": 3}],
                         ids=["mlp", "dueling", "n_step"])
def test_same_target_before_and_after_updates_and_target_syncs(params: dict) -> None:
    agent = make_agent(**params)
    batch = transitions(n_step=params.get("n_step", 1))
    assert_same_target(agent, batch)
    # target_update_frames / train_every_frames = 2: a hard sync every second update
    for _ in range(3):
        train(agent, 3)
        assert_same_target(agent, batch)
    online = agent.loss.value_network_params.get(("module", "0", "module"))
    target = agent.loss.target_value_network_params.get(("module", "0", "module"))
    assert not (online == target).all()  # the last update was not a sync: the test can tell


def test_same_target_with_train_mode_dropout_and_spectral_norm() -> None:
    agent = make_agent(regularizers=[regularizer("dropout", rate=0.5),
                                     regularizer("spectral_norm")])
    train(agent, 4)
    batch = transitions()
    assert_same_target(agent, batch)
    agent.qnet.eval()
    assert_same_target(agent, batch)


def test_same_target_after_a_reset_and_after_the_target_tensors_are_replaced() -> None:
    agent = make_agent(regularizers=[regularizer("reset", every_frames=10)])
    train(agent, 3)
    agent.regularizers.on_frames(agent, 20)
    batch = transitions()
    assert_same_target(agent, batch)
    params = agent.loss.target_value_network_params
    key = ("module", "0", "module", "head", "q", "bias")
    params.set(key, params.get(key) + 1.0, inplace=False)
    assert_same_target(agent, batch)


def test_same_target_after_a_checkpoint_restore() -> None:
    agent = make_agent()
    train(agent, 5)
    state = state_of(agent)
    restored = make_agent()
    restore(restored, state)
    batch = transitions()
    assert_same_target(restored, batch)
    torch.manual_seed(7)
    with torch.no_grad():
        expected = agent.loss.value_estimator.value_estimate(
            batch.clone(), target_params=agent.loss.target_value_network_params)
    assert_same_target(agent, batch)
    torch.manual_seed(7)
    with torch.no_grad():
        got = restored.loss.value_estimator.value_estimate(
            batch.clone(), target_params=restored.loss.target_value_network_params)
    assert torch.equal(expected, got)


@pytest.mark.parametrize("regularizers", [[], [regularizer("dropout", rate=0.5),
                                              regularizer("spectral_norm")]],
                         ids=["mlp", "dropout+spectral_norm"])
def test_training_takes_the_same_steps_as_with_torchrl_s_estimator(
        regularizers: list[ComponentSpec]) -> None:
    losses = []
    for fast in (True, False):
        agent = make_agent(regularizers=regularizers)
        if not fast:
            agent.loss.make_value_estimator(gamma=agent.config.gamma)
        torch.manual_seed(3)
        agent.buffer.extend(transitions(seed=2))
        losses.append([agent.update() for _ in range(12)])
    assert losses[0] == losses[1]


@pytest.mark.parametrize("setup", [{}, {"dueling": True}, {"n_step": 3}, {"regularizers": [
    regularizer("dropout", rate=0.5), regularizer("spectral_norm")]}],
    ids=["mlp", "dueling", "n_step", "dropout+spectral_norm"])
def test_bellman_residuals_equal_dqn_loss_td_error(setup: dict) -> None:
    """The detectors' |δ| from the parts equals √td_error of DQNLoss with TorchRL's estimator,
    and the networks come back in train mode."""
    agent = make_agent(**setup)
    train(agent, 5)
    batch = transitions(n_step=setup.get("n_step", 1))
    fast = agent.bellman_residuals(batch)
    assert agent.qnet.training
    agent.loss.make_value_estimator(torchrl_estimator(agent))
    assert torch.equal(fast, agent.bellman_residuals(batch))
    assert "td_error" not in batch


def test_only_networks_that_compute_alike_in_both_modes_skip_the_mode_switch() -> None:
    assert mode_free(make_agent().qnet)
    assert mode_free(make_agent(dueling=True).qnet)
    for name in ("dropout", "spectral_norm"):
        assert not mode_free(make_agent(regularizers=[regularizer(name)]).qnet)


SETUPS = [{}, {"dueling": True}, {"n_step": 3}, {"loss": "smooth_l1"},
          {"regularizers": [regularizer("dropout", rate=0.5), regularizer("spectral_norm")]}]
SETUP_IDS = ["mlp", "dueling", "n_step", "smooth_l1", "dropout+spectral_norm"]


def torchrl_forward(agent: DQNAgent, batch: TensorDict) -> TensorDict:
    """The loss of ``DQNLoss.forward`` itself (through the QValueActor) on ``batch``."""
    return DQNLoss.forward(agent.loss, batch)


def loss_and_grads(agent: DQNAgent, forward: object, batch: TensorDict,
                   state: dict) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
    """(loss, the online parameters' gradients, td_error) of one forward from ``state``."""
    agent.loss.load_state_dict(state)
    agent.optimizer.zero_grad(set_to_none=True)
    torch.manual_seed(11)
    loss = forward(batch)["loss"]
    loss.sum().backward()
    return (loss.detach(), [p.grad.clone() for p in agent.qnet.parameters()],
            batch.get("td_error"))


@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "priority_weights"])
@pytest.mark.parametrize("setup", SETUPS, ids=SETUP_IDS)
def test_the_direct_forward_equals_dqn_loss_forward(setup: dict, weighted: bool,
                                                    reduction: str) -> None:
    agent = make_agent(**setup)
    assert isinstance(agent.loss, DirectDQNLoss) and agent.loss.direct()
    train(agent, 5)
    agent.loss.reduction = reduction
    batch = transitions(n_step=setup.get("n_step", 1))
    if weighted:
        batch.set("priority_weight", torch.rand(ROWS, generator=torch.Generator().manual_seed(5)))
    state = copy.deepcopy(agent.loss.state_dict())
    direct = loss_and_grads(agent, agent.loss, batch.clone(), state)
    torchrl = loss_and_grads(agent, lambda b: torchrl_forward(agent, b), batch.clone(), state)
    assert direct[0].shape == torchrl[0].shape == (() if reduction == "mean" else (ROWS,))
    assert torch.equal(direct[0], torchrl[0])
    assert all(torch.equal(a, b) for a, b in zip(direct[1], torchrl[1], strict=True))
    assert torch.equal(direct[2], torchrl[2])
    if weighted:  # the weights changed the loss: the test can tell if they were dropped
        agent.loss.load_state_dict(state)
        torch.manual_seed(11)
        unweighted = agent.loss(batch.exclude("priority_weight"))["loss"].detach()
        assert not torch.equal(unweighted, direct[0])


def test_double_dqn_and_keyword_calls_run_dqn_loss_s_own_forward() -> None:
    double = make_agent(double=True)
    assert isinstance(double.loss, DirectDQNLoss) and not double.loss.direct()
    agent = make_agent()
    batch = transitions()
    keywords = {"_".join(k) if isinstance(k, tuple) else k: batch.get(k)
                for k in agent.loss.in_keys}
    assert torch.equal(agent.loss(**keywords), agent.loss(batch.clone())["loss"])


@pytest.mark.parametrize("params", [{}, {"prioritized": True}], ids=["uniform", "prioritized"])
def test_training_takes_the_same_steps_as_with_dqn_loss_s_forward(params: dict) -> None:
    losses, priorities = [], []
    for direct in (True, False):
        agent = make_agent(**params)
        if not direct:  # an instance attribute: forward and bellman_residuals take TorchRL's path
            agent.loss.direct = lambda: False
        torch.manual_seed(3)
        np.random.seed(3)  # PER's sampler draws its masses from numpy's global generator
        agent.buffer.extend(transitions(seed=2))
        losses.append([agent.update() for _ in range(12)])
        if params:
            priorities.append(agent.buffer.sampler._sum_tree[torch.arange(ROWS)].tolist())
    assert losses[0] == losses[1]
    if params:
        assert priorities[0] == priorities[1]


@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("setup", SETUPS[:4], ids=SETUP_IDS[:4])
def test_exposing_the_target_and_features_leaves_the_loss_as_it_was(setup: dict,
                                                                     reduction: str) -> None:
    """With ``expose_values`` (an online ``ensemble`` detector) the direct forward computes
    Q as head(body(s)) and writes y and φ(s) into the batch: the loss, its gradients and
    ``td_error`` are bit-identical, and the written values are the loss's own."""
    agent = make_agent(**setup)
    train(agent, 5)
    agent.loss.reduction = reduction
    batch = transitions(n_step=setup.get("n_step", 1))
    state = copy.deepcopy(agent.loss.state_dict())
    plain_batch, exposed_batch = batch.clone(), batch.clone()
    plain = loss_and_grads(agent, agent.loss, plain_batch, state)
    agent.loss.expose_values = True
    exposed = loss_and_grads(agent, agent.loss, exposed_batch, state)
    assert torch.equal(plain[0], exposed[0])
    assert all(torch.equal(a, b) for a, b in zip(plain[1], exposed[1], strict=True))
    assert torch.equal(plain[2], exposed[2])
    assert TARGET_KEY not in plain_batch.keys() and FEATURES_KEY not in plain_batch.keys()
    with torch.no_grad():
        predicted, target = agent.loss.action_value_and_target(batch)
        features = agent.qnet.body(batch["observation"])
    assert torch.equal(exposed_batch[TARGET_KEY], target)
    assert torch.equal(exposed_batch[FEATURES_KEY], features)
    assert not exposed_batch[TARGET_KEY].requires_grad
    assert not exposed_batch[FEATURES_KEY].requires_grad
    # the written target is the one the loss regressed to: |y − Q(s, a)|² is its td_error
    assert torch.equal((predicted - exposed_batch[TARGET_KEY]).pow(2).unsqueeze(-1),
                       exposed[2])
