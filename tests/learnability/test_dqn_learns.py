"""Learnability: DQN must learn tiny tasks within seconds (marker ``slow``).

Budgets were chosen so that every seed in 0..9 passes (measured on a 2-core CPU), and the
tests use seeds 0, 1, 2:

- ``fake/corridor`` (lengths 6-8): 4,000 frames, about 0.7 s a seed; 3,000 frames already
  solve every training level on seeds 0..9.
- ``gymnasium/frozenlake-maps`` 4x4, 4 training maps: 20,000 frames, about 4 s a seed;
  15,000 frames gave success/train >= 0.75 on 10 of 10 seeds but with little margin.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from harness.envs import build_split
from harness.runner import run_one
from harness.runner.evaluate import evaluate_levels
from harness.runner.run import _build_agent, _seed_everything
from harness.suite import RunSpec, expand, load_suite

pytestmark = pytest.mark.slow

SEEDS = [0, 1, 2]

CORRIDOR = """
[suite]
name = "learn-corridor"
seeds = [0, 1, 2]

[budget]
frames = 4_000
eval_episodes = 1

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 6
test_levels = 3
params = { min_length = 6, max_length = 8 }

[[agent]]
name = "dqn"
id = "dqn"
params = { learning_starts = 200, batch_size = 32, num_envs = 4, lr = 1e-3, gamma = 0.9, target_update_frames = 200 }
critic = { id = "mlp", params = { hidden = [32] } }
"""

FROZENLAKE = """
[suite]
name = "learn-frozenlake"
seeds = [0, 1, 2]

[budget]
frames = 20_000
eval_episodes = 1

[[env]]
id = "gymnasium/frozenlake-maps"
split = "iid"
train_levels = 4
test_levels = 2
params = { size = 4 }

[[agent]]
name = "dqn"
id = "dqn"
params = { learning_starts = 500, batch_size = 64, num_envs = 8, lr = 1e-3, gamma = 0.95, target_update_frames = 500, train_every_frames = 8, AGENT_PARAMS }
critic = { id = "mlp", params = { hidden = [64] } }
"""


def specs_of(text: str, directory: Path) -> dict[int, RunSpec]:
    path = directory / "suite.toml"
    path.write_text(text)
    return {spec.seed: spec for spec in expand(load_suite(path))}


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory) -> dict[int, RunSpec]:
    return specs_of(CORRIDOR, tmp_path_factory.mktemp("corridor"))


def frozenlake(directory: Path, **agent_params: object) -> dict[int, RunSpec]:
    extra = ", ".join(f"{k} = {v}" for k, v in agent_params.items())
    text = FROZENLAKE.replace(", AGENT_PARAMS", f", {extra}" if extra else "")
    return specs_of(text, directory)


def untrained_success(spec: RunSpec) -> float:
    """success/train of the greedy policy of the freshly built (untrained) agent."""
    _seed_everything(spec.seed)
    split = build_split(spec.env.id, spec.env.split, spec.env.train_levels,
                        spec.env.test_levels, seed=spec.env.level_seed, **spec.env.params)
    agent, _ = _build_agent(spec, split)
    result = evaluate_levels(split.make_env, split.train, spec.budget.eval_episodes,
                             seed=12345, gamma=agent.config.gamma, q_function=agent.q_values)
    return float(np.mean(result.successes))


@pytest.mark.parametrize("seed", SEEDS)
def test_dqn_solves_every_corridor_training_level(corridor: dict[int, RunSpec],
                                                  seed: int) -> None:
    record = run_one(corridor[seed])
    assert record.status == "ok", record.error
    metrics = record.metrics
    assert metrics["success/train"] == 1.0
    assert metrics["return/train"] == pytest.approx(1.0)
    # the task is not trivial: neither the uniform-random nor the untrained policy solves it
    assert metrics["return/random/train"] < 1.0
    assert untrained_success(corridor[seed]) < 1.0


@pytest.mark.parametrize("seed", SEEDS)
def test_dqn_learns_frozenlake_training_maps(tmp_path: Path, seed: int) -> None:
    record = run_one(frozenlake(tmp_path)[seed])
    assert record.status == "ok", record.error
    assert record.metrics["success/train"] >= 0.75
    assert record.metrics["return/random/train"] < 0.75


@pytest.mark.parametrize("seed", SEEDS)
def test_n_step_dqn_learns_frozenlake_training_maps(tmp_path: Path, seed: int) -> None:
    # FrozenLake ends episodes in holes and at the goal, so many 3-step windows reach a
    # terminal state; they must not bootstrap from it.
    record = run_one(frozenlake(tmp_path, n_step=3)[seed])
    assert record.status == "ok", record.error
    assert record.metrics["success/train"] >= 0.75
