"""Agents (registry ``AGENTS``): thin compositions of TorchRL parts.

An agent class is built as ``cls(config, body, observation_shape, num_actions,
total_frames=..., seed=..., regularizers=...)`` and exposes ``train(envs, seed=...,
progress=...)``, ``q_values(observation)``, ``td_residuals()`` and ``attach_attack(attack)``;
``action_kinds`` says which action spaces it can act in, and ``check_components(spec, path)``
rejects regularizers that do not fit its critic.
"""

from harness.agents.dqn import DivergedError, DQNAgent, DQNConfig, TrainStats

__all__ = ["DQNAgent", "DQNConfig", "DivergedError", "TrainStats"]
