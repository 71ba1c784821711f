"""Agents (registry ``AGENTS``): thin compositions of TorchRL parts.

An agent class is built as ``cls(config, body, observation_shape, num_actions,
total_frames=..., seed=...)`` and exposes ``train(envs, seed=..., progress=...)``,
``q_values(observation)`` and ``td_residuals()``; ``action_kinds`` says which action spaces it
can act in.
"""

from harness.agents.dqn import DivergedError, DQNAgent, DQNConfig, TrainStats

__all__ = ["DQNAgent", "DQNConfig", "DivergedError", "TrainStats"]
