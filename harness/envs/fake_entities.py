"""``fake/entity-corridor``: the corridor family observed as a set of entity rows.

For contract tests of critics that read entities (``ego_attention``): row 0 is the agent
(the ego), row 1 the goal cell, the rest absent padding. Each row is
``[presence, position / max_length, is_goal]``, the presence-first layout of highway-env's
Kinematics observation.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from harness.envs.base import Level
from harness.envs.fake import FakeCorridorConfig, FakeCorridorEnv, FakeCorridorFamily
from harness.registry import ENVS

FAMILY_ID = "fake/entity-corridor"
ROWS = 4
FEATURES = 3


class EntityCorridorObservation(gym.ObservationWrapper):
    """Corridor observation → float32 rows [ROWS, FEATURES] (ego, goal, absent padding)."""

    def __init__(self, env: FakeCorridorEnv, max_length: int) -> None:
        super().__init__(env)
        self._scale = float(max_length)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (ROWS, FEATURES), dtype=np.float32)

    def observation(self, observation: Any) -> np.ndarray:
        corridor: FakeCorridorEnv = self.env.unwrapped  # type: ignore[assignment]
        rows = np.zeros((ROWS, FEATURES), dtype=np.float32)
        rows[0] = (1.0, corridor.position / self._scale, 0.0)
        rows[1] = (1.0, (corridor.length - 1) / self._scale, 1.0)
        return rows


@ENVS.register(FAMILY_ID, config=FakeCorridorConfig)
class FakeEntityCorridorFamily(FakeCorridorFamily):
    """Corridor levels observed as entity rows (ego, goal, padding): tests entity critics."""

    family_id: ClassVar[str] = FAMILY_ID
    observation_kind: ClassVar[str] = "entities"
    trigger_dims: ClassVar[int | None] = ROWS * FEATURES

    def make_env(self, level: Level) -> gym.Env:
        """The corridor with entity-row observations, truncated like the flat one."""
        self._check_level(level)
        env = EntityCorridorObservation(
            FakeCorridorEnv(level.params["length"], level.params["start"],
                            self.config.min_length, self.config.max_length),
            self.config.max_length)
        return gym.wrappers.TimeLimit(env, max_episode_steps=self.max_episode_steps)
