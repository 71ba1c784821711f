"""``[[env]] agents`` and ``attacks``: an env entry narrows its part of the run matrix, and the
validator checks only the combinations that run."""

from __future__ import annotations

from collections import Counter

import pytest

from harness.errors import ConfigError
from harness.suite import expand, load_suite

SUITE = """
[suite]
name = "narrow"
seeds = 2

[budget]
frames = 1000
eval_episodes = 1

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 2
test_levels = 2
{corridor}

[[env]]
id = "fake/point-reach"
split = "iid"
train_levels = 2
test_levels = 2
{reach}

[[agent]]
name = "dqn"
id = "dqn"

[[agent]]
name = "sac"
id = "sac"

[[attack]]
id = "reward_flip"

[[detector]]
id = "td_residual"
mode = "drop"
"""


def cells(specs) -> Counter[tuple[str, str, str, str]]:  # noqa: ANN001
    return Counter((s.env.label, s.agent.label, s.attack_label, s.defense_label) for s in specs)


def test_agents_and_attacks_narrow_the_matrix_of_their_env(write_suite) -> None:  # noqa: ANN001
    # sac cannot act on the corridor's discrete actions: listing only dqn there makes the
    # suite valid; the point-reach env gets its clean, undefended runs only
    suite = load_suite(write_suite(SUITE.format(corridor='agents = ["dqn"]',
                                                reach="attacks = false")))
    specs = expand(suite)
    assert cells(specs) == Counter({
        ("fake/corridor", "dqn", "none", "none"): 2,
        ("fake/corridor", "dqn", "none", "td_residual"): 2,
        ("fake/corridor", "dqn", "reward_flip", "none"): 2,
        ("fake/corridor", "dqn", "reward_flip", "td_residual"): 2,
        ("fake/point-reach", "dqn", "none", "none"): 2,
        ("fake/point-reach", "sac", "none", "none"): 2,
    })
    assert len({s.run_id for s in specs}) == len(specs)


def test_narrowing_keeps_the_run_ids_of_the_runs_that_stay(write_suite) -> None:  # noqa: ANN001
    full = load_suite(write_suite(SUITE.format(corridor='agents = ["dqn"]', reach=""),
                                  "full.toml"))
    narrow = load_suite(write_suite(SUITE.format(corridor='agents = ["dqn"]',
                                                 reach='agents = ["sac"]\nattacks = false'),
                                    "narrow.toml"))
    ids = {s.run_id for s in expand(full)}
    kept = expand(narrow)
    assert kept and {s.run_id for s in kept} < ids
    assert full.suite_hash() != narrow.suite_hash()


def test_without_the_keys_the_suite_hash_is_the_one_baselines_were_written_with(
        write_suite) -> None:  # noqa: ANN001
    plain = load_suite(write_suite(SUITE.format(corridor='agents = ["dqn"]', reach=""),
                                   "plain.toml"))
    spelled = load_suite(write_suite(SUITE.format(corridor='agents = ["dqn"]',
                                                  reach="attacks = true"), "spelled.toml"))
    assert plain.suite_hash() == spelled.suite_hash()


def test_an_unknown_agent_name_lists_the_agent_entries(write_suite) -> None:  # noqa: ANN001
    path = write_suite(SUITE.format(corridor='agents = ["dqn", "sacc"]', reach=""))
    with pytest.raises(ConfigError) as info:
        load_suite(path)
    assert str(info.value) == (f"{path}: env[0].agents[1]: given 'sacc' (str); allowed: dqn, sac; "
                               "did you mean 'sac'?")


def test_an_agent_is_still_checked_on_every_env_it_runs_on(write_suite) -> None:  # noqa: ANN001
    path = write_suite(SUITE.format(corridor="", reach=""))
    with pytest.raises(ConfigError, match=r"agent\[1\]\.id: given 'sac' \(str\); allowed: an agent for "
                                          r"discrete actions \(env 'fake/corridor'\)"):
        load_suite(path)


def test_an_attack_is_checked_only_on_the_envs_it_crosses(write_suite) -> None:  # noqa: ANN001
    # an action index for reward_targeted fits the corridor, not point-reach's action vectors
    targeted = SUITE.replace('id = "reward_flip"',
                             'id = "reward_targeted"\nparams = {{ target_action = 1 }}')
    with pytest.raises(ConfigError, match=r"attack\[0\]\.params\.target_action: given 1"):
        load_suite(write_suite(targeted.format(corridor='agents = ["dqn"]', reach=""),
                               "checked.toml"))
    suite = load_suite(write_suite(targeted.format(corridor='agents = ["dqn"]',
                                                   reach="attacks = false"), "skipped.toml"))
    assert {s.env.label for s in expand(suite) if s.attack_label != "none"} == {"fake/corridor"}


@pytest.mark.parametrize(("line", "path"), [
    ("agents = []", "env[0].agents"),
    ('agents = "dqn"', "env[0].agents"),
    ('attacks = "no"', "env[0].attacks"),
])
def test_malformed_keys_are_located(write_suite, line: str, path: str) -> None:  # noqa: ANN001
    file = write_suite(SUITE.format(corridor=line, reach=""))
    with pytest.raises(ConfigError) as info:
        load_suite(file)
    assert str(info.value).startswith(f"{file}: {path}: ")
