"""DQN's n-step path: what ``DQNAgent.write`` stores for a hand-made chunk of transitions.

Observations are the time index (obs[t] = t, next_obs[t] = t + 1), so the stored next
observation says how far ahead it is. The chunks go through ``_Chunk`` exactly as the training
loop builds them ([num_envs, T], time last).
"""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from harness.agents import DQNAgent, DQNConfig
from harness.agents.dqn import _Chunk
from harness.critics import MLPCritic, MLPCriticConfig

GAMMA = 0.5
OBS_SPACE = gym.spaces.Box(-1e6, 1e6, (1,), dtype=np.float32)


def make_agent(n_step: int = 3, num_envs: int = 1) -> DQNAgent:
    torch.manual_seed(0)
    config = DQNConfig(n_step=n_step, gamma=GAMMA, num_envs=num_envs, batch_size=1,
                       learning_starts=0)
    body = MLPCritic(MLPCriticConfig(hidden=[8]), (1,))
    return DQNAgent(config, body, (1,), 2, total_frames=100, seed=0)


def chunk(rewards: list[list[float]], terminated: list[list[bool]] | None = None,
          truncated: list[list[bool]] | None = None, start: int = 0) -> TensorDict:
    """A [num_envs, T] chunk; rewards[i][t] is env i's reward at step t (time from ``start``)."""
    num_envs, steps = len(rewards), len(rewards[0])
    none = [[False] * steps for _ in range(num_envs)]
    terminated = none if terminated is None else terminated
    truncated = none if truncated is None else truncated
    data = _Chunk(steps, num_envs, SimpleNamespace(single_observation_space=OBS_SPACE))
    for t in range(steps):
        time = np.full((num_envs, 1), start + t, dtype=np.float32)
        data.put(t, time, np.full(num_envs, t % 2), np.array([r[t] for r in rewards]),
                 time + 1, np.array([d[t] for d in terminated]),
                 np.array([d[t] for d in truncated]))
    return data.transitions(steps)


def stored(agent: DQNAgent) -> TensorDict:
    return agent.buffer.storage[:len(agent.buffer)]


def value_target(agent: DQNAgent, batch: TensorDict) -> torch.Tensor:
    """The TD target DQNLoss regresses Q(s, a) on, for each stored transition."""
    with torch.no_grad():
        return agent.loss.value_estimator.value_estimate(
            batch.clone(), target_params=agent.loss.target_value_network_params).reshape(-1)


def max_q(agent: DQNAgent, observation: float) -> float:
    # target and online networks are equal before any update (delay_value copies at build)
    return float(agent.q_values(np.array([[observation]], dtype=np.float32)).max())


def test_the_chunk_is_time_last() -> None:
    data = chunk([[1.0, 2.0, 4.0], [5.0, 6.0, 7.0]])
    assert data.batch_size == torch.Size([2, 3])
    assert data["observation"][0, :, 0].tolist() == [0.0, 1.0, 2.0]
    assert data["next", "reward"][1, :, 0].tolist() == [5.0, 6.0, 7.0]


def test_three_step_reward_is_the_discounted_sum() -> None:
    agent = make_agent()
    agent.write(chunk([[1.0, 2.0, 4.0, 8.0]]))
    batch = stored(agent)
    # only t = 0 has its whole 3-step window inside the 4 steps seen so far
    assert len(agent.buffer) == 1
    assert batch["next", "reward"].reshape(-1).tolist() == [1.0 + 0.5 * 2.0 + 0.25 * 4.0]
    assert batch["steps_to_next_obs"].reshape(-1).tolist() == [3]
    assert batch["observation"].reshape(-1).tolist() == [0.0]
    assert batch["action"].reshape(-1).tolist() == [0]
    # the next observation is the one 3 steps ahead of the observation
    assert batch["next", "observation"].reshape(-1).tolist() == [3.0]
    assert batch["next", "terminated"].reshape(-1).tolist() == [False]


def test_the_td_target_discounts_the_bootstrap_by_gamma_to_the_n() -> None:
    agent = make_agent()
    agent.write(chunk([[1.0, 2.0, 4.0, 8.0]]))
    target = value_target(agent, stored(agent))
    assert target.tolist() == pytest.approx([3.0 + GAMMA**3 * max_q(agent, 3.0)], abs=1e-6)


def test_transitions_complete_across_chunk_boundaries() -> None:
    whole, split = make_agent(), make_agent()
    whole.write(chunk([[1.0, 2.0, 4.0, 8.0, 16.0, 32.0]]))
    split.write(chunk([[1.0, 2.0]]))
    assert len(split.buffer) == 0  # nothing complete yet
    split.write(chunk([[4.0, 8.0, 16.0, 32.0]], start=2))
    a, b = stored(whole), stored(split)
    assert len(whole.buffer) == len(split.buffer) == 3
    for key in (("next", "reward"), "steps_to_next_obs", "observation", ("next", "observation")):
        assert torch.equal(a[key], b[key]), key
    assert a["next", "reward"].reshape(-1).tolist() == [3.0, 6.0, 12.0]
    assert a["next", "observation"].reshape(-1).tolist() == [3.0, 4.0, 5.0]


def test_env_rows_do_not_mix() -> None:
    agent = make_agent(num_envs=2)
    agent.write(chunk([[1.0, 2.0, 4.0, 8.0], [10.0, 20.0, 40.0, 80.0]]))
    batch = stored(agent)
    assert sorted(batch["next", "reward"].reshape(-1).tolist()) == [3.0, 30.0]


def test_a_terminal_inside_the_window_truncates_the_sum() -> None:
    agent = make_agent()
    agent.write(chunk([[1.0, 2.0, 4.0, 8.0, 16.0, 32.0]],
                      terminated=[[False, True, False, False, False, False]]))
    batch = stored(agent)
    # t=0: the episode ends at t=1, so 1 + 0.5·2 over 2 steps; t=1 is the terminal step
    # itself; t=2 starts the next episode and sums 4 + 0.5·8 + 0.25·16 over 3 steps.
    assert batch["next", "reward"].reshape(-1).tolist() == [2.0, 2.0, 12.0]
    assert batch["steps_to_next_obs"].reshape(-1).tolist() == [2, 1, 3]
    assert batch["next", "observation"].reshape(-1).tolist() == [2.0, 2.0, 5.0]


def test_a_window_that_reaches_a_terminal_does_not_bootstrap() -> None:
    agent = make_agent()
    agent.write(chunk([[1.0, 2.0, 4.0, 8.0, 16.0, 32.0]],
                      terminated=[[False, True, False, False, False, False]]))
    batch = stored(agent)
    # Transition t=0's next observation is the terminal state of t=1: it must be stored as
    # terminal, so that its target is the summed reward alone, with no γ²·max Q(terminal).
    assert batch["next", "terminated"].reshape(-1).tolist() == [True, True, False]
    target = value_target(agent, batch)
    assert target[:2].tolist() == pytest.approx([2.0, 2.0], abs=1e-6)


def test_a_time_limit_inside_the_window_stops_the_sum_but_bootstraps() -> None:
    agent = make_agent()
    agent.write(chunk([[1.0, 2.0, 4.0, 8.0, 16.0, 32.0]],
                      truncated=[[False, True, False, False, False, False]]))
    batch = stored(agent)
    assert batch["next", "reward"].reshape(-1).tolist() == [2.0, 2.0, 12.0]
    assert batch["steps_to_next_obs"].reshape(-1).tolist() == [2, 1, 3]
    assert batch["next", "terminated"].reshape(-1).tolist() == [False, False, False]
    target = value_target(agent, batch)
    assert target[0].item() == pytest.approx(2.0 + GAMMA**2 * max_q(agent, 2.0), abs=1e-6)


def test_one_step_stores_each_transition_as_it_is() -> None:
    agent = make_agent(n_step=1)
    agent.write(chunk([[1.0, 2.0, 4.0, 8.0]]))
    batch = stored(agent)
    assert len(agent.buffer) == 4
    assert batch["next", "reward"].reshape(-1).tolist() == [1.0, 2.0, 4.0, 8.0]
    assert batch["next", "observation"].reshape(-1).tolist() == [1.0, 2.0, 3.0, 4.0]
    assert "steps_to_next_obs" not in batch.keys()
    target = value_target(agent, batch)
    assert target[0].item() == pytest.approx(1.0 + GAMMA * max_q(agent, 1.0), abs=1e-6)
