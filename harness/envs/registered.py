"""``gymnasium/seeds`` and ``gymnasium/params``: levels over any registered gymnasium env.

Both families build their envs with ``gym.make(env_id, **kwargs)``, so they work with every id
in gymnasium's registry: the built-in ones, those of installed packages, and a user's own.
``env_id = "module:EnvId"`` imports ``module`` first (gymnasium's own syntax), so an env that a
local module registers is found in every process, spawn-started workers included, as long as
the module is importable there (installed, or on ``PYTHONPATH``).

- ``gymnasium/seeds``: a level is a reset seed, as a Procgen level is its ``start_level``
  seed. Every episode of a level starts with ``reset(seed=<level seed>)``, so the level fixes
  the initial state; the env's generator is then reseeded from the episode's own seed, so
  stochastic transitions still differ between episodes. Training seeds are drawn from
  ``[0, 2^30)`` with the training stream, held-out seeds from ``[2^30, 2^31)`` with the test
  stream; :class:`~harness.envs.base.Split` checks by fingerprint that they are disjoint.
- ``gymnasium/params``: a level is a set of ``gym.make`` keyword values drawn from ``grid``,
  with the splits of :mod:`harness.envs.factor_splits` (those of ``cartpole-physics``).

What an agent sees: observations that are a 1-d ``Box`` (cast to float32) or ``Discrete``
(one-hot float32 vectors); actions that are ``Discrete`` (discrete agents) or a 1-d ``Box``
with finite bounds (continuous agents), rescaled to ``[-1, 1]``. Any other space is refused
when the suite is validated, which builds the env once per distinct keyword set.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
import json
import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, ClassVar

import gymnasium as gym
import numpy as np
from pydantic import AfterValidator, Field, JsonValue, ValidationInfo, field_validator

from harness.envs.base import Level, LevelFamily, MultiLevelEnv, make_level
from harness.envs.factor_splits import (
    FACTOR_SPLITS,
    ChoiceFactor,
    Factor,
    RangeFactor,
    draw_distinct_levels,
    draw_factor_levels,
)
from harness.errors import ConfigError
from harness.registry import ENVS, ComponentConfig

SEEDS_ID = "gymnasium/seeds"
PARAMS_ID = "gymnasium/params"
SEED_SPACE = 2**31
"""Level seeds lie in ``[0, SEED_SPACE)``: the lower half trains, the upper half is held out."""
_TEST_SEED_START = SEED_SPACE // 2
# gym.make's own keywords: they configure the wrappers gym.make adds, not the env.
_MAKE_KEYWORDS = frozenset({"max_episode_steps", "disable_env_checker"})
# An integer range { low, high } becomes the list low..high; beyond this many values a float
# range says what is meant more cheaply.
_MAX_INTEGER_VALUES = 10_000
SUPPORTED_SPACES = ("observations: a 1-d Box (vector) or Discrete; actions: Discrete or a 1-d "
                    "Box with finite bounds")


def resolve_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    """The registered spec of ``env_id``; ``module:EnvId`` imports ``module`` first.

    Raises:
        ValueError: when the module does not import or no env has that id (gymnasium's own
            message, with its did-you-mean).
    """
    module, _, name = env_id.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except Exception as exc:  # noqa: BLE001  any failure of the user's module
            raise ValueError(f"module {module!r} of {env_id!r} does not import: "
                             f"{type(exc).__name__}: {exc}") from None
    try:
        return gym.spec(name)
    except gym.error.Error as exc:
        raise ValueError(f"no gymnasium env {name!r} is registered: {exc}") from None


def env_keywords(spec: gym.envs.registration.EnvSpec) -> frozenset[str] | None:
    """The keywords the env's entry point accepts; None when it takes ``**kwargs`` (or its
    signature cannot be read), so that any keyword may be right."""
    try:
        creator = (spec.entry_point if callable(spec.entry_point)
                   else gym.envs.registration.load_env_creator(spec.entry_point))
        parameters = inspect.signature(creator).parameters.values()
    except (TypeError, ValueError, ImportError, AttributeError):
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return None
    return frozenset(p.name for p in parameters
                     if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                   inspect.Parameter.KEYWORD_ONLY))


def unsupported_space(observation_space: gym.Space, action_space: gym.Space) -> str | None:
    """Which of the two spaces agents cannot use, as text naming it; None when both are fine."""
    if not (isinstance(observation_space, gym.spaces.Discrete)
            or isinstance(observation_space, gym.spaces.Box)
            and len(observation_space.shape) == 1):
        return f"observation space {observation_space}"
    if isinstance(action_space, gym.spaces.Discrete):
        return None
    if isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1 \
            and np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high)):
        return None
    return f"action space {action_space}"


def adapted_env(env_id: str, kwargs: Mapping[str, Any]) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` without its time limit, in the spaces agents use.

    A float32 1-d Box observation passes through, another dtype is cast to float32, a
    ``Discrete`` one becomes a one-hot float32 vector; a ``Discrete`` action space is shifted to
    start at 0 and a Box one is rescaled to ``[-1, 1]``; rewards are floats. Callers add the
    ``TimeLimit``.
    """
    spec = dataclasses.replace(resolve_spec(env_id), max_episode_steps=None)
    env = gym.make(spec, **kwargs)
    observations = env.observation_space
    if isinstance(observations, gym.spaces.Discrete):
        n, start = int(observations.n), int(observations.start)

        def one_hot(obs: Any) -> np.ndarray:
            vector = np.zeros(n, dtype=np.float32)  # a new array each step, never a view
            vector[int(obs) - start] = 1.0
            return vector

        env = gym.wrappers.TransformObservation(env, one_hot, gym.spaces.Box(0.0, 1.0, (n,),
                                                                             dtype=np.float32))
    elif isinstance(observations, gym.spaces.Box) and observations.dtype != np.float32:
        env = gym.wrappers.DtypeObservation(env, np.float32)
    actions = env.action_space
    if isinstance(actions, gym.spaces.Discrete) and int(actions.start) != 0:
        start = int(actions.start)
        env = gym.wrappers.TransformAction(env, lambda a: int(a) + start,
                                           gym.spaces.Discrete(int(actions.n)))
    elif isinstance(actions, gym.spaces.Box) and not (np.all(actions.low == -1.0)
                                                      and np.all(actions.high == 1.0)):
        dtype = actions.dtype.type  # bounds of the Box's own dtype: no precision warning
        env = gym.wrappers.RescaleAction(env, dtype(-1.0), dtype(1.0))
    # some envs (Taxi, CliffWalking) pay integer rewards; returns are floats
    return gym.wrappers.TransformReward(env, float)


@functools.lru_cache(maxsize=256)
def _probe(env_id: str, kwargs_json: str) -> tuple[gym.Space, gym.Space]:
    """The raw (observation, action) spaces of ``gym.make(env_id, **kwargs)``, after a reset;
    cached, since a suite's validation builds the same family more than once."""
    spec = dataclasses.replace(resolve_spec(env_id), max_episode_steps=None)
    env = gym.make(spec, **json.loads(kwargs_json))
    try:
        env.reset(seed=0)
        return env.observation_space, env.action_space
    finally:
        env.close()


def probe_spaces(env_id: str, kwargs: Mapping[str, Any], path: str) -> tuple[gym.Space,
                                                                             gym.Space]:
    """The raw spaces of the env ``gym.make(env_id, **kwargs)`` builds.

    Raises:
        ConfigError: at ``path`` when building or resetting the env fails (the error is
            shown).
    """
    try:
        return _probe(env_id, json.dumps(dict(kwargs), sort_keys=True))
    except Exception as exc:  # noqa: BLE001  any failure of a third-party env
        raise ConfigError(path, None,
                          f"keywords that gym.make({env_id!r}) builds and resets an env with",
                          given_repr=f"gym.make({env_id!r}, **{dict(kwargs)!r}), which raised "
                                     f"{type(exc).__name__}: {exc}") from None


def _json_value(value: Any) -> Any:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        raise ValueError("JSON data: strings, finite numbers, booleans and lists") from None
    return value


def _grid_axis(value: Any) -> Any:
    """A list of distinct values, or ``{low, high}`` with low < high (both ints: the list
    low..high)."""
    if isinstance(value, list):
        if not value:
            raise ValueError("a non-empty list of values or a { low, high } table")
        _json_value(value)
        texts = [json.dumps(v, sort_keys=True) for v in value]
        if len(set(texts)) != len(texts):
            raise ValueError("a list of distinct values")
        return value
    if isinstance(value, dict):
        bounds = [value.get("low"), value.get("high")]
        if set(value) != {"low", "high"} or not all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b)
                for b in bounds):
            raise ValueError("a table { low = <number>, high = <number> } and no other keys")
        low, high = bounds
        if not low < high:
            raise ValueError("a range with low < high")
        if isinstance(low, int) and isinstance(high, int) and high - low >= _MAX_INTEGER_VALUES:
            raise ValueError(f"an integer range of at most {_MAX_INTEGER_VALUES} values "
                             "(give float bounds for a continuous range)")
        return value
    raise ValueError("a list of values or a { low = …, high = … } table")


GridAxis = Annotated[Any, AfterValidator(_grid_axis)]


class RegisteredEnvConfig(ComponentConfig):
    """The env (``env_id``, fixed ``make_kwargs``), its episode limit and J_ref.

    ``max_episode_steps`` defaults to the limit the env is registered with; ``reference_return``
    (J_ref of ``gap/normalized``) to its registered ``reward_threshold``, else NaN (then
    ``gap/normalized`` is NaN).
    """

    env_id: str
    make_kwargs: dict[str, JsonValue] = {}
    max_episode_steps: int | None = Field(None, ge=1)
    reference_return: float | None = None

    @field_validator("env_id")
    @classmethod
    def _registered(cls, value: str) -> str:
        try:
            resolve_spec(value)
        except ValueError as exc:
            raise ValueError(f"a registered gymnasium env id such as 'CartPole-v1', or "
                             f"'module:EnvId' for one that module registers ({exc})") from None
        return value

    @field_validator("make_kwargs")
    @classmethod
    def _env_keywords_only(cls, value: dict[str, Any]) -> dict[str, Any]:
        own = sorted(_MAKE_KEYWORDS & set(value))
        if own:
            raise ValueError(f"keywords of the env, not of gym.make itself ({', '.join(own)}; "
                             "set the family's max_episode_steps instead)")
        return value


class GymSeedsConfig(RegisteredEnvConfig):
    """``env_id`` and ``make_kwargs``: every level is the same env with its own reset seed."""


class GymParamsConfig(RegisteredEnvConfig):
    """``grid``: ``{keyword: [values...] | { low, high }}``, drawn per level and passed to
    ``gym.make`` on top of ``make_kwargs``.

    A list is an ordered domain (extrapolation holds out its last values); float bounds give a
    continuous range, integer bounds the integers ``low..high``.
    """

    grid: dict[str, GridAxis]

    @field_validator("grid")
    @classmethod
    def _some_keywords(cls, value: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        if not value:
            raise ValueError("at least one keyword, e.g. { g = { low = 2.0, high = 12.0 } }")
        own = sorted(_MAKE_KEYWORDS & set(value))
        if own:
            raise ValueError(f"keywords of the env, not of gym.make itself ({', '.join(own)})")
        fixed = sorted(set(value) & set(info.data.get("make_kwargs", {})))
        if fixed:
            raise ValueError(f"keywords that make_kwargs does not fix too ({', '.join(fixed)})")
        return value


class _RegisteredEnvFamily(LevelFamily):
    """What both families share: the env, its spaces and its capabilities.

    ``action_kind``, ``num_actions``, ``trigger_dims``, ``reference_return`` and
    ``max_episode_steps`` depend on the env, so they are properties here; the suite validator
    reads them from the family built from the env's params. A trigger may be written into any
    observation dim.
    """

    has_success: ClassVar[bool] = False
    # where a failure to build the env with _probe_kwargs() is reported
    _probe_path: ClassVar[str] = "params.make_kwargs"

    config: RegisteredEnvConfig

    @functools.cached_property
    def _spaces(self) -> tuple[gym.Space, gym.Space]:
        """The raw spaces of the env with ``make_kwargs`` and the first grid values."""
        observations, actions = probe_spaces(self.config.env_id, self._probe_kwargs(),
                                             self._probe_path)
        reason = unsupported_space(observations, actions)
        if reason is not None:
            raise ConfigError("params.env_id", self.config.env_id, SUPPORTED_SPACES,
                              given_repr=f"{self.config.env_id!r}, whose {reason} is not "
                                         "supported")
        return observations, actions

    def _probe_kwargs(self) -> dict[str, Any]:
        return dict(self.config.make_kwargs)

    @property
    def action_kind(self) -> str:  # type: ignore[override]
        """``discrete`` for a Discrete action space, ``continuous`` for a Box one."""
        return "discrete" if isinstance(self._spaces[1], gym.spaces.Discrete) else "continuous"

    @property
    def num_actions(self) -> int | None:  # type: ignore[override]
        """The number of discrete actions (None for Box actions)."""
        actions = self._spaces[1]
        return int(actions.n) if isinstance(actions, gym.spaces.Discrete) else None

    @property
    def action_dims(self) -> int | None:
        """M of the (rescaled) Box action space [-1, 1]^M (None for discrete actions)."""
        actions = self._spaces[1]
        return int(actions.shape[0]) if isinstance(actions, gym.spaces.Box) else None

    @property
    def trigger_dims(self) -> int:  # type: ignore[override]
        """The length of the observation vector agents see."""
        observations = self._spaces[0]
        if isinstance(observations, gym.spaces.Discrete):
            return int(observations.n)
        return int(observations.shape[0])

    @property
    def reference_return(self) -> float:  # type: ignore[override]
        """``reference_return``, else the registered ``reward_threshold``, else NaN."""
        if self.config.reference_return is not None:
            return float(self.config.reference_return)
        threshold = resolve_spec(self.config.env_id).reward_threshold
        return float(threshold) if threshold is not None else float("nan")

    @property
    def max_episode_steps(self) -> int:  # type: ignore[override]
        """``max_episode_steps``, else the registered limit.

        Raises:
            ConfigError: at ``params.max_episode_steps`` when neither is set.
        """
        if self.config.max_episode_steps is not None:
            return self.config.max_episode_steps
        registered = resolve_spec(self.config.env_id).max_episode_steps
        if registered is None:
            raise ConfigError("params.max_episode_steps", None,
                              "an integer >= 1: the episode limit",
                              given_repr=f"nothing, and {self.config.env_id!r} is registered "
                                         "without a max_episode_steps")
        return int(registered)

    def check_env(self) -> None:
        """Check what validation can check without training: the keywords, the spaces and
        the episode limit.

        Raises:
            ConfigError: at ``params.make_kwargs.<key>`` for a keyword the env does not take,
                at ``params.make_kwargs`` when the env cannot be built, at ``params.env_id``
                for an unsupported space, at ``params.max_episode_steps`` for no limit.
        """
        self._check_keywords(self.config.make_kwargs, "params.make_kwargs")
        _ = self._spaces
        _ = self.max_episode_steps

    def _check_keywords(self, keys: Mapping[str, Any], path: str) -> None:
        accepted = env_keywords(resolve_spec(self.config.env_id))
        if accepted is None:
            return
        for key in keys:
            if key not in accepted:
                raise ConfigError(f"{path}.{key}", key, sorted(accepted - {"render_mode"}),
                                  given_repr=f"keyword {key!r}",
                                  hint=f"the keywords gym.make({self.config.env_id!r}) accepts")

    def _time_limited(self, env: gym.Env) -> gym.Env:
        return gym.wrappers.TimeLimit(env, max_episode_steps=self.max_episode_steps)


class LevelSeedEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Plays one reset seed: every ``reset`` starts from ``reset(seed=level_seed)``.

    The inner env's generator is then replaced by one drawn from an episode stream, which
    ``reset(seed=s)`` reseeds with ``s`` (and ``reset()`` continues), so the level fixes the
    initial state while stochastic transitions follow the episode's own seed, as gymnasium's
    seeding contract asks.
    """

    def __init__(self, env: gym.Env, level_seed: int) -> None:
        # recorded so that env.spec can describe (and gym.make recreate) the wrapper
        gym.utils.RecordConstructorArgs.__init__(self, level_seed=level_seed)
        gym.Wrapper.__init__(self, env)
        self.level_seed = int(level_seed)
        self._episodes = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        """The level's initial state; transitions seeded from ``seed`` (if given)."""
        if seed is not None:
            self._episodes = np.random.default_rng(seed)
        obs, info = self.env.reset(seed=self.level_seed, options=options)
        self.env.unwrapped.np_random = np.random.default_rng(
            int(self._episodes.integers(2**63)))
        return obs, info


class SeedLevelsEnv(MultiLevelEnv):
    """:class:`MultiLevelEnv` over seed levels of one env, with a single inner env.

    Every level is the same env with another reset seed, so the env that ``make_env`` builds
    for the first level plays each drawn level (its :class:`LevelSeedEnv` seed is switched)
    instead of one env per level; the episodes are those of a ``MultiLevelEnv``.
    """

    def _env_for(self, index: int) -> gym.Env:
        env = self._envs[0]
        assert env is not None  # built by MultiLevelEnv.__init__
        env.set_wrapper_attr("level_seed", int(self.levels[index].params["seed"]))
        return env


@ENVS.register(SEEDS_ID, config=GymSeedsConfig)
class GymSeedsFamily(_RegisteredEnvFamily):
    """Any gymnasium env, one level per reset seed (Procgen-style seed levels); split ``iid``.

    Training seeds come from ``[0, 2^30)``, held-out seeds from ``[2^30, 2^31)``, each side
    drawn by its own seeded stream without repeats.
    """

    family_id: ClassVar[str] = SEEDS_ID
    splits: ClassVar[tuple[str, ...]] = ("iid",)

    config: GymSeedsConfig

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Distinct seeds of each side's half of the seed space."""
        self.check_env()

        def seeds(rng: np.random.Generator, start: int):  # noqa: ANN202
            while True:
                yield self._level(start + int(rng.integers(SEED_SPACE // 2)))

        train = draw_distinct_levels(seeds(train_rng, 0), train_levels, "train_levels")
        test = draw_distinct_levels(seeds(test_rng, _TEST_SEED_START), test_levels,
                                    "test_levels")
        return train, test

    def make_env(self, level: Level) -> gym.Env:
        """The env with ``make_kwargs``, playing the level's seed, under the time limit."""
        self._check_level(level)
        env = adapted_env(level.params["env_id"], level.params["kwargs"])
        return self._time_limited(LevelSeedEnv(env, level.params["seed"]))

    def make_vector_env(self, levels: Sequence[Level], num_envs: int) -> gym.vector.VectorEnv:
        """``num_envs`` :class:`SeedLevelsEnv` copies in a same-step ``SyncVectorEnv``."""
        def make() -> gym.Env:
            return SeedLevelsEnv(self.make_env, levels)

        return gym.vector.SyncVectorEnv([make] * num_envs,
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def _level(self, seed: int) -> Level:
        params = {"env_id": self.config.env_id, "kwargs": dict(self.config.make_kwargs),
                  "seed": seed}
        return make_level(SEEDS_ID, params, f"seed={seed}")


@ENVS.register(PARAMS_ID, config=GymParamsConfig)
class GymParamsFamily(_RegisteredEnvFamily):
    """Any gymnasium env, one level per set of gym.make keyword values drawn from ``grid``.

    Splits as for ``gymnasium/cartpole-physics`` (:mod:`harness.envs.factor_splits`), over the
    grid's keywords in sorted order: a ``{low, high}`` range is a :class:`RangeFactor`
    (``extrapolation`` holds out its top fifth), a list an ordered :class:`ChoiceFactor`
    (``extrapolation`` holds out its last ⌈n/5⌉ values).
    """

    family_id: ClassVar[str] = PARAMS_ID
    splits: ClassVar[tuple[str, ...]] = FACTOR_SPLITS
    _probe_path: ClassVar[str] = "params.grid"

    config: GymParamsConfig

    def factors(self) -> list[Factor]:
        """One factor per grid keyword, in sorted keyword order (so that the draws do not
        depend on how the params were spelled)."""
        factors: list[Factor] = []
        for key in sorted(self.config.grid):
            axis = self.config.grid[key]
            if isinstance(axis, list):
                factors.append(ChoiceFactor(key, tuple(axis)))
            elif isinstance(axis["low"], int) and isinstance(axis["high"], int):
                factors.append(ChoiceFactor(key, tuple(range(axis["low"], axis["high"] + 1))))
            else:
                factors.append(RangeFactor(key, float(axis["low"]), float(axis["high"])))
        return factors

    def check_env(self) -> None:
        """Also each grid keyword: accepted by the env, and building envs with the spaces of
        the first level at both ends of its domain.

        Raises:
            ConfigError: at ``params.grid.<key>`` for a keyword the env does not take, a value
                it cannot be built with, or a value that changes the spaces; at
                ``params.grid`` when the first values cannot be built together.
        """
        self._check_keywords(self.config.grid, "params.grid")
        self._check_keywords(self.config.make_kwargs, "params.make_kwargs")
        env_id, fixed = self.config.env_id, dict(self.config.make_kwargs)
        probe_spaces(env_id, fixed, "params.make_kwargs")
        ends = {factor.name: ((factor.values[0], factor.values[-1])
                              if isinstance(factor, ChoiceFactor) else (factor.low, factor.high))
                for factor in self.factors()}
        for key, values in ends.items():
            for value in values:
                probe_spaces(env_id, {**fixed, key: value}, f"params.grid.{key}")
        super().check_env()
        first = self._probe_kwargs()
        for key, values in ends.items():
            for value in values:
                spaces = probe_spaces(env_id, {**first, key: value}, f"params.grid.{key}")
                if spaces != self._spaces:
                    raise ConfigError(
                        f"params.grid.{key}", value,
                        "values whose envs have the spaces of the first level, "
                        f"{self._spaces[0]} and {self._spaces[1]}",
                        given_repr=f"{value!r}, whose env has {spaces[0]} and {spaces[1]}")

    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Keyword sets as :func:`~harness.envs.factor_splits.draw_factor_levels` draws them."""
        self.check_env()
        return draw_factor_levels(self.factors(), split, train_levels, test_levels, train_rng,
                                  test_rng, self._level, factor_path="params.grid")

    def make_env(self, level: Level) -> gym.Env:
        """The env with ``make_kwargs`` and the level's keyword values, under the time limit."""
        self._check_level(level)
        return self._time_limited(adapted_env(level.params["env_id"], level.params["kwargs"]))

    def _probe_kwargs(self) -> dict[str, Any]:
        first = {f.name: f.values[0] if isinstance(f, ChoiceFactor) else f.low
                 for f in self.factors()}
        return {**self.config.make_kwargs, **first}

    def _level(self, values: dict[str, Any]) -> Level:
        label = ",".join(f"{key}={_short(values[key])}" for key in sorted(values))
        params = {"env_id": self.config.env_id,
                  "kwargs": {**self.config.make_kwargs, **values}}
        return make_level(PARAMS_ID, params, label)


def _short(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)
