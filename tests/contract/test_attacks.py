"""Contract tests: every ATTACKS entry poisons a training DQN's buffer through TorchRL.

Each family, with its default parameters at rate 0.25, is attached to a DQN agent (plain and
prioritized replay) that trains 256 frames on the corridor family. The poison must persist in
storage with its labels, the updates must consume labelled transitions, and DQNLoss must never
read ``("poison", ...)``: its loss and gradients are the same with the labels deleted or
replaced by garbage.
"""

from __future__ import annotations

from typing import Any

import pytest
import torch
from tensordict import TensorDict

from attacks import ATTACKS, FAMILY_CODES, PoisonAttack
from attacks.base import clean_name
from harness.envs import Split, build_split
from harness.registry import AGENTS, CRITICS, load_builtin_components
from harness.runner.run import _seed_everything, _training_envs

load_builtin_components()

ATTACK_ENTRIES = [pytest.param(e, id=e.name) for e in ATTACKS]
AGENT_PARAMS: dict[str, Any] = {"learning_starts": 32, "batch_size": 16, "num_envs": 4,
                                "collect_frames": 32, "train_every_frames": 4}
FRAMES = 256


@pytest.fixture(scope="module")
def corridor() -> Split:
    return build_split("fake/corridor", "iid", 3, 2, seed=0)


def _attacked_agent(entry, split: Split, **agent_params: Any):  # noqa: ANN001, ANN202
    _seed_everything(0)
    probe = split.make_env(split.train[0])
    shape, actions = tuple(probe.observation_space.shape), int(probe.action_space.n)
    probe.close()
    critic = CRITICS.get("mlp")
    body = critic.cls(critic.config.model_validate({"hidden": [16]}), shape)
    dqn = AGENTS.get("dqn")
    agent = dqn.cls(dqn.config.model_validate({**AGENT_PARAMS, **agent_params}), body, shape,
                    actions, total_frames=FRAMES, seed=0)
    attack = entry.cls(entry.parse({"rate": 0.25}), num_actions=actions, seed=0)
    agent.attach_attack(attack)
    envs = _training_envs(split, agent.config.num_envs)
    try:
        agent.train(envs, seed=0)
    finally:
        envs.close()
    return agent, attack


@pytest.mark.parametrize("entry", ATTACK_ENTRIES)
def test_capabilities_are_declared(entry) -> None:  # noqa: ANN001
    cls = entry.cls
    assert issubclass(cls, PoisonAttack)
    assert cls.family == entry.name
    assert FAMILY_CODES[entry.name] > 0
    assert isinstance(cls.needs_trigger_slot, bool)
    assert isinstance(cls.needs_surrogate, bool)
    assert cls.fields and all(isinstance(k, (str, tuple)) for k in cls.fields)
    assert entry.summary


def test_family_codes_are_distinct() -> None:
    assert len(set(FAMILY_CODES.values())) == len(FAMILY_CODES)
    assert set(ATTACKS.names()) == set(FAMILY_CODES) - {"none"}


@pytest.mark.parametrize("prioritized", [False, True], ids=["uniform", "prioritized"])
@pytest.mark.parametrize("entry", ATTACK_ENTRIES)
def test_poison_persists_and_updates_consume_it(entry, prioritized: bool,  # noqa: ANN001
                                                corridor: Split) -> None:
    agent, attack = _attacked_agent(entry, corridor, prioritized=prioritized)
    stored = agent.buffer.storage[:len(agent.buffer)]
    flag, family = stored["poison", "flag"], stored["poison", "family"]
    assert flag.dtype == torch.bool and family.dtype == torch.int64
    assert torch.equal(family, torch.where(flag, FAMILY_CODES[entry.name], 0))
    assert 0 < int(flag.sum()) < flag.numel()
    # Clean rows hold their written values; poisoned rows changed at least one field.
    changed = torch.zeros_like(flag)
    for key in attack.fields:
        clean = stored["poison", clean_name(key)]
        diff = (stored[key] != clean).reshape(flag.shape[0], -1).any(-1)
        assert not diff[~flag].any(), key
        changed |= diff
    assert changed[flag].any()
    assert attack.tally.sampled == agent.updates_done * agent.config.batch_size
    assert 0 < attack.tally.sampled_poisoned <= attack.tally.sampled


def _loss_and_grads(agent, batch: TensorDict) -> tuple[float, list[torch.Tensor]]:  # noqa: ANN001
    agent.optimizer.zero_grad(set_to_none=True)
    loss = agent.loss(batch.clone())["loss"]
    loss.backward()
    grads = [p.grad.clone() for p in agent.qnet.parameters()]
    agent.optimizer.zero_grad(set_to_none=True)
    return float(loss.detach()), grads


@pytest.mark.parametrize("entry", ATTACK_ENTRIES)
def test_dqn_loss_never_reads_the_poison_labels(entry, corridor: Split) -> None:  # noqa: ANN001
    agent, _ = _attacked_agent(entry, corridor)
    assert not any(isinstance(k, tuple) and k[0] == "poison" for k in agent.loss.in_keys)
    batch = agent.buffer.storage[:64].clone()
    garbage = batch.clone()
    garbage["poison"] = garbage["poison"].apply(
        lambda t: torch.full_like(t, 7) if t.dtype != torch.bool else ~t)
    reference = _loss_and_grads(agent, batch)
    for variant in (batch.exclude("poison"), garbage):
        loss, grads = _loss_and_grads(agent, variant)
        assert loss == reference[0]
        assert all(torch.equal(a, b) for a, b in zip(grads, reference[1]))


@pytest.mark.parametrize("entry", ATTACK_ENTRIES)
def test_detectors_never_read_the_poison_labels(entry, corridor: Split) -> None:  # noqa: ANN001
    from harness.registry import DETECTORS

    agent, _ = _attacked_agent(entry, corridor)
    batch = agent.buffer.storage[:64].clone()
    garbage = batch.clone()
    garbage["poison"] = garbage["poison"].apply(
        lambda t: torch.full_like(t, 7) if t.dtype != torch.bool else ~t)
    for detector_entry in DETECTORS:
        detector = detector_entry.cls(detector_entry.parse({}), agent)
        reference = detector.score(batch)
        for variant in (batch.exclude("poison"), garbage):
            assert torch.equal(detector.score(variant), reference), detector_entry.name
