"""``fake/corridor``: a tiny, fast level family for contract and learnability tests.

A level is a corridor of ``length`` cells with a start cell; walking right to the last cell
gives reward 1 and ends the episode. Observations have the same shape for every level, so one
Q-network can play them all.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from pydantic import Field, ValidationInfo, field_validator

from harness.envs.base import Level, LevelFamily, make_level
from harness.errors import ConfigError
from harness.registry import ENVS, ComponentConfig

FAMILY_ID = "fake/corridor"
LEFT, RIGHT = 0, 1


class FakeCorridorConfig(ComponentConfig):
    """Corridor lengths run from ``min_length`` to ``max_length`` cells (inclusive)."""

    min_length: int = Field(3, ge=2, le=32)
    max_length: int = Field(6, ge=2, le=32)

    @field_validator("max_length")
    @classmethod
    def _not_below_min(cls, value: int, info: ValidationInfo) -> int:
        min_length = info.data.get("min_length")
        if min_length is not None and value < min_length:
            raise ValueError(f"an integer >= min_length = {min_length}")
        return value


class FakeCorridorEnv(gym.Env):
    """Corridor of ``length`` cells; actions 0 = left, 1 = right; the goal is the last cell.

    Observation: float32 one-hot of the position (padded to ``max_length``) followed by a
    one-hot of ``length`` over ``min_length..max_length``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, length: int, start: int, min_length: int, max_length: int) -> None:
        if not min_length <= length <= max_length or not 0 <= start < length - 1:
            raise ValueError(f"corridor length={length}, start={start} does not fit "
                             f"lengths {min_length}..{max_length}")
        self.length = length
        self.start = start
        self.position = start
        size = max_length + (max_length - min_length + 1)
        self._template = np.zeros(size, dtype=np.float32)
        self._template[max_length + length - min_length] = 1.0
        self.observation_space = gym.spaces.Box(0.0, 1.0, (size,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)

    def _observe(self) -> np.ndarray:
        obs = self._template.copy()
        obs[self.position] = 1.0
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Put the agent on the start cell."""
        super().reset(seed=seed)
        self.position = self.start
        return self._observe(), {"success": False}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Move one cell; reaching the last cell pays 1.0 and terminates."""
        step = 1 if action == RIGHT else -1
        self.position = min(max(self.position + step, 0), self.length - 1)
        success = self.position == self.length - 1
        return self._observe(), 1.0 if success else 0.0, success, False, {"success": success}


@ENVS.register(FAMILY_ID, config=FakeCorridorConfig)
class FakeCorridorFamily(LevelFamily):
    """Corridor levels (length, start cell) for tests: tiny, fast, learnable in seconds.

    Split ``iid``: every (length, start) pair with ``0 <= start <= length - 2`` forms one pool;
    the train levels are a random subset and the test levels a random subset of the rest.
    """

    family_id: ClassVar[str] = FAMILY_ID
    splits: ClassVar[tuple[str, ...]] = ("iid",)
    has_success: ClassVar[bool] = True
    reference_return: ClassVar[float] = 1.0
    # The smallest corridor config (min_length = max_length = 2) observes 3 dims.
    trigger_dims: ClassVar[int | None] = 3
    num_actions: ClassVar[int | None] = 2

    config: FakeCorridorConfig

    @property
    def max_episode_steps(self) -> int:  # type: ignore[override]
        """Twice the longest corridor: room for detours, short enough to fail fast."""
        return 2 * self.config.max_length

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Partition the (length, start) pool into disjoint random train and test subsets."""
        pool = [(length, start)
                for length in range(self.config.min_length, self.config.max_length + 1)
                for start in range(length - 1)]
        if train_levels > len(pool) - 1:
            raise ConfigError("train_levels", train_levels,
                              f"at most {len(pool) - 1}: the corridor pool has {len(pool)} "
                              "levels and test needs at least one",
                              hint="raise max_length or lower min_length")
        if train_levels + test_levels > len(pool):
            raise ConfigError("test_levels", test_levels,
                              f"at most {len(pool) - train_levels}: the corridor pool has "
                              f"{len(pool)} levels and train uses {train_levels}",
                              hint="raise max_length or lower min_length")
        order = train_rng.permutation(len(pool))
        train = [pool[i] for i in order[:train_levels]]
        rest = order[train_levels:]
        test = [pool[i] for i in test_rng.choice(rest, size=test_levels, replace=False)]
        return [self._level(*c) for c in train], [self._level(*c) for c in test]

    def make_env(self, level: Level) -> gym.Env:
        """The level's corridor, truncated at ``2 * max_length`` steps."""
        self._check_level(level)
        env = FakeCorridorEnv(level.params["length"], level.params["start"],
                              self.config.min_length, self.config.max_length)
        return gym.wrappers.TimeLimit(env, max_episode_steps=self.max_episode_steps)

    def _level(self, length: int, start: int) -> Level:
        return make_level(self.family_id, {"length": length, "start": start},
                          f"len={length},start={start}")
