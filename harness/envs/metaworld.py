"""Meta-World v3 level families: ``metaworld/ml1-goals``, ``ml1-hidden`` and ``ml10``.

A Meta-World task is (reward function, initial object position, goal position) (Yu et al.,
CoRL 2019, arXiv:1910.10897). In v3 the last two are one vector, ``rand_vec``, drawn from the
task class's randomization box; ``env.set_task(Task)`` freezes it, so every ``reset()`` puts
the object and the goal at the same place. A level is therefore exactly (task name,
``rand_vec``, goal observability), built with :func:`~harness.envs.base.make_level`.

Levels are drawn by Bellwether, not taken from the package's benchmarks: the task class's own
sampler (which also applies the class's rejection rules, e.g. "object and goal at least 15 cm
apart") draws every ``rand_vec`` from the split's seeded generator, the way
``metaworld._make_tasks`` does with the global ``np.random``. This sidesteps the v3 registry
pitfalls: ``gym.make`` of the ML ids fails (only vector entry points are registered),
"ML1-train" silently yields the test tasks (the registration closure binds ``split`` late,
PR #573), and ML25 lists basketball-v3 on both sides. ML10's class lists are read from
``metaworld.env_dict.ML10_V3`` and checked for disjointness.

Every level env is the task class with ``reward_function_version="v2"`` (rewards in [0, 10]
per step), rendering off, 39-d observations cast to float32, the 4-d action Box in [-1, 1]
(Δxyz of the hand, gripper), ``info["success"]`` as a bool (the env's own flag, mostly "the
object within 5 cm of the goal"; for reach the gripper), and a ``TimeLimit`` of
``max_episode_steps`` (Meta-World's 500 by default). Success does not end an episode
(Meta-World's training setting); the evaluation ORs the flag over the episode, like
``metaworld.evaluation``.

``metaworld`` and ``mujoco`` are imported only inside the functions that build envs.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from pydantic import Field, field_validator

from harness.envs.base import Level, LevelFamily, MultiLevelEnv, make_level
from harness.errors import ConfigError, MissingExtraError, did_you_mean
from harness.registry import ENVS, ComponentConfig

ML1_GOALS_ID = "metaworld/ml1-goals"
ML1_HIDDEN_ID = "metaworld/ml1-hidden"
ML10_ID = "metaworld/ml10"

# metaworld.env_dict.ALL_V3_ENVIRONMENTS of metaworld 3.1.1 (tests check the two agree). Kept
# here so that a suite's task name is validated without importing the extra.
V3_TASKS: tuple[str, ...] = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3",
    "button-press-topdown-v3", "button-press-topdown-wall-v3", "button-press-v3",
    "button-press-wall-v3", "coffee-button-v3", "coffee-pull-v3", "coffee-push-v3",
    "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3", "door-open-v3",
    "door-unlock-v3", "drawer-close-v3", "drawer-open-v3", "faucet-close-v3", "faucet-open-v3",
    "hammer-v3", "hand-insert-v3", "handle-press-side-v3", "handle-press-v3",
    "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3", "peg-insert-side-v3",
    "peg-unplug-side-v3", "pick-out-of-hole-v3", "pick-place-v3", "pick-place-wall-v3",
    "plate-slide-back-side-v3", "plate-slide-back-v3", "plate-slide-side-v3", "plate-slide-v3",
    "push-back-v3", "push-v3", "push-wall-v3", "reach-v3", "reach-wall-v3", "shelf-place-v3",
    "soccer-v3", "stick-pull-v3", "stick-push-v3", "sweep-into-v3", "sweep-v3",
    "window-close-v3", "window-open-v3",
)
OBSERVATION_DIMS = 39
# The v2 reward functions are shaped to [0, 10] per step (Meta-World+, arXiv:2505.11289).
MAX_STEP_REWARD = 10.0
DEFAULT_MAX_EPISODE_STEPS = 500
# The extrapolation split holds out a stretch of an x coordinate; one that the task varies by
# less than this (metres) has no region worth holding out.
_MIN_HOLDOUT_WIDTH_M = 0.01
# Draw budget per requested level (rejection sampling in the extrapolation split keeps about
# 30-70% of the draws); bounded so that an impossible request fails fast.
_DRAWS_PER_LEVEL = 20
_EXTRA_DRAWS = 200


def _env_dict() -> Any:
    """``metaworld.env_dict``, imported on first use."""
    try:
        import metaworld.env_dict
    except ImportError as exc:
        raise MissingExtraError("Meta-World (metaworld/*)", "metaworld") from exc
    return metaworld.env_dict


def _metaworld_classes() -> dict[str, type]:
    """Task name -> Sawyer env class (``ALL_V3_ENVIRONMENTS``)."""
    return dict(_env_dict().ALL_V3_ENVIRONMENTS)


def _ml10_class_names() -> tuple[list[str], list[str]]:
    """ML10's training and held-out task classes, as ``metaworld.env_dict.ML10_V3`` lists them."""
    ml10 = _env_dict().ML10_V3
    train, test = list(ml10["train"]), list(ml10["test"])
    shared = sorted(set(train) & set(test))
    # ML25 in metaworld 3.1.1 lists basketball-v3 on both sides; never let that slip through.
    assert not shared, f"metaworld's ML10 lists {shared} as both training and test classes"
    return train, test


def _task_of(level: Level) -> Any:
    """The ``metaworld.Task`` of ``level``: its class, frozen ``rand_vec`` and observability.

    ``Task.data`` is the pickled dict that ``SawyerXYZEnv.set_task`` reads, as
    ``metaworld._encode_task`` writes it.
    """
    from metaworld.types import Task

    name = level.params["task"]
    data = {
        "rand_vec": np.asarray(level.params["rand_vec"], dtype=np.float64),
        "env_cls": _metaworld_classes()[name],
        "partially_observable": not level.params["goal_observable"],
    }
    return Task(env_name=name, data=pickle.dumps(data))


def _build_sawyer(task: str, max_episode_steps: int) -> Any:
    """A fresh Sawyer env of class ``task``: v2 rewards, no rendering."""
    sawyer = _metaworld_classes()[task](reward_function_version="v2", render_mode=None)
    # The env raises once it passes its own limit, so it must equal the TimeLimit's.
    sawyer.max_path_length = max_episode_steps
    return sawyer


class MetaWorldLevelEnv(gym.Wrapper):
    """One Meta-World level on a Sawyer env: fixed task and goal, float32 observations.

    Every ``reset`` sets the level's task again, so several levels of the same class may share
    one Sawyer env (at most one of them running an episode at a time, as in
    :class:`~harness.envs.base.MultiLevelEnv`). ``reset(seed=...)`` seeds the env's generator
    through Meta-World's ``seed``; with the task's ``rand_vec`` frozen the start state does not
    depend on it, so every episode of a level starts from the same object and goal positions.

    ``info["success"]`` is the env's success flag as a bool (False after ``reset``); rewards
    are plain floats.
    """

    def __init__(self, sawyer: Any, task: Any) -> None:
        super().__init__(sawyer)
        self._task = task
        sawyer.set_task(task)
        # set_task recomputes the observation box (the goal's bounds depend on observability);
        # the env's own observation_space attribute keeps the one from its constructor.
        box = sawyer.sawyer_observation_space
        self.observation_space = gym.spaces.Box(box.low.astype(np.float32),
                                                box.high.astype(np.float32), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Set the level's task, seed the env when ``seed`` is given and reset it."""
        sawyer = self.env.unwrapped
        sawyer.set_task(self._task)
        if seed is not None:
            sawyer.seed(seed)  # SawyerXYZEnv.reset ignores its seed argument
        obs, info = self.env.reset(seed=seed, options=options)
        info["success"] = False
        return obs.astype(np.float32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Step the env; ``info["success"]`` becomes a bool."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["success"] = bool(info["success"])
        return obs.astype(np.float32), float(reward), bool(terminated), bool(truncated), info


class _MetaWorldFamily(LevelFamily):
    """What the Meta-World families share: level envs, level drawing, capabilities.

    ``reference_return`` (J_ref of normalized scores) is the v2 reward's upper bound,
    10 per step over the 500-step episode; a family built with another ``max_episode_steps``
    scales it to 10 × that limit. No policy reaches it (the first steps move towards the
    goal): Meta-World's scripted policies score about 4,840 on reach-v3 and 3,950 on push-v3
    (means over 20 goals), so the normalized score of a solved task stays a little under 1.
    """

    action_kind: ClassVar[str] = "continuous"
    has_success: ClassVar[bool] = True
    reference_return: ClassVar[float] = MAX_STEP_REWARD * DEFAULT_MAX_EPISODE_STEPS
    # Observations are 39-d under every config.
    trigger_dims: ClassVar[int | None] = OBSERVATION_DIMS
    goal_observable: ClassVar[bool]

    @classmethod
    def check_extra(cls) -> None:
        """Meta-World must import (the ``metaworld`` extra)."""
        _env_dict()

    def __init__(self, config: ComponentConfig) -> None:
        super().__init__(config)
        self.max_episode_steps = int(config.max_episode_steps)  # type: ignore[attr-defined]
        # J_ref follows the episode length (the class attribute is the 500-step default).
        self.reference_return = MAX_STEP_REWARD * self.max_episode_steps  # type: ignore[misc]

    def make_env(self, level: Level) -> gym.Env:
        """A fresh env for ``level``, truncated at ``max_episode_steps``.

        The level's ``rand_vec`` must satisfy its task class's constraints, as every level
        this family draws does: Meta-World's reset redraws a frozen vector that fails them
        forever.
        """
        self._check_level(level)
        return self._level_env(level, sawyers={})

    def make_vector_env(self, levels: Sequence[Level], num_envs: int) -> gym.vector.VectorEnv:
        """``num_envs`` :class:`MultiLevelEnv` copies in a ``SyncVectorEnv``.

        Each copy builds one Sawyer env per task class and switches goals with ``set_task`` at
        every reset, instead of building one MuJoCo model per level; the episodes are the same
        as on fresh level envs. A step costs far less than an agent's update per frame (an SAC
        update with 256-wide networks; docs/measurements/throughput.md), so worker processes of
        an ``AsyncVectorEnv`` would save little and cost a process and a MuJoCo model per env.
        """
        for level in levels:
            self._check_level(level)

        def make() -> gym.Env:
            sawyers: dict[str, Any] = {}  # task name -> Sawyer env, shared by this copy's levels
            return MultiLevelEnv(partial(self._level_env, sawyers=sawyers), levels)

        return gym.vector.SyncVectorEnv([make] * num_envs,
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def _level_env(self, level: Level, sawyers: dict[str, Any]) -> gym.Env:
        task = level.params["task"]
        if level.params["goal_observable"] is not self.goal_observable:
            raise ValueError(f"level {level.label!r} has goal_observable="
                             f"{level.params['goal_observable']}; {self.family_id!r} has "
                             f"{self.goal_observable}")
        if task not in sawyers:
            sawyers[task] = _build_sawyer(task, self.max_episode_steps)
        env = MetaWorldLevelEnv(sawyers[task], _task_of(level))
        return gym.wrappers.TimeLimit(env, max_episode_steps=self.max_episode_steps)

    def _draw_task_levels(
        self,
        task: str,
        rng: np.random.Generator,
        count: int,
        path: str,
        exclude: set[str],
        accept: Callable[[np.ndarray], bool],
        sampler: Any,
    ) -> list[Level]:
        """``count`` distinct levels of ``task`` whose ``rand_vec`` passes ``accept``.

        Each reset of ``sampler`` (see :func:`_goal_sampler`) draws a ``rand_vec`` uniformly
        from the task's randomization box with ``rng`` and redraws it until the class's
        constraints hold; the accepted vector (``_last_rand_vec``) is what the level freezes.
        Fingerprints in ``exclude`` (and repeats) are skipped.

        Raises:
            ConfigError: at ``path`` when the draw budget finds fewer than ``count`` levels.
        """
        sampler.np_random = rng
        seen = set(exclude)
        levels: list[Level] = []
        draws = _DRAWS_PER_LEVEL * count + _EXTRA_DRAWS
        for _ in range(draws):
            sampler.reset()
            rand_vec = np.array(sampler._last_rand_vec, dtype=np.float64)
            if not accept(rand_vec):
                continue
            goal = np.asarray(sampler._target_pos, dtype=np.float64)
            level = make_level(
                self.family_id,
                {"task": task, "rand_vec": rand_vec, "goal_observable": self.goal_observable},
                f"{task} goal=({goal[0]:.3f},{goal[1]:.3f},{goal[2]:.3f})",
            )
            if level.fingerprint in seen:
                continue
            seen.add(level.fingerprint)
            levels.append(level)
            if len(levels) == count:
                return levels
        raise ConfigError(path, count, f"at most {len(levels)}: {draws} draws of {task} gave only "
                          f"{len(levels)} distinct levels of this split",
                          hint="request fewer levels")


def _any_rand_vec(rand_vec: np.ndarray) -> bool:
    return True


def _goal_sampler(task: str) -> Any:
    """A Sawyer env of ``task`` whose resets draw a new ``rand_vec`` from ``np_random``.

    Mirrors ``metaworld._make_tasks`` (unfrozen ``rand_vec``, ``_set_task_called``), with
    ``seeded_rand_vec`` so that draws come from the env's generator instead of the global one.
    """
    sampler = _metaworld_classes()[task](render_mode=None)
    sampler._freeze_rand_vec = False
    sampler.seeded_rand_vec = True
    sampler._set_task_called = True
    return sampler


def _holdout_coordinate(task: str, sampler: Any) -> int:
    """Index in ``rand_vec`` of the x coordinate that the extrapolation split holds out.

    ``rand_vec`` is one or two xyz positions (object, then goal where the task randomizes
    it); this is the x of the last of them whose range spans at least 1 cm: the goal's x
    where the goal is randomized, else the object's (which the goal follows in most tasks).

    Raises:
        ConfigError: (path ``split``) when no position varies enough in x.
    """
    box = sampler._random_reset_space
    for index in range(len(box.low) - 3, -1, -3):
        if box.high[index] - box.low[index] >= _MIN_HOLDOUT_WIDTH_M:
            return index
    raise ConfigError(
        "split", "extrapolation", "iid (the only split of this task)",
        given_repr=f"'extrapolation' for {task}, whose randomized positions vary by less than "
                   f"{_MIN_HOLDOUT_WIDTH_M * 100:.0f} cm in x",
    )


class MetaWorldML1Config(ComponentConfig):
    """One Meta-World v3 task class.

    ``holdout_fraction`` is the share of the held-out x range in the extrapolation split.
    """

    task: str = "reach-v3"
    max_episode_steps: int = Field(DEFAULT_MAX_EPISODE_STEPS, ge=1, le=100_000)
    holdout_fraction: float = Field(0.3, gt=0.0, lt=1.0)

    @field_validator("task")
    @classmethod
    def _known_task(cls, value: str) -> str:
        if value not in V3_TASKS:
            suggestion = did_you_mean(value, V3_TASKS)
            hint = f"; did you mean {suggestion!r}?" if suggestion else ""
            raise ValueError(f"a Meta-World v3 task: {', '.join(V3_TASKS)}{hint}")
        return value


class _MetaWorldML1Family(_MetaWorldFamily):
    """Goals of one task class (ML1); the two registered variants differ in goal observability.

    Splits (every ``rand_vec`` comes from the task class's own sampler, see
    :meth:`_draw_task_levels`):

    - ``iid``: train and test goals i.i.d. from the task's range, like ML1's train and test
      tasks (which are two seeds of the same sampler).
    - ``extrapolation``: a held-out region of the workspace. With x the coordinate of
      :func:`_holdout_coordinate` (the goal's x where the task randomizes the goal, else the
      object's) and [low, high] its range, test levels have x >= high - holdout_fraction ·
      (high - low) and training levels have x below that cut. Tasks that randomize no x by 1 cm
      or more (e.g. window-close-v3) reject this split.
    """

    splits: ClassVar[tuple[str, ...]] = ("iid", "extrapolation")

    config: MetaWorldML1Config

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Draw goals of ``config.task`` as the class docstring defines each split."""
        task = self.config.task
        sampler = _goal_sampler(task)
        try:
            train_side: Callable[[np.ndarray], bool] = _any_rand_vec
            test_side = _any_rand_vec
            if split == "extrapolation":
                index = _holdout_coordinate(task, sampler)
                low = sampler._random_reset_space.low[index]
                high = sampler._random_reset_space.high[index]
                cut = high - self.config.holdout_fraction * (high - low)
                train_side = lambda rand_vec: bool(rand_vec[index] < cut)
                test_side = lambda rand_vec: bool(rand_vec[index] >= cut)
            # Held-out goals first, so that a sweep over train_levels keeps the same test set;
            # training goals then skip every held-out one.
            test = self._draw_task_levels(task, test_rng, test_levels, "test_levels", set(),
                                          test_side, sampler)
            train = self._draw_task_levels(task, train_rng, train_levels, "train_levels",
                                           {level.fingerprint for level in test}, train_side,
                                           sampler)
        finally:
            sampler.close()
        return train, test


@ENVS.register(ML1_GOALS_ID, config=MetaWorldML1Config)
class MetaWorldML1GoalsFamily(_MetaWorldML1Family):
    """Meta-World ML1 goals of one task class, goal position visible (obs[36:39]).

    Multi-task style (MT1): the policy can read the goal, so held-out goals test goal-
    conditioned generalization. Splits: ``iid``, ``extrapolation`` (see the base class).
    """

    family_id: ClassVar[str] = ML1_GOALS_ID
    goal_observable: ClassVar[bool] = True


@ENVS.register(ML1_HIDDEN_ID, config=MetaWorldML1Config)
class MetaWorldML1HiddenFamily(_MetaWorldML1Family):
    """Meta-World ML1 goals of one task class, goal hidden (obs[36:39] = 0, as in ML1).

    Partially observable: a memoryless policy cannot know the goal (for reach nothing in the
    observation reveals it; for push the object's start does not either), so held-out success
    measures the ceiling of zero-shot robustness without adaptation. Splits: ``iid``,
    ``extrapolation`` (see the base class).
    """

    family_id: ClassVar[str] = ML1_HIDDEN_ID
    goal_observable: ClassVar[bool] = False


class MetaWorldML10Config(ComponentConfig):
    """ML10 levels; only the episode limit is configurable."""

    max_episode_steps: int = Field(DEFAULT_MAX_EPISODE_STEPS, ge=1, le=100_000)


@ENVS.register(ML10_ID, config=MetaWorldML10Config)
class MetaWorldML10Family(_MetaWorldFamily):
    """Meta-World ML10: train on 10 task classes, test on 5 held-out classes (goal hidden).

    Split ``classes``: training levels come from ML10's training classes (reach, push,
    pick-place, door-open, drawer-close, button-press-topdown, peg-insert-side, window-open,
    sweep, basketball), test levels from its held-out classes (drawer-open, door-close,
    shelf-place, sweep-into, lever-pull). ``train_levels`` (``test_levels``) is the total over
    the classes: each class gets ``n // k`` levels and a seeded choice of ``n % k`` classes one
    more, so ``train_levels=50`` is 5 goals per class; with fewer levels than classes only a
    seeded subset of the classes appears.

    As in ML10 the goal is hidden and there is no task id: a one-hot id cannot name a class
    never seen in training, and Meta-World's ML benchmarks add none (only its MT envs have a
    ``OneHotWrapper``). Every class shares the 39-d observation space, so one network reads all.
    """

    family_id: ClassVar[str] = ML10_ID
    splits: ClassVar[tuple[str, ...]] = ("classes",)
    goal_observable: ClassVar[bool] = False

    config: MetaWorldML10Config

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Draw goals of ML10's training and held-out classes (class docstring)."""
        train_classes, test_classes = _ml10_class_names()
        test = self._draw_classes(test_classes, test_levels, test_rng, "test_levels")
        train = self._draw_classes(train_classes, train_levels, train_rng, "train_levels")
        return train, test

    def _draw_classes(self, classes: list[str], count: int, rng: np.random.Generator,
                      path: str) -> list[Level]:
        per_class = np.full(len(classes), count // len(classes))
        per_class[rng.permutation(len(classes))[: count % len(classes)]] += 1
        levels: list[Level] = []
        for task, n in zip(classes, per_class):
            if not n:
                continue
            sampler = _goal_sampler(task)
            try:
                levels += self._draw_task_levels(task, rng, int(n), path, set(), _any_rand_vec,
                                                 sampler)
            finally:
                sampler.close()
        return levels
