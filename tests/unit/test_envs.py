"""Unit tests of levels, splits and the built-in level families (harness.envs)."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv, generate_random_map

from harness.envs import Level, MultiLevelEnv, Split, build_split, fingerprint_of, make_level
from harness.envs.cartpole import FACTORS, CartPolePhysicsConfig, CartPolePhysicsFamily
from harness.envs.fake import FakeCorridorConfig, FakeCorridorFamily
from harness.envs.frozenlake import (
    FrozenLakeMapsConfig,
    FrozenLakeMapsFamily,
    draw_map,
    is_solvable,
)
from harness.errors import ConfigError

CARTPOLE = "gymnasium/cartpole-physics"
FROZENLAKE = "gymnasium/frozenlake-maps"
CORRIDOR = "fake/corridor"
DEFAULTS = CartPolePhysicsConfig()


def _fingerprints(levels: tuple[Level, ...]) -> list[str]:
    return [level.fingerprint for level in levels]


def _values(levels: tuple[Level, ...], factor: str) -> np.ndarray:
    return np.array([level.params[factor] for level in levels])


def _is_high(value: float, factor: str) -> bool:
    low, high = DEFAULTS.train_range(factor)
    return value >= 0.5 * (low + high)


# --- fingerprints and levels ------------------------------------------------------------------


def test_fingerprint_ignores_key_order_containers_and_float_noise():
    base = fingerprint_of("f", {"a": 0.1, "b": [1, 2]})
    assert fingerprint_of("f", {"b": (1, 2), "a": 0.1 + 1e-14}) == base
    assert fingerprint_of("f", {"a": np.float64(0.1), "b": np.array([1, 2])}) == base
    assert fingerprint_of("f", {"a": 0.1000001, "b": [1, 2]}) != base
    assert fingerprint_of("g", {"a": 0.1, "b": [1, 2]}) != base
    assert len(base) == 64 and int(base, 16) >= 0


def test_level_rejects_a_fingerprint_that_does_not_match_its_content():
    level = make_level("f", {"a": 1}, "a=1")
    with pytest.raises(ValueError, match="does not match"):
        Level(family="f", params={"a": 2}, fingerprint=level.fingerprint, label="a=2")


# --- CartPole physics -------------------------------------------------------------------------


def _cartpole_level(**physics: float) -> Level:
    values = {"length": 0.5, "masspole": 0.1, "masscart": 1.0, "gravity": 9.8, "force_mag": 10.0}
    values.update(physics)
    return make_level(CARTPOLE, values, "hand-built")


def test_cartpole_recomputes_total_mass_and_polemass_length():
    family = CartPolePhysicsFamily(DEFAULTS)
    env = family.make_env(_cartpole_level(length=0.6, masspole=0.3, masscart=1.2)).unwrapped
    assert env.masspole == 0.3 and env.length == 0.6 and env.masscart == 1.2
    # Stale values would be gymnasium's defaults, 1.1 and 0.05.
    assert env.total_mass == pytest.approx(1.5)
    assert env.polemass_length == pytest.approx(0.18)


def _rollout_states(family: CartPolePhysicsFamily, level: Level) -> np.ndarray:
    env = family.make_env(level)
    env.reset(seed=7)
    states = [env.step(action)[0] for action in (1, 1, 0, 1, 0, 0, 1, 1)]
    return np.array(states)


def test_cartpole_dynamics_depend_on_the_level():
    family = CartPolePhysicsFamily(DEFAULTS)
    light = _cartpole_level(masspole=0.05, length=0.3)
    heavy = _cartpole_level(masspole=0.45, length=0.7)
    np.testing.assert_array_equal(_rollout_states(family, light), _rollout_states(family, light))
    assert not np.allclose(_rollout_states(family, light), _rollout_states(family, heavy))


def test_cartpole_iid_split_is_disjoint_and_inside_training_ranges():
    split = build_split(CARTPOLE, "iid", 20, 20, seed=0)
    assert not set(_fingerprints(split.train)) & set(_fingerprints(split.test))
    for factor in FACTORS:
        low, high = DEFAULTS.train_range(factor)
        for levels in (split.train, split.test):
            values = _values(levels, factor)
            assert np.all((values >= low) & (values <= high))


def test_cartpole_interpolation_uses_even_stripes_for_train_and_odd_for_test():
    split = build_split(CARTPOLE, "interpolation", 30, 30, seed=1)
    for factor in FACTORS:
        low, high = DEFAULTS.train_range(factor)
        width = (high - low) / 5
        for levels, allowed in ((split.train, (0, 2, 4)), (split.test, (1, 3))):
            for value in _values(levels, factor):
                assert low <= value <= high
                assert any(low + k * width <= value <= low + (k + 1) * width for k in allowed), \
                    (factor, value)
        # Both test stripes are used, and the training values straddle them.
        test_stripes = {int((v - low) // width) for v in _values(split.test, factor)}
        assert test_stripes == {1, 3}


def test_cartpole_extrapolation_puts_every_test_factor_outside_the_training_range():
    split = build_split(CARTPOLE, "extrapolation", 10, 30, seed=2)
    below_and_above = set()
    for factor in FACTORS:
        low, high = DEFAULTS.train_range(factor)
        outer_low, outer_high = DEFAULTS.outer_range(factor)
        train = _values(split.train, factor)
        assert np.all((train >= low) & (train <= high))
        for value in _values(split.test, factor):
            assert outer_low <= value < low or high < value <= outer_high, (factor, value)
            below_and_above.add(value > high)
    assert below_and_above == {False, True}


def test_cartpole_combinatorial_trains_single_high_factors_and_tests_combinations():
    split = build_split(CARTPOLE, "combinatorial", 12, 20, seed=3)
    high_in_train = set()
    for level in split.train:
        highs = {f for f in FACTORS if _is_high(level.params[f], f)}
        assert len(highs) <= 1
        high_in_train |= highs
    # Every high half is seen in training: only the combinations are new at test time.
    assert high_in_train == set(FACTORS)
    for level in split.test:
        assert sum(_is_high(level.params[f], f) for f in FACTORS) >= 2


def test_cartpole_combinatorial_needs_every_training_pattern():
    with pytest.raises(ConfigError) as info:
        build_split(CARTPOLE, "combinatorial", 5, 3)
    assert info.value.path == "train_levels"


@pytest.mark.parametrize(("params", "path"), [
    ({"length": [0.75, 0.25]}, "params.length"),
    ({"gravity": [-1.0, 9.8]}, "params.gravity"),
    ({"length_outer": [0.3, 1.0]}, "params.length_outer"),
    ({"force_mag_outer": [1.0, 12.0]}, "params.force_mag_outer"),
    ({"lenght": [0.2, 0.4]}, "params.lenght"),
])
def test_cartpole_bad_ranges_are_located(params, path):
    with pytest.raises(ConfigError) as info:
        build_split(CARTPOLE, "iid", 3, 3, **params)
    assert info.value.path == path


# --- splits in general -----------------------------------------------------------------------


@pytest.mark.parametrize(("family_id", "split"), [
    (CARTPOLE, "combinatorial"), (FROZENLAKE, "extrapolation"), (CORRIDOR, "iid"),
])
def test_same_arguments_give_the_same_levels_and_another_seed_others(family_id, split):
    first = build_split(family_id, split, 6, 3, seed=0)
    again = build_split(family_id, split, 6, 3, seed=0)
    other = build_split(family_id, split, 6, 3, seed=1)
    assert _fingerprints(first.train) == _fingerprints(again.train)
    assert _fingerprints(first.test) == _fingerprints(again.test)
    assert _fingerprints(first.train) != _fingerprints(other.train)


def test_training_levels_do_not_depend_on_the_number_of_test_levels():
    few = build_split(CARTPOLE, "extrapolation", 8, 2, seed=4)
    many = build_split(CARTPOLE, "extrapolation", 8, 20, seed=4)
    assert _fingerprints(few.train) == _fingerprints(many.train)


def test_a_split_that_shares_a_level_is_rejected_with_the_fingerprint():
    family = FakeCorridorFamily(FakeCorridorConfig())
    shared = make_level(CORRIDOR, {"length": 4, "start": 0}, "len=4,start=0")
    other = make_level(CORRIDOR, {"length": 5, "start": 1}, "len=5,start=1")
    with pytest.raises(ConfigError) as info:
        Split(CORRIDOR, "mine", (shared, other), (shared,), family)
    assert info.value.path == "split"
    assert shared.fingerprint[:12] in str(info.value)
    assert "mine" in str(info.value)


def test_a_split_without_test_levels_is_rejected():
    family = FakeCorridorFamily(FakeCorridorConfig())
    level = make_level(CORRIDOR, {"length": 4, "start": 0}, "len=4,start=0")
    with pytest.raises(ConfigError, match="no test levels"):
        Split(CORRIDOR, "mine", (level,), (), family)


def test_unknown_split_names_the_choices_and_the_closest():
    with pytest.raises(ConfigError) as info:
        build_split(CARTPOLE, "extrapolaton", 3, 3)
    assert info.value.path == "split"
    assert info.value.suggestion == "extrapolation"
    assert "interpolation" in info.value.allowed


@pytest.mark.parametrize(("kwargs", "path"), [
    ({"family_id": "gymnasium/cartpole"}, "id"),
    ({"train_levels": 0}, "train_levels"),
    ({"test_levels": 2.5}, "test_levels"),
    ({"seed": -1}, "seed"),
    ({"size": 2}, "params.size"),
    ({"p_frozen": 1.0}, "params.p_frozen"),
    ({"test_p_frozen": 0.8}, "params.test_p_frozen"),
    ({"p_frozen": 0.05}, "params.test_p_frozen"),
    ({"slippery": True}, "params.slippery"),
])
def test_bad_arguments_are_located(kwargs, path):
    arguments = {"family_id": FROZENLAKE, "split": "iid", "train_levels": 3, "test_levels": 3}
    arguments.update(kwargs)
    with pytest.raises(ConfigError) as info:
        build_split(**arguments)
    assert info.value.path == path


def test_split_refuses_a_level_of_another_family():
    split = build_split(CORRIDOR, "iid", 2, 2)
    with pytest.raises(ValueError, match="belongs to"):
        split.make_env(_cartpole_level())


# --- FrozenLake maps -------------------------------------------------------------------------


def _reachable_by_dynamics(rows: list[str]) -> bool:
    """Brute force: close the set of states reachable under FrozenLake's own transitions."""
    env = FrozenLakeEnv(desc=rows, is_slippery=False)
    goal = "".join(rows).index("G")
    reached, frontier = {0}, [0]
    while frontier:
        state = frontier.pop()
        for action in range(4):
            for _, nxt, _, terminated in env.P[state][action]:
                if nxt not in reached:
                    reached.add(nxt)
                    if not terminated:
                        frontier.append(nxt)
    return goal in reached


def test_bfs_agrees_with_brute_force_on_every_3x3_map():
    for cells in itertools.product("FH", repeat=7):
        flat = "S" + "".join(cells) + "G"
        rows = [flat[0:3], flat[3:6], flat[6:9]]
        assert is_solvable(rows) == _reachable_by_dynamics(rows), rows


def test_generated_maps_are_solvable_distinct_and_reproducible():
    split = build_split(FROZENLAKE, "iid", 12, 12, seed=5, size=5, p_frozen=0.7)
    maps = [tuple(level.params["map"]) for level in split.train + split.test]
    assert len(set(maps)) == len(maps)
    assert all(_reachable_by_dynamics(list(rows)) for rows in maps)
    for seed in range(30):
        rows = draw_map(5, 0.7, seed)
        if rows is not None:
            assert rows == generate_random_map(5, 0.7, seed)


def test_extrapolation_test_maps_have_more_holes():
    split = build_split(FROZENLAKE, "extrapolation", 30, 30, seed=6, size=6, p_frozen=0.9,
                        test_p_frozen=0.6)
    holes = [sum(row.count("H") for row in level.params["map"])
             for level in split.train + split.test]
    assert np.mean(holes[30:]) > np.mean(holes[:30]) + 3


def test_the_map_is_part_of_the_observation():
    family = FrozenLakeMapsFamily(FrozenLakeMapsConfig(size=3))
    open_map = make_level(FROZENLAKE, {"map": ["SFF", "FFF", "FFG"], "is_slippery": False}, "a")
    holey = make_level(FROZENLAKE, {"map": ["SFF", "FHH", "FFG"], "is_slippery": False}, "b")
    obs_open, _ = family.make_env(open_map).reset(seed=0)
    obs_holey, _ = family.make_env(holey).reset(seed=0)
    assert obs_open.dtype == np.float32 and obs_open.shape == (36,)
    assert not np.array_equal(obs_open, obs_holey)
    planes = obs_holey.reshape(4, 3, 3)
    np.testing.assert_array_equal(planes[1], [[0, 0, 0], [0, 1, 1], [0, 0, 0]])
    np.testing.assert_array_equal(planes[3], [[1, 0, 0], [0, 0, 0], [0, 0, 0]])
    assert planes.sum(axis=0).max() == 2  # agent on the start cell, one map plane per cell


def test_success_is_reported_on_the_step_that_reaches_the_goal():
    family = FrozenLakeMapsFamily(FrozenLakeMapsConfig(size=3))
    env = family.make_env(make_level(FROZENLAKE, {"map": ["SFF", "FHF", "FFG"],
                                                  "is_slippery": False}, "c"))
    _, info = env.reset(seed=0)
    assert info["success"] is False
    right, down = 2, 1
    results = [env.step(action) for action in (right, right, down, down)]
    assert [r[4]["success"] for r in results] == [False, False, False, True]
    assert [r[1] for r in results] == [0.0, 0.0, 0.0, 1.0]
    assert results[-1][2] is True


def test_frozenlake_episodes_are_truncated_at_four_n_squared_steps():
    split = build_split(FROZENLAKE, "iid", 1, 1, size=5)
    assert split.max_episode_steps == 100
    env = split.make_env(split.train[0])
    env.reset(seed=0)
    left = 0  # walking into the left wall from the start never ends the episode
    steps = 0
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(left)
        steps += 1
        assert not terminated
    assert steps == 100


def test_impossible_map_counts_say_how_many_maps_exist():
    with pytest.raises(ConfigError) as info:
        build_split(FROZENLAKE, "iid", 60, 1, size=3)
    assert info.value.path == "train_levels"
    assert "distinct solvable 3x3 maps" in str(info.value)
    with pytest.raises(ConfigError) as info:
        build_split(FROZENLAKE, "iid", 3, 3, size=12, p_frozen=0.3)
    assert info.value.path == "test_levels"  # held-out maps are drawn first


# --- fake corridor ---------------------------------------------------------------------------


def test_corridor_levels_share_one_observation_shape_and_pay_at_the_end():
    split = build_split(CORRIDOR, "iid", 4, 4)
    shapes = {split.make_env(level).observation_space.shape for level in split.train + split.test}
    assert shapes == {(10,)}
    level = split.test[0]
    env = split.make_env(level)
    env.reset(seed=0)
    steps_needed = level.params["length"] - 1 - level.params["start"]
    for step in range(steps_needed):
        _, reward, terminated, _, info = env.step(1)
        assert terminated == (step == steps_needed - 1) == info["success"]
    assert reward == 1.0


def test_corridor_rejects_more_levels_than_it_has():
    # lengths 3..4 give 2 + 3 = 5 (length, start) levels.
    with pytest.raises(ConfigError) as info:
        build_split(CORRIDOR, "iid", 3, 3, max_length=4)
    assert info.value.path == "test_levels"
    with pytest.raises(ConfigError) as info:
        build_split(CORRIDOR, "iid", 3, 3, min_length=5, max_length=4)
    assert info.value.path == "params.max_length"


# --- MultiLevelEnv ---------------------------------------------------------------------------


def _level_sequence(env: MultiLevelEnv, seed: int, resets: int = 20) -> list[int]:
    sequence = [env.reset(seed=seed)[1]["level"]]
    sequence += [env.reset()[1]["level"] for _ in range(resets - 1)]
    return sequence


def test_multilevel_env_samples_levels_and_is_deterministic_under_a_seed():
    split = build_split(CORRIDOR, "iid", 5, 2)
    env = MultiLevelEnv(split.make_env, split.train)
    first = _level_sequence(env, seed=0)
    assert len(set(first)) >= 3
    assert _level_sequence(env, seed=0) == first
    assert _level_sequence(env, seed=1) != first


def test_multilevel_env_observes_the_drawn_level():
    split = build_split(CORRIDOR, "iid", 5, 2)
    env = MultiLevelEnv(split.make_env, split.train)
    for seed in range(10):
        obs, info = env.reset(seed=seed)
        level = split.train[info["level"]]
        expected, _ = split.make_env(level).reset(seed=0)
        np.testing.assert_array_equal(obs, expected)


def test_multilevel_env_rejects_levels_with_other_spaces():
    small = FrozenLakeMapsFamily(FrozenLakeMapsConfig(size=3))
    large = FrozenLakeMapsFamily(FrozenLakeMapsConfig(size=4))
    levels = [make_level(FROZENLAKE, {"map": ["SFF", "FFF", "FFG"], "is_slippery": False}, "3"),
              make_level(FROZENLAKE, {"map": ["SFFF", "FFFF", "FFFF", "FFFG"],
                                      "is_slippery": False}, "4")]

    def make_env(level: Level) -> gym.Env:
        return (small if len(level.params["map"]) == 3 else large).make_env(level)

    env = MultiLevelEnv(make_env, levels)
    with pytest.raises(ValueError, match="spaces"):
        for seed in range(50):
            env.reset(seed=seed)


# -- native vector env --------------------------------------------------------------------


def test_cartpole_vector_env_matches_the_per_level_env() -> None:
    """Same level, same start state, same actions → the same trajectory as CartPolePhysicsEnv."""
    split = build_split("gymnasium/cartpole-physics", "extrapolation", 3, 2, seed=4)
    vec = split.family.make_vector_env(split.train, 4)
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    for env_index in range(4):
        level = split.train[int(vec.level_index[env_index])]
        single = split.make_env(level)
        single.reset(seed=0)
        single.unwrapped.state = vec.state[:, env_index].copy()
        for _ in range(30):
            actions = rng.integers(0, 2, size=4)
            obs, reward, terminated, truncated, info = vec.step(actions)
            s_obs, s_reward, s_term, s_trunc, _ = single.step(int(actions[env_index]))
            assert s_reward == reward[env_index]
            assert s_term == terminated[env_index]
            done_obs = info["final_obs"][env_index] if terminated[env_index] else obs[env_index]
            np.testing.assert_allclose(done_obs, s_obs, rtol=1e-5, atol=1e-6)
            if terminated[env_index]:
                break
        vec.reset(seed=0)


def test_cartpole_vector_env_redraws_levels_and_resets_in_the_same_step() -> None:
    split = build_split("gymnasium/cartpole-physics", "iid", 5, 2, seed=0)
    vec = split.family.make_vector_env(split.train, 8)
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, _ = vec.reset(seed=1)
    seen = set(vec.level_index.tolist())
    ended = 0
    for _ in range(300):
        obs, reward, terminated, truncated, info = vec.step(np.ones(8, dtype=np.int64))
        done = terminated | truncated
        if done.any():
            ended += int(done.sum())
            for i in np.flatnonzero(done):
                # the returned obs is already the next episode's start (|x| <= 0.05)
                assert np.all(np.abs(obs[i]) <= 0.05)
                assert info["final_obs"][i] is not None
            seen |= set(vec.level_index.tolist())
        # derived quantities follow the current level of every env
        np.testing.assert_allclose(vec.total_mass, vec.masspole + vec.masscart)
        np.testing.assert_allclose(vec.polemass_length, vec.masspole * vec.length)
    assert ended > 8
    assert len(seen) == 5
    # the level draw is seeded by reset(seed)
    vec.reset(seed=1)
    again = split.family.make_vector_env(split.train, 8)
    again.reset(seed=1)
    np.testing.assert_array_equal(vec.level_index, again.level_index)


def test_frozenlake_sweeps_keep_their_held_out_maps_and_nest_training_maps():
    small = build_split(FROZENLAKE, "iid", 4, 32, size=4)
    large = build_split(FROZENLAKE, "iid", 64, 32, size=4)
    assert [lv.fingerprint for lv in small.test] == [lv.fingerprint for lv in large.test]
    assert [lv.fingerprint for lv in small.train] == [lv.fingerprint for lv in large.train[:4]]


@pytest.mark.parametrize("slippery", [False, True])
def test_frozenlake_vector_env_follows_the_level_env_transition_table(slippery: bool) -> None:
    split = build_split(FROZENLAKE, "iid", 3, 2, size=4, is_slippery=slippery)
    vec = split.family.make_vector_env(split.train, 64)
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, _ = vec.reset(seed=0)
    rng = np.random.default_rng(0)
    singles = [split.make_env(level) for level in split.train]
    for single in singles:
        single.reset(seed=0)
    for _ in range(200):
        level, state = vec.level_index.copy(), vec._state.copy()
        for i in range(4):  # observations are the level env's for the same map and cell
            env = singles[level[i]].unwrapped
            np.testing.assert_array_equal(obs[i], env._observe(int(state[i])))
        actions = rng.integers(0, 4, size=64)
        obs, reward, terminated, truncated, info = vec.step(actions)
        reached = np.where(terminated | truncated,
                           [np.argmax(o[-16:]) if o is not None else -1
                            for o in info.get("final_obs", [None] * 64)],
                           np.argmax(obs[:, -16:], axis=1))
        for i in range(64):
            env = singles[level[i]].unwrapped
            outcomes = {nxt: (prob, rew, term)
                        for prob, nxt, rew, term in env.P[int(state[i])][int(actions[i])]}
            assert reached[i] in outcomes  # a successor the table allows, with its reward
            prob, rew, term = outcomes[reached[i]]
            assert prob > 0 and reward[i] == rew and terminated[i] == term
    if not slippery:
        # deterministic maps: every env moved exactly as the table says
        assert all(len(v) == 1 for env in singles for row in env.unwrapped.P.values()
                   for v in row.values())
