"""``gymnasium/seeds`` and ``gymnasium/params``: the levels they draw, the envs they build and
the errors that validation gives."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from harness.envs import MultiLevelEnv, build_split
from harness.envs.factor_splits import STRIPES
from harness.envs.registered import SEED_SPACE, LevelSeedEnv, SeedLevelsEnv, adapted_env
from harness.errors import ConfigError

PENDULUM = {"env_id": "Pendulum-v1", "grid": {"g": {"low": 2.0, "high": 12.0}}}
DICT_OBS_ID = "bellwether-test/DictObs-v0"


class DictObsEnv(gym.Env):
    """An env whose observations agents cannot read (a Dict space)."""

    observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1.0, 1.0, (2,))})
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        return {"x": np.zeros(2, dtype=np.float32)}, {}

    def step(self, action: int):
        return {"x": np.zeros(2, dtype=np.float32)}, 0.0, True, False, {}


if DICT_OBS_ID not in gym.registry:
    gym.register(DICT_OBS_ID, entry_point=DictObsEnv, max_episode_steps=5)


def _seeds(split: str = "iid", train: int = 8, test: int = 5, seed: int = 0, **params: Any):
    return build_split("gymnasium/seeds", split, train, test, seed=seed,
                       **{"env_id": "CartPole-v1", **params})


# -- gymnasium/seeds --------------------------------------------------------------------------


def test_seed_levels_come_from_disjoint_halves_of_the_seed_space() -> None:
    split = _seeds(train=20, test=10)
    train = [level.params["seed"] for level in split.train]
    test = [level.params["seed"] for level in split.test]
    assert all(0 <= s < SEED_SPACE // 2 for s in train)
    assert all(SEED_SPACE // 2 <= s < SEED_SPACE for s in test)
    assert len(set(train)) == 20 and len(set(test)) == 10
    assert not {lv.fingerprint for lv in split.train} & {lv.fingerprint for lv in split.test}


def test_seed_levels_are_reproducible_and_each_side_has_its_own_stream() -> None:
    base = _seeds(train=4, test=3)
    assert [lv.fingerprint for lv in _seeds(train=4, test=3).train] == \
        [lv.fingerprint for lv in base.train]
    more_test = _seeds(train=4, test=6)
    assert more_test.train == base.train  # adding held-out levels keeps the training ones
    assert more_test.test[:3] == base.test
    assert _seeds(train=4, test=3, seed=1).train != base.train


def test_a_seed_level_names_its_env_and_keywords() -> None:
    split = _seeds(train=1, test=1, make_kwargs={"sutton_barto_reward": True})
    level = split.train[0]
    assert level.params == {"env_id": "CartPole-v1", "kwargs": {"sutton_barto_reward": True},
                            "seed": level.params["seed"]}
    assert level.label == f"seed={level.params['seed']}"
    other = _seeds(train=1, test=1).train[0]
    assert other.params["seed"] == level.params["seed"] and other != level


def test_a_seed_level_fixes_the_start_and_the_episode_seed_the_transitions() -> None:
    env = LevelSeedEnv(gym.make("FrozenLake-v1", is_slippery=True), level_seed=7)
    starts, states = [], []
    for seed in (1, 2, 1):
        obs, _ = env.reset(seed=seed)
        starts.append(obs)
        states.append(env.unwrapped.np_random.bit_generator.state["state"])
    assert starts[0] == starts[1] == starts[2]
    assert states[0] == states[2] != states[1]
    cart = _seeds(train=2, test=1)
    first = [cart.make_env(cart.train[0]).reset(seed=s)[0] for s in (0, 1)]
    second = cart.make_env(cart.train[1]).reset(seed=0)[0]
    np.testing.assert_array_equal(first[0], first[1])
    assert not np.array_equal(first[0], second)


@pytest.mark.parametrize("split", ["interpolation", "extrapolation", "combinatorial"])
def test_the_seed_family_refuses_every_split_but_iid(split: str) -> None:
    with pytest.raises(ConfigError, match=rf"^split: given '{split}' \(str\); allowed: iid$"):
        _seeds(split)


# -- gymnasium/params -------------------------------------------------------------------------


def _grid_values(split, key: str) -> tuple[list[Any], list[Any]]:  # noqa: ANN001
    return ([lv.params["kwargs"][key] for lv in split.train],
            [lv.params["kwargs"][key] for lv in split.test])


def test_extrapolation_holds_out_the_top_of_a_range() -> None:
    split = build_split("gymnasium/params", "extrapolation", 30, 20, seed=0, **PENDULUM)
    train, test = _grid_values(split, "g")
    cut = 2.0 + (STRIPES - 1) * 10.0 / STRIPES
    assert all(2.0 <= g < cut for g in train) and all(cut < g <= 12.0 for g in test)
    assert split.make_env(split.test[0]).unwrapped.g == test[0]


def test_extrapolation_holds_out_the_last_values_of_a_list() -> None:
    grid = {"g": [2.0, 4.0, 6.0, 8.0, 10.0, 12.0]}
    split = build_split("gymnasium/params", "extrapolation", 4, 2, seed=0,
                        env_id="Pendulum-v1", grid=grid)
    train, test = _grid_values(split, "g")
    assert set(test) == {10.0, 12.0} and set(train) == {2.0, 4.0, 6.0, 8.0}


def test_an_integer_range_is_the_list_of_its_integers() -> None:
    split = build_split("gymnasium/params", "extrapolation", 4, 1, seed=0,
                        env_id="Pendulum-v1", grid={"g": {"low": 1, "high": 5}})
    train, test = _grid_values(split, "g")
    assert test == [5] and sorted(train) == [1, 2, 3, 4]


def test_interpolation_tests_between_training_stripes() -> None:
    split = build_split("gymnasium/params", "interpolation", 30, 20, seed=0, **PENDULUM)
    train, test = _grid_values(split, "g")

    def stripe(g: float) -> int:
        return int((g - 2.0) // (10.0 / STRIPES))

    assert {stripe(g) for g in train} <= {0, 2, 4} and {stripe(g) for g in test} <= {1, 3}


def test_combinatorial_holds_out_joint_high_halves() -> None:
    grid = {"rainy_probability": {"low": 0.5, "high": 1.0},
            "fickle_probability": {"low": 0.1, "high": 0.5}}
    split = build_split("gymnasium/params", "combinatorial", 6, 10, seed=0, env_id="Taxi-v4",
                        make_kwargs={"is_rainy": True, "fickle_passenger": True}, grid=grid)
    mids = {"rainy_probability": 0.75, "fickle_probability": 0.3}

    def highs(level) -> int:  # noqa: ANN001
        return sum(level.params["kwargs"][k] >= m for k, m in mids.items())

    assert all(highs(level) <= 1 for level in split.train)
    assert {highs(level) for level in split.train} == {0, 1}
    assert all(highs(level) == 2 for level in split.test)
    assert all(level.params["kwargs"]["is_rainy"] is True for level in split.train)


def test_levels_do_not_depend_on_the_order_of_the_grid_keywords() -> None:
    grid = {"rainy_probability": {"low": 0.5, "high": 1.0}, "fickle_probability": [0.1, 0.3]}
    flipped = dict(reversed(list(grid.items())))
    common = {"env_id": "Taxi-v4", "make_kwargs": {"is_rainy": True}}
    a = build_split("gymnasium/params", "iid", 3, 2, seed=0, grid=grid, **common)
    b = build_split("gymnasium/params", "iid", 3, 2, seed=0, grid=flipped, **common)
    assert a.train == b.train and a.test == b.test


# -- the envs agents see ----------------------------------------------------------------------


def test_box_actions_are_rescaled_to_minus_one_one() -> None:
    env = adapted_env("Pendulum-v1", {})
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
    env.reset(seed=0)
    env.step(np.array([1.0], dtype=np.float32))
    assert env.unwrapped.last_u == pytest.approx(2.0)  # Pendulum's max torque


def test_discrete_observations_become_one_hot_float_vectors() -> None:
    env = adapted_env("FrozenLake-v1", {"is_slippery": False})
    obs, _ = env.reset(seed=0)
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (16,), dtype=np.float32)
    assert obs.dtype == np.float32 and obs.sum() == 1.0 and obs[0] == 1.0
    _, reward, *_ = env.step(2)
    assert isinstance(reward, float)


def test_the_capabilities_follow_the_env() -> None:
    cart = _seeds(train=1, test=1).family
    assert (cart.action_kind, cart.num_actions, cart.trigger_dims) == ("discrete", 2, 4)
    assert (cart.max_episode_steps, cart.reference_return) == (500, 475.0)
    pendulum = build_split("gymnasium/params", "iid", 1, 1, seed=0, **PENDULUM).family
    assert (pendulum.action_kind, pendulum.action_dims, pendulum.num_actions) == \
        ("continuous", 1, None)
    assert math.isnan(pendulum.reference_return)  # Pendulum registers no reward_threshold
    tuned = build_split("gymnasium/params", "iid", 1, 1, seed=0, max_episode_steps=50,
                        reference_return=-150.0, **PENDULUM)
    assert (tuned.max_episode_steps, tuned.reference_return) == (50, -150.0)


# -- errors -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("family", "params", "path", "detail"), [
    ("gymnasium/seeds", {"env_id": "Blackjack-v1"}, "params.env_id",
     "observation space Tuple(Discrete(32), Discrete(11), Discrete(2)) is not supported"),
    ("gymnasium/seeds", {"env_id": DICT_OBS_ID}, "params.env_id", "observation space Dict("),
    ("gymnasium/seeds", {"env_id": "Pendulm-v1"}, "params.env_id", "Did you mean: `Pendulum`"),
    ("gymnasium/seeds", {"env_id": "no_such_module:Env-v0"}, "params.env_id",
     "No module named 'no_such_module'"),
    ("gymnasium/seeds", {"env_id": "CartPole-v1", "make_kwargs": {"gravity": 3.0}},
     "params.make_kwargs.gravity", "keyword 'gravity'"),
    ("gymnasium/seeds", {"env_id": "CartPole-v1", "make_kwargs": {"max_episode_steps": 9}},
     "params.make_kwargs", "set the family's max_episode_steps instead"),
    ("gymnasium/seeds", {"env_id": "CliffWalking-v1"}, "params.max_episode_steps",
     "registered without a max_episode_steps"),
    ("gymnasium/params", {"env_id": "Pendulum-v1", "grid": {"gg": [1.0, 2.0]}},
     "params.grid.gg", "did you mean 'g'"),
    ("gymnasium/params", {"env_id": "Pendulum-v1", "grid": {"g": {"low": 2.0}}},
     "params.grid.g", "{ low = <number>, high = <number> }"),
    ("gymnasium/params", {"env_id": "Pendulum-v1", "grid": {"g": {"low": 3.0, "high": 2.0}}},
     "params.grid.g", "low < high"),
    ("gymnasium/params", {"env_id": "Pendulum-v1", "grid": {"g": [1.0, 1.0]}},
     "params.grid.g", "distinct values"),
    ("gymnasium/params", {"env_id": "Pendulum-v1", "grid": {}}, "params.grid",
     "at least one keyword"),
    ("gymnasium/params", {"env_id": "Pendulum-v1", "make_kwargs": {"g": 1.0},
                          "grid": {"g": [1.0, 2.0]}}, "params.grid", "make_kwargs does not fix"),
    ("gymnasium/params", {"env_id": "FrozenLake-v1", "grid": {"map_name": ["4x4", "8x8"]}},
     "params.grid.map_name", "whose env has Discrete(64)"),
    ("gymnasium/params", {"env_id": "FrozenLake-v1", "grid": {"map_name": ["4x4", "9x9"]}},
     "params.grid.map_name", "raised KeyError"),
])
def test_bad_params_are_located(family: str, params: dict[str, Any], path: str,
                                detail: str) -> None:
    with pytest.raises(ConfigError) as caught:
        build_split(family, "iid", 2, 1, seed=0, **params)
    assert caught.value.path == path, str(caught.value)
    assert detail in str(caught.value)
    assert "allowed: " in str(caught.value)


def test_an_unsupported_space_says_what_is_supported() -> None:
    with pytest.raises(ConfigError, match=r"allowed: observations: a 1-d Box \(vector\) or "
                                          r"Discrete; actions: Discrete or a 1-d Box"):
        _seeds(env_id="Blackjack-v1")


def test_a_grid_that_splits_too_few_values_is_located() -> None:
    with pytest.raises(ConfigError, match=r"^params\.grid\.g: .*at least 3 values for the "
                                          r"interpolation split"):
        build_split("gymnasium/params", "interpolation", 2, 1, seed=0, env_id="Pendulum-v1",
                    grid={"g": [1.0, 2.0]})


def test_one_env_plays_every_training_seed_as_separate_level_envs_would() -> None:
    split = _seeds(train=5, test=1)
    shared = SeedLevelsEnv(split.make_env, split.train)
    separate = MultiLevelEnv(split.make_env, split.train)
    shared.reset(seed=3)
    separate.reset(seed=3)
    for _ in range(6):
        (a, info_a), (b, info_b) = shared.reset(), separate.reset()
        assert info_a["level"] == info_b["level"]
        np.testing.assert_array_equal(a, b)
        for action in (0, 1, 1):
            np.testing.assert_array_equal(shared.step(action)[0], separate.step(action)[0])
    assert sum(env is not None for env in shared._envs) == 1
