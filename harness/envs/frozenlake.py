"""``gymnasium/frozenlake-maps``: FrozenLake levels that are random N×N maps (G6).

FrozenLake-v1 observes only the state index, so a map would be an unobserved context and
zero-shot generalisation to new maps ill-posed; :class:`FrozenLakeMapEnv` therefore observes the
whole map as a one-hot grid. Its episode limit scales with the map (4·N² steps) instead of
FrozenLake-v1's fixed 100.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv
from gymnasium.utils import seeding
from pydantic import Field, ValidationInfo, field_validator

from harness.envs.base import Level, LevelFamily, make_level
from harness.errors import ConfigError
from harness.registry import ENVS, ComponentConfig

FAMILY_ID = "gymnasium/frozenlake-maps"
# Observation channels, in this order, each an N×N plane flattened row-major.
CHANNELS: tuple[str, ...] = ("frozen_or_start", "hole", "goal", "agent")
# Draw budget per requested map: generous for any count the map space can hold, yet bounded
# so an impossible request fails in well under a second instead of looping.
_DRAWS_PER_LEVEL = 20
_EXTRA_DRAWS = 200
_DEFAULT_TEST_P_OFFSET = 0.1
_MOVES = ((1, 0), (0, 1), (-1, 0), (0, -1))


def is_solvable(rows: Sequence[str]) -> bool:
    """Whether the goal ``G`` can be reached from the start ``S`` without entering a hole ``H``.

    Breadth-first search over the 4-neighbourhood; moves off the board are not allowed.
    """
    size_r, size_c = len(rows), len(rows[0])
    start = next((r, c) for r, row in enumerate(rows) for c, cell in enumerate(row) if cell == "S")
    seen = {start}
    frontier = deque([start])
    while frontier:
        r, c = frontier.popleft()
        if rows[r][c] == "G":
            return True
        for dr, dc in _MOVES:
            nr, nc = r + dr, c + dc
            if 0 <= nr < size_r and 0 <= nc < size_c and (nr, nc) not in seen \
                    and rows[nr][nc] != "H":
                seen.add((nr, nc))
                frontier.append((nr, nc))
    return False


def draw_map(size: int, p_frozen: float, seed: int) -> list[str] | None:
    """One attempt of ``generate_random_map(size, p_frozen, seed)``; None when unsolvable.

    ``generate_random_map`` redraws until its map is valid, which never ends for a low
    ``p_frozen`` on a large board. This makes exactly its first draw (same generator, same
    calls), so a solvable result equals ``generate_random_map(size, p_frozen, seed)``.
    """
    rng, _ = seeding.np_random(seed)
    board = rng.choice(["F", "H"], (size, size), p=[p_frozen, 1.0 - p_frozen])
    board[0][0] = "S"
    board[-1][-1] = "G"
    rows = ["".join(row) for row in board]
    return rows if is_solvable(rows) else None


class FrozenLakeMapsConfig(ComponentConfig):
    """Map generator settings.

    ``test_p_frozen`` (frozen-tile probability of the extrapolation split's test maps)
    defaults to ``p_frozen - 0.1``, i.e. more holes.
    """

    size: int = Field(4, ge=3, le=12)
    p_frozen: float = Field(0.8, gt=0.0, lt=1.0)
    is_slippery: bool = False
    test_p_frozen: float | None = Field(None, gt=0.0, lt=1.0, validate_default=True)

    @field_validator("test_p_frozen")
    @classmethod
    def _resolve_test_p_frozen(cls, value: float | None, info: ValidationInfo) -> float | None:
        p_frozen = info.data.get("p_frozen")
        if p_frozen is None:
            # p_frozen already failed and reports its own error.
            return value
        if value is None:
            value = round(p_frozen - _DEFAULT_TEST_P_OFFSET, 12)
            if value <= 0.0:
                raise ValueError(
                    f"an explicit value in (0, 1): the default p_frozen - 0.1 = {value} is not "
                    "a probability"
                )
        if value == p_frozen:
            raise ValueError(f"a value in (0, 1) other than p_frozen = {p_frozen}")
        return value


class FrozenLakeMapEnv(FrozenLakeEnv):
    """FrozenLake on a given map whose observation shows the map and the agent.

    Observation: float32 vector of length 4·N·N, the planes of :data:`CHANNELS` (frozen or
    start, hole, goal, agent) each flattened row-major; reshape to ``(4, N, N)`` for a CNN.
    Rewards are floats; ``info["success"]`` is True on the step that reaches the goal.
    """

    def __init__(self, rows: Sequence[str], is_slippery: bool,
                 render_mode: str | None = None) -> None:
        super().__init__(render_mode=render_mode, desc=list(rows), is_slippery=is_slippery)
        cells = self.desc.ravel()
        self._cells = cells.size
        self._is_goal = cells == b"G"
        # The three map planes never change within a level, so observations start from a
        # copy of this template and only set the agent's cell.
        self._template = np.concatenate([
            (cells == b"F") | (cells == b"S"), cells == b"H", self._is_goal,
            np.zeros(self._cells, dtype=bool),
        ]).astype(np.float32)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (len(CHANNELS) * self._cells,),
                                                dtype=np.float32)

    def _observe(self, state: int) -> np.ndarray:
        obs = self._template.copy()
        obs[3 * self._cells + state] = 1.0
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset to the start cell."""
        state, info = super().reset(seed=seed, options=options)
        info["success"] = False
        return self._observe(state), info

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Move; ``info["success"]`` marks the transition into the goal."""
        was_at_goal = bool(self._is_goal[self.s])
        state, reward, terminated, truncated, info = super().step(action)
        info["success"] = bool(self._is_goal[state]) and not was_at_goal
        return self._observe(state), float(reward), terminated, truncated, info


class FrozenLakeMapsVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` FrozenLake envs stepped together in numpy, each drawing a map per episode.

    The dynamics are the level envs' own transition tables (``FrozenLakeEnv.P``: next state,
    probability, reward, termination for every state and action, so slippery maps are exact
    too), stacked into arrays; observations are those of :class:`FrozenLakeMapEnv`. Episodes
    are truncated at ``max_episode_steps`` like ``TimeLimit``; autoreset is same-step
    (``info["final_obs"]``).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, envs: Sequence[FrozenLakeMapEnv], num_envs: int,
                 max_episode_steps: int) -> None:
        first = envs[0]
        cells = first.observation_space.shape[0] // len(CHANNELS)
        outcomes = max(len(t) for env in envs for row in env.P.values() for t in row.values())
        shape = (len(envs), cells, 4, outcomes)
        self._next = np.zeros(shape, dtype=np.int64)
        self._prob = np.zeros(shape)
        self._reward = np.zeros(shape, dtype=np.float32)
        self._terminal = np.zeros(shape, dtype=bool)
        for lv, env in enumerate(envs):
            for state, row in env.P.items():
                for action, transitions in row.items():
                    for k, (prob, nxt, reward, terminal) in enumerate(transitions):
                        self._next[lv, state, action, k] = nxt
                        self._prob[lv, state, action, k] = prob
                        self._reward[lv, state, action, k] = reward
                        self._terminal[lv, state, action, k] = terminal
        self._cum_prob = self._prob.cumsum(axis=-1)
        self._template = np.stack([env._template for env in envs])
        self._is_goal = np.stack([env._is_goal for env in envs])
        self._start = np.array([int(np.argmax(env.initial_state_distrib)) for env in envs])
        self._cells = cells
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = gym.vector.utils.batch_space(first.observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(first.action_space, num_envs)
        self.level_index = np.zeros(num_envs, dtype=np.int64)
        self._state = np.zeros(num_envs, dtype=np.int64)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._rows = np.arange(num_envs)

    def _start_episodes(self, envs: np.ndarray) -> None:
        self.level_index[envs] = self.np_random.integers(len(self._start), size=envs.size)
        self._state[envs] = self._start[self.level_index[envs]]
        self._steps[envs] = 0

    def _observe(self) -> np.ndarray:
        obs = self._template[self.level_index]
        obs[self._rows, 3 * self._cells + self._state] = 1.0
        return obs

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed, options=options)
        self._start_episodes(self._rows)
        return self._observe(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                  dict[str, Any]]:
        level, state = self.level_index, self._state
        actions = np.asarray(actions, dtype=np.int64)
        cum = self._cum_prob[level, state, actions]                       # [E, K]
        pick = (self.np_random.random((self.num_envs, 1)) >= cum).sum(axis=1)
        pick = np.minimum(pick, cum.shape[1] - 1)
        index = (level, state, actions, pick)
        nxt = self._next[index]
        reward = self._reward[index]
        terminated = self._terminal[index]
        success = self._is_goal[level, nxt] & ~self._is_goal[level, state]
        self._state = nxt
        self._steps += 1
        truncated = self._steps >= self.max_episode_steps
        obs = self._observe()
        info: dict[str, Any] = {"success": success, "_success": np.ones(self.num_envs, bool)}
        done = terminated | truncated
        if done.any():
            ended = np.flatnonzero(done)
            final_obs = np.empty(self.num_envs, dtype=object)
            final_obs[ended] = list(obs[ended])
            self._start_episodes(ended)
            obs = self._observe()
            info.update({"final_obs": final_obs, "_final_obs": done})
        return obs, reward, terminated, truncated, info


@ENVS.register(FAMILY_ID, config=FrozenLakeMapsConfig)
class FrozenLakeMapsFamily(LevelFamily):
    """FrozenLake levels that are distinct, solvable random maps, observed as one-hot grids.

    Splits (maps from :func:`draw_map` with per-map seeds from the split's streams; unsolvable
    maps, repeats and test maps equal to a training map are skipped):

    - ``iid``: train and test maps with ``p_frozen``.
    - ``extrapolation``: train maps with ``p_frozen``, test maps with ``test_p_frozen``.
    """

    family_id: ClassVar[str] = FAMILY_ID
    splits: ClassVar[tuple[str, ...]] = ("iid", "extrapolation")
    has_success: ClassVar[bool] = True
    reference_return: ClassVar[float] = 1.0
    # A trigger marks grid cells: the smallest map (size 3) observes 4 channels x 9 cells.
    trigger_dims: ClassVar[int | None] = 36
    num_actions: ClassVar[int | None] = 4

    config: FrozenLakeMapsConfig

    @property
    def max_episode_steps(self) -> int:  # type: ignore[override]
        """4·N² steps: enough to cross any N×N map by a winding path."""
        return 4 * self.config.size**2

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Draw distinct solvable maps as the class docstring defines each split."""
        test_p = self.config.p_frozen if split == "iid" else self.config.test_p_frozen
        assert test_p is not None  # resolved by the config validator
        # Test maps first, so that a sweep over train_levels keeps the same held-out maps (and
        # nested training sets); training maps then skip every held-out map.
        test = self._distinct_maps(test_rng, test_p, test_levels, "test_levels", exclude=set())
        train = self._distinct_maps(train_rng, self.config.p_frozen, train_levels,
                                    "train_levels", exclude={tuple(rows) for _, rows in test})
        return [self._level(*m) for m in train], [self._level(*m) for m in test]

    def make_env(self, level: Level) -> gym.Env:
        """FrozenLake on the level's map, truncated at 4·N² steps."""
        self._check_level(level)
        rows = level.params["map"]
        if len(rows) != self.config.size:
            raise ValueError(f"level {level.label!r} is {len(rows)}x{len(rows)}; this family "
                             f"config has size={self.config.size}")
        env = FrozenLakeMapEnv(rows, is_slippery=level.params["is_slippery"])
        return gym.wrappers.TimeLimit(env, max_episode_steps=self.max_episode_steps)

    def make_vector_env(self, levels: Sequence[Level], num_envs: int) -> gym.vector.VectorEnv:
        """A native numpy vector env over ``levels`` (see FrozenLakeMapsVectorEnv)."""
        envs = [self.make_env(level).unwrapped for level in levels]
        return FrozenLakeMapsVectorEnv(envs, num_envs, self.max_episode_steps)

    def _level(self, seed: int, rows: list[str]) -> Level:
        params = {"map": rows, "is_slippery": self.config.is_slippery}
        return make_level(FAMILY_ID, params, f"map#{seed}")

    def _distinct_maps(
        self, rng: np.random.Generator, p_frozen: float, count: int, path: str,
        exclude: set[tuple[str, ...]],
    ) -> list[tuple[int, list[str]]]:
        size = self.config.size
        seen = set(exclude)
        found: list[tuple[int, list[str]]] = []
        draws = _DRAWS_PER_LEVEL * count + _EXTRA_DRAWS
        for _ in range(draws):
            seed = int(rng.integers(2**31))
            rows = draw_map(size, p_frozen, seed)
            if rows is None or tuple(rows) in seen:
                continue
            seen.add(tuple(rows))
            found.append((seed, rows))
            if len(found) == count:
                return found
        raise ConfigError(
            path, count,
            f"at most {len(found)}: {draws} draws found only {len(found)} distinct solvable "
            f"{size}x{size} maps with p_frozen={p_frozen}"
            + (" not already used for training" if exclude else ""),
            hint="request fewer levels, or raise size or the frozen-tile probability",
        )
