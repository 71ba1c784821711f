"""``gymnasium/cartpole-physics``: CartPole levels that differ in their physics (G1).

A level is a physics vector (half pole length, pole mass, cart mass, gravity, push force).
Training ranges default to Packer et al. 2018's R ranges ("Assessing Generalization in Deep
Reinforcement Learning", arXiv:1810.12282) and the outer ranges to their E ranges.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv, CartPoleVectorEnv
from pydantic import BeforeValidator, ValidationInfo, field_validator

from harness.envs.base import Level, LevelFamily, make_level
from harness.envs.factor_splits import FACTOR_SPLITS, OuterRangeFactor, draw_factor_levels
from harness.registry import ENVS, ComponentConfig

FAMILY_ID = "gymnasium/cartpole-physics"
FACTORS: tuple[str, ...] = ("length", "masspole", "masscart", "gravity", "force_mag")
_LABEL_KEYS = {"length": "len", "masspole": "mp", "masscart": "mc", "gravity": "g",
               "force_mag": "f"}


# TOML has arrays, not tuples: accept a list for a (low, high) pair, then validate strictly.
Range = Annotated[tuple[float, float],
                  BeforeValidator(lambda v: tuple(v) if isinstance(v, list) else v)]


class CartPolePhysicsConfig(ComponentConfig):
    """Per-factor ranges as ``(low, high)``.

    ``<factor>`` is the training range; ``<factor>_outer`` bounds the extrapolation range, which
    is ``[outer_low, low) ∪ (high, outer_high]``.
    """

    length: Range = (0.25, 0.75)
    masspole: Range = (0.05, 0.5)
    masscart: Range = (0.5, 1.5)
    gravity: Range = (8.8, 10.8)
    force_mag: Range = (5.0, 15.0)
    length_outer: Range = (0.05, 1.0)
    masspole_outer: Range = (0.01, 1.0)
    masscart_outer: Range = (0.25, 2.0)
    gravity_outer: Range = (7.0, 12.8)
    force_mag_outer: Range = (1.0, 20.0)

    @field_validator(*FACTORS)
    @classmethod
    def _positive_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        low, high = value
        if not 0.0 < low < high:
            raise ValueError("a range [low, high] with 0 < low < high")
        return value

    @field_validator(*(f"{name}_outer" for name in FACTORS))
    @classmethod
    def _outer_range(cls, value: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        low, high = value
        factor = info.field_name.removesuffix("_outer") if info.field_name else ""
        train = info.data.get(factor)
        if train is None:
            # The training range already failed and reports its own error.
            return value
        if not 0.0 < low < train[0] or not high > train[1]:
            raise ValueError(
                f"a range [low, high] with 0 < low < {train[0]} and high > {train[1]} "
                f"(strictly around the training range {factor} = {list(train)})"
            )
        return value

    def train_range(self, factor: str) -> tuple[float, float]:
        """The training range of ``factor``."""
        return getattr(self, factor)

    def outer_range(self, factor: str) -> tuple[float, float]:
        """The outer bounds of ``factor``'s extrapolation range."""
        return getattr(self, f"{factor}_outer")


class CartPolePhysicsEnv(CartPoleEnv):
    """CartPole with given physics; derived masses are recomputed (G1 pitfall).

    Gymnasium's CartPoleEnv computes ``total_mass`` and ``polemass_length`` once in its
    constructor, so assigning ``masspole`` or ``length`` afterwards silently keeps the old
    dynamics. This class sets every factor through :meth:`set_physics`, which recomputes them.
    """

    def __init__(
        self,
        length: float,
        masspole: float,
        masscart: float,
        gravity: float,
        force_mag: float,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(render_mode=render_mode)
        self.set_physics(length=length, masspole=masspole, masscart=masscart, gravity=gravity,
                         force_mag=force_mag)

    def set_physics(
        self, *, length: float, masspole: float, masscart: float, gravity: float,
        force_mag: float,
    ) -> None:
        """Set the five factors and the quantities CartPoleEnv derives from them."""
        self.length = float(length)
        self.masspole = float(masspole)
        self.masscart = float(masscart)
        self.gravity = float(gravity)
        self.force_mag = float(force_mag)
        self.total_mass = self.masspole + self.masscart
        self.polemass_length = self.masspole * self.length


class CartPolePhysicsVectorEnv(CartPoleVectorEnv):
    """``num_envs`` CartPoles stepped together as numpy arrays, each with its own level.

    gymnasium's ``CartPoleVectorEnv`` dynamics with the physics attributes turned into
    per-env arrays (the equations broadcast); every episode start draws a level uniformly from
    ``levels`` with ``self.np_random``. Autoreset is same-step: an env that ended is reset in
    the same call and its final observation is in ``info["final_obs"]``. Stepping 8 envs costs
    a few µs instead of a ``SyncVectorEnv`` round of Python calls.
    """

    metadata = {**CartPoleVectorEnv.metadata, "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, levels: Sequence[Level], num_envs: int, max_episode_steps: int) -> None:
        super().__init__(num_envs=num_envs, max_episode_steps=max_episode_steps)
        self._physics = np.array([[level.params[name] for name in FACTORS] for level in levels])
        self.level_index = np.zeros(num_envs, dtype=np.int64)
        for name in FACTORS:
            setattr(self, name, np.zeros(num_envs))

    def _draw_levels(self, envs: np.ndarray) -> None:
        chosen = self.np_random.integers(len(self._physics), size=envs.size)
        self.level_index[envs] = chosen
        for j, name in enumerate(FACTORS):
            getattr(self, name)[envs] = self._physics[chosen, j]
        # derived quantities, recomputed for the new levels
        self.total_mass = self.masspole + self.masscart
        self.polemass_length = self.masspole * self.length

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = super().reset(seed=seed, options=options)
        self._draw_levels(np.arange(self.num_envs))
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                 dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        done = terminated | truncated
        if done.any():
            ended = np.flatnonzero(done)
            final_obs = np.empty(self.num_envs, dtype=object)
            final_obs[ended] = list(obs[ended])
            # Reset now (same-step), so the parent's next-step reset never fires.
            self.state[:, ended] = self.np_random.uniform(low=self.low, high=self.high,
                                                          size=(4, ended.size))
            self.steps[ended] = 0
            self.prev_done[ended] = False
            self._draw_levels(ended)
            obs = self.state.T.astype(np.float32)
            info = {"final_obs": final_obs, "_final_obs": done}
        return obs, reward, terminated, truncated, info


@ENVS.register(FAMILY_ID, config=CartPolePhysicsConfig)
class CartPolePhysicsFamily(LevelFamily):
    """CartPole levels over pole length, pole mass, cart mass, gravity and force (Packer 2018).

    Splits (every factor is drawn independently and uniformly):

    - ``iid``: train and test from the training ranges.
    - ``interpolation``: each training range is cut into 5 equal stripes; train values come
      from stripes 0, 2, 4 and test values from stripes 1, 3, so test values lie inside the
      training range in sub-intervals no training level uses.
    - ``extrapolation``: train from the training ranges; every test factor lies outside its
      training range, below or above with equal chance, within the outer range.
    - ``combinatorial``: each range has a low and a high half; training levels have at most one
      factor in its high half (every such pattern appears), test levels at least two.
    """

    family_id: ClassVar[str] = FAMILY_ID
    splits: ClassVar[tuple[str, ...]] = FACTOR_SPLITS
    has_success: ClassVar[bool] = False
    reference_return: ClassVar[float] = 500.0
    max_episode_steps: ClassVar[int] = 500
    trigger_dims: ClassVar[int | None] = 4
    num_actions: ClassVar[int | None] = 2

    config: CartPolePhysicsConfig

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Draw physics vectors as the class docstring defines each split."""
        factors = [OuterRangeFactor(name, *self.config.train_range(name),
                                    *self.config.outer_range(name)) for name in FACTORS]
        return draw_factor_levels(factors, split, train_levels, test_levels, train_rng,
                                  test_rng, self._level)

    def make_env(self, level: Level) -> gym.Env:
        """CartPole with the level's physics, truncated at 500 steps."""
        self._check_level(level)
        env = CartPolePhysicsEnv(**{name: level.params[name] for name in FACTORS})
        return gym.wrappers.TimeLimit(env, max_episode_steps=self.max_episode_steps)

    def make_vector_env(self, levels: Sequence[Level], num_envs: int) -> gym.vector.VectorEnv:
        """A native numpy vector env over ``levels`` (see CartPolePhysicsVectorEnv)."""
        for level in levels:
            self._check_level(level)
        return CartPolePhysicsVectorEnv(levels, num_envs, self.max_episode_steps)

    def _level(self, physics: dict[str, float]) -> Level:
        label = ",".join(f"{_LABEL_KEYS[name]}={physics[name]:.3g}" for name in FACTORS)
        return make_level(FAMILY_ID, physics, label)
