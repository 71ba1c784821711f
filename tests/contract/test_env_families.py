"""Contract tests: every ENVS family and every one of its splits honours the Split interface.

Each family must build its splits from default params, give gymnasium envs that pass
gymnasium's ``check_env`` and TorchRL's ``check_env_specs``, and train through
:class:`MultiLevelEnv`.
"""

from __future__ import annotations

import importlib.util
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from torchrl.envs import GymWrapper
from torchrl.envs.utils import check_env_specs

from harness.envs import LevelFamily, MultiLevelEnv, Split, build_split  # registers the families
from harness.registry import ENVS

# Enough training levels for every split (CartPole's combinatorial split needs 6).
TRAIN_LEVELS = 6
TEST_LEVELS = 3
# check_env warnings that say nothing about a family: make_env returns a TimeLimit-wrapped
# env on purpose, and CartPole's own Box is unbounded in two dimensions.
# A hidden Meta-World goal is the constant 0 (its Box has low == high).
BENIGN_WARNINGS = re.compile(r"different from the unwrapped version|value is -?infinity|"
                             r"maximum and minimum values are equal")

# Families of an optional backend build envs only where its package (the extra) is installed.
EXTRA_PACKAGES = {"highway/": "highway_env", "metaworld/": "metaworld"}


def _needs_extra(name: str) -> list[pytest.MarkDecorator]:
    missing = [package for prefix, package in EXTRA_PACKAGES.items()
               if name.startswith(prefix) and importlib.util.find_spec(package) is None]
    return [pytest.mark.skip(reason=f"{name} needs {p}, an optional extra") for p in missing]


# Families without defaults for every param run their contract with these; the rest use their
# defaults. gymnasium/params needs two grid keywords for the combinatorial split.
FAMILY_PARAMS = {
    "gymnasium/seeds": {"env_id": "CartPole-v1"},
    "gymnasium/params": {"env_id": "Taxi-v4",
                         "make_kwargs": {"is_rainy": True, "fickle_passenger": True},
                         "grid": {"rainy_probability": {"low": 0.5, "high": 1.0},
                                  "fickle_probability": [0.1, 0.2, 0.3, 0.4, 0.5]}},
}

FAMILIES = list(ENVS)
CASES = [pytest.param(entry, split, id=f"{entry.name}:{split}", marks=_needs_extra(entry.name))
         for entry in FAMILIES for split in entry.cls.splits]
FAMILY_ENVS = [pytest.param(entry, id=entry.name, marks=_needs_extra(entry.name))
               for entry in FAMILIES]


def _build(entry, split: str) -> Split:
    return build_split(entry.name, split, TRAIN_LEVELS, TEST_LEVELS, seed=0,
                       **FAMILY_PARAMS.get(entry.name, {}))


def _check_env_strictly(env: gym.Env) -> None:
    """Run gymnasium's check_env and fail on any warning that is not known to be benign."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    unexpected = [str(w.message) for w in caught if not BENIGN_WARNINGS.search(str(w.message))]
    assert not unexpected, unexpected


def test_families_are_registered():
    assert {"gymnasium/cartpole-physics", "gymnasium/frozenlake-maps", "fake/corridor"} <= \
        set(ENVS.names())


@pytest.mark.parametrize("entry", FAMILIES, ids=lambda e: e.name)
def test_capabilities_are_declared(entry):
    cls = entry.cls
    assert issubclass(cls, LevelFamily)
    assert cls.family_id == entry.name
    assert isinstance(cls.splits, tuple) and cls.splits
    assert all(isinstance(s, str) for s in cls.splits)
    assert isinstance(cls.has_success, bool)
    assert isinstance(cls.has_crash, bool)
    # capabilities that may depend on the params are read from the built family, as the suite
    # validator reads them
    family = cls(entry.parse(FAMILY_PARAMS.get(entry.name, {})))
    assert family.action_kind in ("discrete", "continuous")
    assert isinstance(family.observation_kind, str)
    assert isinstance(family.reference_return, float) and family.reference_return > 0
    assert isinstance(family.max_episode_steps, int) and family.max_episode_steps > 0


@pytest.mark.parametrize(("entry", "split"), CASES)
def test_split_builds_from_default_params(entry, split):
    built = _build(entry, split)
    assert (built.family_id, built.name) == (entry.name, split)
    assert len(built.train) == TRAIN_LEVELS and len(built.test) == TEST_LEVELS
    train = {level.fingerprint for level in built.train}
    test = {level.fingerprint for level in built.test}
    assert len(train) == TRAIN_LEVELS and len(test) == TEST_LEVELS and not train & test
    assert all(level.family == entry.name and level.label for level in built.train + built.test)
    assert built.has_success is entry.cls.has_success
    assert built.reference_return == built.family.reference_return > 0


@pytest.mark.parametrize(("entry", "split"), CASES)
def test_level_envs_pass_gymnasium_check_env(entry, split):
    built = _build(entry, split)
    for level in (built.train[0], built.test[0]):
        env = built.make_env(level)
        assert isinstance(env, gym.wrappers.TimeLimit)
        assert isinstance(env.observation_space, gym.spaces.Box)
        assert env.observation_space.dtype == np.float32
        discrete = built.family.action_kind == "discrete"
        assert isinstance(env.action_space, gym.spaces.Discrete if discrete else gym.spaces.Box)
        _check_env_strictly(env)


@pytest.mark.parametrize(("entry", "split"), CASES)
def test_episodes_end_by_the_limit_and_report_success(entry, split):
    built = _build(entry, split)
    env = built.make_env(built.test[0])
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(built.max_episode_steps):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, float)
        if built.has_success:
            assert isinstance(info["success"], bool)
            # success is decided when the episode ends (a goal reached, or a highway episode
            # that ran out its time without a collision)
            assert not info["success"] or terminated or truncated
        if terminated or truncated:
            break
    assert terminated or truncated


@pytest.mark.parametrize(("entry", "split"), CASES)
def test_level_envs_pass_torchrl_check_env_specs(entry, split):
    built = _build(entry, split)
    check_env_specs(GymWrapper(built.make_env(built.test[0])), seed=0)


@pytest.mark.parametrize(("entry", "split"), CASES)
def test_multilevel_env_over_train_levels_passes_check_env(entry, split):
    built = _build(entry, split)
    env = MultiLevelEnv(built.make_env, built.train)
    _check_env_strictly(env)
    check_env_specs(GymWrapper(MultiLevelEnv(built.make_env, built.train)), seed=0)


@pytest.mark.parametrize("entry", FAMILY_ENVS)
def test_training_vector_env_autoresets_in_the_same_step(entry):
    """What the DQN loop relies on: same-step autoreset with final observations in info."""
    split = _build(entry, entry.cls.splits[0])
    envs = split.family.make_vector_env(split.train, 3)
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    assert envs.single_observation_space == split.make_env(split.train[0]).observation_space
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (3, *envs.single_observation_space.shape)
    ended = 0
    for _ in range(3 * split.max_episode_steps):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert obs.shape[0] == reward.shape[0] == 3
        for i in np.flatnonzero(terminated | truncated):
            final = info["final_obs"][i]
            assert envs.single_observation_space.contains(np.asarray(final, dtype=np.float32))
            ended += 1
        if ended >= 3:
            break
    assert ended >= 3
    envs.close()
