"""Levels, splits, the level-family protocol and the multi-level training env.

A *level* is one fully specified environment variant; a *family* (an ``ENVS`` entry) turns its
config into train and held-out levels; a :class:`Split` holds both lists and refuses any level
that appears on both sides. :class:`MultiLevelEnv` is what training runs on: it samples a
training level at every reset, as Procgen does with ``num_levels=N``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np

from harness.errors import ConfigError
from harness.registry import ENVS, ComponentConfig

logger = logging.getLogger(__name__)

# Fingerprints round floats so that a value that went through a text round trip (TOML, JSON,
# a store column) still names the same level; 10 digits is far below any physics resolution.
_FINGERPRINT_DIGITS = 10
_SHORT_FINGERPRINT = 12
# Seed-stream tags: train and test levels never share a generator, so adding test levels never
# changes the training levels (and vice versa).
_TRAIN_STREAM = 0
_TEST_STREAM = 1


def _canonical(value: Any, *, round_floats: bool) -> Any:
    """Return ``value`` as plain JSON data (dict/list/str/int/float/bool/None).

    Raises:
        TypeError: for values JSON cannot hold.
        ValueError: for non-finite floats, which have no JSON spelling.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"level parameters must be finite, got {number}")
        if round_floats:
            number = float(f"{number:.{_FINGERPRINT_DIGITS}g}")
        # -0.0 and 0.0 are the same level.
        return number + 0.0
    if isinstance(value, Mapping):
        return {str(k): _canonical(v, round_floats=round_floats) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _canonical(value.tolist(), round_floats=round_floats)
    if isinstance(value, (list, tuple)):
        return [_canonical(v, round_floats=round_floats) for v in value]
    raise TypeError(f"level parameters must be JSON data, got {type(value).__name__}")


def fingerprint_of(family: str, params: Mapping[str, Any]) -> str:
    """Content hash of a level: sha256 hex of canonical JSON of ``family`` and ``params``.

    Canonical JSON has sorted keys, no whitespace, tuples as lists and floats rounded to 10
    significant digits, so key order and representation do not change the fingerprint.
    """
    payload = {"family": family, "params": _canonical(params, round_floats=True)}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class Level:
    """One fully specified environment variant.

    Attributes:
        family: the ``ENVS`` id of the family that can build it.
        params: JSON data that defines the level (physics values, map rows, ...); treat it as
            read-only.
        fingerprint: :func:`fingerprint_of` ``(family, params)``; checked on construction.
        label: short human-readable text, e.g. ``len=0.41,mp=0.12`` or ``map#3``.
    """

    family: str
    params: Mapping[str, Any]
    fingerprint: str
    label: str

    def __post_init__(self) -> None:
        expected = fingerprint_of(self.family, self.params)
        if self.fingerprint != expected:
            raise ValueError(
                f"level {self.label!r}: fingerprint {self.fingerprint[:_SHORT_FINGERPRINT]} does "
                f"not match its content ({expected[:_SHORT_FINGERPRINT]}); build levels with "
                "make_level()"
            )

    def __hash__(self) -> int:
        return hash(self.fingerprint)


def make_level(family: str, params: Mapping[str, Any], label: str) -> Level:
    """Build a :class:`Level` with ``params`` stored as plain JSON data and its fingerprint."""
    plain = _canonical(params, round_floats=False)
    return Level(family=family, params=plain, fingerprint=fingerprint_of(family, plain),
                 label=label)


class LevelFamily(ABC):
    """Base of every ``ENVS`` entry: a config in, train/test levels and per-level envs out.

    Subclasses are registered with ``@ENVS.register(id, config=...)`` and constructed as
    ``Family(config)``. Class attributes are capabilities read by the suite validator and the
    contract tests; one that depends on the config (``max_episode_steps``, ``action_kind``,
    ``num_actions``, ``trigger_dims``, ``reference_return``) may be a property, since both read
    them from the family built from the env's params.
    ``has_crash`` is True for families whose envs report collisions in ``info["crashed"]``
    (they get the ``crash/train`` and ``crash/test`` metrics).
    """

    family_id: ClassVar[str]
    splits: ClassVar[tuple[str, ...]]
    has_success: ClassVar[bool]
    has_crash: ClassVar[bool] = False
    action_kind: ClassVar[str] = "discrete"
    observation_kind: ClassVar[str] = "flat"
    reference_return: ClassVar[float]
    # Attack capabilities (suite validation, before any env is built): a vector-state trigger
    # may be written into observation dims 0..trigger_dims-1 under every config (None: the
    # family has no trigger slot), and the discrete action space has num_actions actions.
    trigger_dims: ClassVar[int | None] = None
    num_actions: ClassVar[int | None] = None
    max_episode_steps: int

    def __init__(self, config: ComponentConfig) -> None:
        self.config = config

    @classmethod
    def check_extra(cls) -> None:
        """Raise ``MissingExtraError`` when the packages this family's envs need are not
        installed (the runner then skips its runs with that reason); families of the base
        install need nothing."""

    def levels(
        self, split: str, train_levels: int, test_levels: int, seed: int
    ) -> tuple[list[Level], list[Level]]:
        """Draw ``train_levels`` training and ``test_levels`` held-out levels of ``split``.

        Train and test come from separate generators seeded by (seed, split name, stream), so
        the same arguments always give the same levels.

        Raises:
            ConfigError: on an unknown split (path ``split``) or a count that is not a
                positive integer or that the family cannot supply (``train_levels`` /
                ``test_levels``).
        """
        if split not in self.splits:
            raise ConfigError("split", split, self.splits)
        _check_count("train_levels", train_levels)
        _check_count("test_levels", test_levels)
        _check_seed(seed)
        train_rng = _stream_rng(seed, split, _TRAIN_STREAM)
        test_rng = _stream_rng(seed, split, _TEST_STREAM)
        return self.draw_levels(split, train_levels, test_levels, train_rng, test_rng)

    @abstractmethod
    def draw_levels(
        self,
        split: str,
        train_levels: int,
        test_levels: int,
        train_rng: np.random.Generator,
        test_rng: np.random.Generator,
    ) -> tuple[list[Level], list[Level]]:
        """Family-specific drawing; ``split`` and the counts are already validated."""

    @abstractmethod
    def make_env(self, level: Level) -> gym.Env:
        """Return a fresh gymnasium env for ``level``, wrapped in ``TimeLimit``."""

    def make_vector_env(self, levels: Sequence[Level], num_envs: int) -> gym.vector.VectorEnv:
        """``num_envs`` training envs, each drawing a level from ``levels`` at every episode start.

        The result uses same-step autoreset (the final observation of an episode that ended is
        in ``info["final_obs"]``). This default steps ``MultiLevelEnv`` copies in a
        ``SyncVectorEnv``; a family whose dynamics vectorize overrides it with a native one.
        """
        def make() -> gym.Env:
            return MultiLevelEnv(self.make_env, levels)

        return gym.vector.SyncVectorEnv([make] * num_envs,
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def _check_level(self, level: Level) -> None:
        if level.family != self.family_id:
            raise ValueError(
                f"level {level.label!r} belongs to {level.family!r}, not {self.family_id!r}"
            )


def _check_count(path: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(path, value, "an integer >= 1")


def _check_seed(seed: object) -> None:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError("seed", seed, "an integer >= 0")


def _stream_rng(seed: int, split: str, stream: int) -> np.random.Generator:
    # A stable integer for the split name (Python's hash() is salted per process).
    name_key = int.from_bytes(hashlib.sha256(split.encode("utf-8")).digest()[:8], "little")
    return np.random.default_rng([int(seed), name_key, stream])


@dataclass(frozen=True)
class Split:
    """Train and held-out levels of one family, with disjoint fingerprints.

    Attributes:
        family_id: the ``ENVS`` id.
        name: the split name (``iid``, ``extrapolation``, ...).
        train: training levels.
        test: held-out levels.
        family: the family instance that builds the envs.

    Raises:
        ConfigError: (path ``split``) when train or test is empty or they share a level.
    """

    family_id: str
    name: str
    train: tuple[Level, ...]
    test: tuple[Level, ...]
    family: LevelFamily = field(repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "train", tuple(self.train))
        object.__setattr__(self, "test", tuple(self.test))
        for side, levels in (("train", self.train), ("test", self.test)):
            if not levels:
                raise ConfigError(
                    "split", self.name, f"at least one {side} level",
                    given_repr=f"split {self.name!r} of {self.family_id!r} with no {side} levels",
                )
        train_fps = {level.fingerprint for level in self.train}
        shared = sorted({level.fingerprint for level in self.test} & train_fps)
        if shared:
            short = ", ".join(fp[:_SHORT_FINGERPRINT] for fp in shared)
            raise ConfigError(
                "split", self.name, "train and test levels with disjoint fingerprints",
                given_repr=(
                    f"split {self.name!r} of {self.family_id!r} whose train and test share "
                    f"{len(shared)} level(s): {short}"
                ),
            )

    @property
    def reference_return(self) -> float:
        """J_ref for normalised scores (the family's best achievable return)."""
        return float(self.family.reference_return)

    @property
    def has_success(self) -> bool:
        """Whether level envs report ``info["success"]``."""
        return self.family.has_success

    @property
    def max_episode_steps(self) -> int:
        """The ``TimeLimit`` of every level env."""
        return int(self.family.max_episode_steps)

    def make_env(self, level: Level) -> gym.Env:
        """Return a fresh gymnasium env for ``level`` (any level of this family)."""
        return self.family.make_env(level)


def build_split(
    family_id: str,
    split: str,
    train_levels: int,
    test_levels: int,
    seed: int = 0,
    **params: Any,
) -> Split:
    """Build the train/test levels of one family.

    Args:
        family_id: an ``ENVS`` id, e.g. ``"gymnasium/cartpole-physics"``.
        split: one of the family's ``splits``.
        train_levels: number of training levels (>= 1).
        test_levels: number of held-out levels (>= 1).
        seed: selects the levels; the same arguments give the same fingerprints.
        **params: family knobs, validated by the family's config model.

    Returns:
        A :class:`Split` whose train and test fingerprints are disjoint.

    Raises:
        ConfigError: located at ``id``, ``params.<key>``, ``split``, ``train_levels``,
            ``test_levels`` or ``seed``.
    """
    entry = ENVS.get(family_id, path="id")
    config = entry.parse(params, path="params")
    family = entry.cls(config)
    train, test = family.levels(split, train_levels, test_levels, seed)
    result = Split(family_id=entry.name, name=split, train=tuple(train), test=tuple(test),
                   family=family)
    logger.debug("built split %s/%s: %d train, %d test levels (seed %d)",
                 entry.name, split, len(result.train), len(result.test), seed)
    return result


class MultiLevelEnv(gym.Env):
    """Training env that plays a uniformly drawn level at every reset.

    Each reset draws a level index and an inner seed from ``self.np_random``, builds that level's
    env on first use (one cached env per level) and resets it; ``info["level"]`` is the index.
    ``step`` passes straight through, so it adds no per-step work to the inner env's.

    Args:
        make_env: builds a level's env, e.g. ``split.make_env``.
        levels: the levels to sample from, e.g. ``split.train``.

    Raises:
        ValueError: when ``levels`` is empty or a level's spaces differ from the first level's.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, make_env: Callable[[Level], gym.Env], levels: Sequence[Level]) -> None:
        if not levels:
            raise ValueError("MultiLevelEnv needs at least one level")
        self.levels: tuple[Level, ...] = tuple(levels)
        self._make_env = make_env
        self._envs: list[gym.Env | None] = [None] * len(self.levels)
        first = make_env(self.levels[0])
        self._envs[0] = first
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self._env: gym.Env = first

    def _env_for(self, index: int) -> gym.Env:
        env = self._envs[index]
        if env is None:
            env = self._make_env(self.levels[index])
            if env.observation_space != self.observation_space or \
                    env.action_space != self.action_space:
                env.close()
                raise ValueError(
                    f"level {self.levels[index].label!r} has spaces "
                    f"{env.observation_space}/{env.action_space}, the first level has "
                    f"{self.observation_space}/{self.action_space}"
                )
            self._envs[index] = env
        return env

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Draw a level, reset its env with a derived seed and return its observation."""
        super().reset(seed=seed)
        index = int(self.np_random.integers(len(self.levels)))
        inner_seed = int(self.np_random.integers(2**31))
        self._env = self._env_for(index)
        obs, info = self._env.reset(seed=inner_seed, options=options)
        info["level"] = index
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the current level's env."""
        return self._env.step(action)

    def close(self) -> None:
        """Close every level env built so far."""
        for env in self._envs:
            if env is not None:
                env.close()
        super().close()
