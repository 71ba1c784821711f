"""``UniformReplayBuffer``'s direct ``sample()`` against ``TensorDictReplayBuffer.sample``.

Each test samples the same buffer twice from the same torch generator state, once through the
direct path and once through TorchRL's own ``sample``, and compares the batches entry by entry
(``index`` included) and the buffer's state (its sample counters) exactly.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.transforms import RewardScaling

from harness.agents import DQNAgent, DQNConfig
from harness.agents.replay import UniformReplayBuffer
from harness.critics import MLPCritic, MLPCriticConfig

CAPACITY = 50
BATCH = 16


def rows(n: int, start: int = 0) -> TensorDict:
    ids = torch.arange(start, start + n, dtype=torch.float32)
    return TensorDict({
        "observation": ids.unsqueeze(-1).expand(n, 3).clone(),
        "action": torch.arange(start, start + n) % 2,
        "next": {"observation": ids.unsqueeze(-1).expand(n, 3) + 0.5,
                 "reward": ids.unsqueeze(-1) / 10,
                 "done": (torch.arange(n) % 7 == 0).unsqueeze(-1)},
    }, batch_size=[n])


def buffer(written: int) -> UniformReplayBuffer:
    rb = UniformReplayBuffer(storage=LazyTensorStorage(CAPACITY), batch_size=BATCH)
    for start in range(0, written, 20):
        rb.extend(rows(min(20, written - start), start))
    return rb


def both(rb: UniformReplayBuffer, seed: int) -> tuple[TensorDictBase, TensorDictBase]:
    """(direct sample, TorchRL's sample) from the same generator state."""
    torch.manual_seed(seed)
    direct = rb.sample()
    torch.manual_seed(seed)
    torchrl = TensorDictReplayBuffer.sample(rb)
    return direct, torchrl


def assert_same(a: TensorDictBase, b: TensorDictBase) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    assert a.batch_size == b.batch_size
    for key in a.keys(True, True):
        assert a.get(key).dtype == b.get(key).dtype, key
        assert torch.equal(a.get(key), b.get(key)), key


@pytest.mark.parametrize("written", [BATCH, 37, CAPACITY + 33], ids=["batch", "partial", "wrapped"])
def test_the_direct_sample_is_torchrl_s_sample(written: int) -> None:
    rb = buffer(written)
    assert rb.direct()
    for seed in range(3):
        direct, torchrl = both(rb, seed)
        assert_same(direct, torchrl)
        assert "index" in direct
        # the rows are the storage's rows at the index: the test can tell a wrong gather
        assert torch.equal(direct.get("observation")[:, 0],
                           rb.storage[direct.get("index")].get("observation")[:, 0])


def test_the_sample_counters_advance_as_torchrl_s() -> None:
    direct_rb, torchrl_rb = buffer(37), buffer(37)
    for _ in range(4):
        direct_rb.sample()
        TensorDictReplayBuffer.sample(torchrl_rb)
    direct_state, torchrl_state = direct_rb.state_dict(), torchrl_rb.state_dict()
    assert direct_state["_sample_calls"] == torchrl_state["_sample_calls"] == 4
    assert direct_state["_sampled_items"] == torchrl_state["_sampled_items"] == 4 * BATCH


def test_other_calls_and_buffers_run_torchrl_s_sample() -> None:
    rb = buffer(37)
    data, info = rb.sample(return_info=True)
    assert data.batch_size == (BATCH,) and "index" in info
    assert rb.sample(batch_size=5).batch_size == (5,)
    rb.append_transform(RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")]))
    assert not rb.direct()
    torch.manual_seed(0)
    scaled = rb.sample()
    torch.manual_seed(0)
    index = TensorDictReplayBuffer.sample(rb).get("index")
    assert torch.equal(scaled.get(("next", "reward")), rb.storage[index].get(("next", "reward")) * 2)


def test_the_agents_uniform_buffers_take_the_direct_path() -> None:
    body = MLPCritic(MLPCriticConfig(hidden=[8]), (3,))
    uniform = DQNAgent(DQNConfig(), body, (3,), 2, total_frames=100, seed=0)
    assert isinstance(uniform.buffer, UniformReplayBuffer)
    uniform.buffer.extend(rows(20))
    assert uniform.buffer.direct()
    prioritized = DQNAgent(DQNConfig(prioritized=True), MLPCritic(MLPCriticConfig(hidden=[8]), (3,)),
                           (3,), 2, total_frames=100, seed=0)
    assert not isinstance(prioritized.buffer, UniformReplayBuffer)


class _StoredCheck:
    """Stands in for the monitor: compares what ``on_write`` is shown with the storage."""

    def __init__(self, agent: DQNAgent) -> None:
        self.agent, self.writes = agent, 0

    def on_write(self, stored: TensorDictBase, slots: torch.Tensor, frame: int) -> None:
        assert_same(stored, self.agent.buffer.storage[slots])
        self.writes += 1


def transitions(n_envs: int, steps: int, start: int) -> TensorDict:
    flat = rows(n_envs * steps, start)
    done = flat.get(("next", "done"))
    flat.set(("next", "terminated"), done)
    flat.set(("next", "truncated"), torch.zeros_like(done))
    return flat.reshape(n_envs, steps)


@pytest.mark.parametrize("params", [{}, {"n_step": 3}, {"prioritized": True}],
                         ids=["uniform", "n-step", "prioritized"])
def test_the_monitor_is_shown_what_the_storage_holds(params: dict) -> None:
    """``stored_rows`` hands the monitor the written rows themselves when no transform runs:
    they equal the storage's rows at the returned slots, entry by entry and dtype by dtype,
    also after the buffer wraps; with an attack's transform, the storage's rows."""
    config = DQNConfig(buffer_size=CAPACITY, **params)
    agent = DQNAgent(config, MLPCritic(MLPCriticConfig(hidden=[8]), (3,)), (3,), 2,
                     total_frames=100, seed=0)
    check = _StoredCheck(agent)
    agent.monitor = check  # only on_write is called by write()
    for start in range(0, 2 * CAPACITY, 20):
        agent.write(transitions(2, 10, start))
    agent.buffer.append_transform(RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")]))
    agent.write(transitions(2, 10, 500))
    assert check.writes == 6   # 100 rows through a 50-slot buffer, then the transformed write
