"""Learnability: the continuous-action agents must reach the goals of ``fake/point-reach``
within seconds (marker ``slow``).

Eight training goals in 2-d, greedy evaluation on every training level (2 episodes each).
Budgets were chosen on a 2-core CPU shared with other jobs (10 seeds each, seeds 0..9; the
tests use 0, 1, 2):

- ``sac``: 2,400 frames, one update per 8 frames (275 updates of batch 256, lr 3e-3), about
  3-5 s a seed: success/train >= 0.9375 on 10 of 10 seeds;
- ``td3``: 3,200 frames, same update schedule (375 updates), about 3-5 s a seed:
  success/train >= 0.9375 on 9 of 10 seeds (seed 8: 0.625);
- ``dqn`` (DecQN, 3 bins per dimension): 5,000 frames, 3-step returns, [64, 64] critic, about
  5-6 s a seed: success/train >= 0.875 on 10 of 10 seeds.

An SAC or TD3 update (TorchRL's losses, twin critics, batch 256) costs several DecQN updates
(docs/measurements/throughput.md), so the actor-critics get fewer, larger updates.
"""

from __future__ import annotations

import numpy as np
import pytest

from harness.envs import build_split
from harness.runner import run_one
from harness.runner.evaluate import evaluate_levels, greedy_policy
from harness.runner.run import _build_agent, _seed_everything
from harness.suite import RunSpec, expand, load_suite

pytestmark = pytest.mark.slow

SEEDS = [0, 1, 2]

SUITE = """
[suite]
name = "learn-point-reach"
seeds = [0, 1, 2]

[budget]
frames = {frames}
eval_episodes = 2

[[env]]
id = "fake/point-reach"
split = "iid"
train_levels = 8
test_levels = 4

[[agent]]
name = "{agent}"
id = "{agent}"
params = {{ learning_starts = 200, num_envs = 4, gamma = 0.9, {params} }}
critic = {{ id = "mlp", params = {{ hidden = {hidden} }} }}
"""

ACTOR_CRITIC = ("batch_size = 256, train_every_frames = 8, lr_actor = 3e-3, lr_critic = 3e-3, "
                "actor_hidden = [32, 32]")
AGENTS: dict[str, dict[str, object]] = {
    "sac": {"frames": 2_400, "hidden": "[32, 32]",
            "params": f"{ACTOR_CRITIC}, lr_alpha = 3e-3, alpha_init = 0.1"},
    "td3": {"frames": 3_200, "hidden": "[32, 32]",
            "params": f"{ACTOR_CRITIC}, exploration_noise = 0.2"},
    "dqn": {"frames": 5_000, "hidden": "[64, 64]",
            "params": ("batch_size = 128, train_every_frames = 4, lr = 1e-3, "
                       "target_update_frames = 200, n_step = 3")},
}


@pytest.fixture(scope="module")
def specs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[int, RunSpec]]:
    out = {}
    for agent, knobs in AGENTS.items():
        path = tmp_path_factory.mktemp(agent) / "suite.toml"
        path.write_text(SUITE.format(agent=agent, **knobs))
        out[agent] = {spec.seed: spec for spec in expand(load_suite(path))}
    return out


def untrained_success(spec: RunSpec) -> float:
    """success/train of the greedy policy of the freshly built (untrained) agent."""
    _seed_everything(spec.seed)
    split = build_split(spec.env.id, spec.env.split, spec.env.train_levels,
                        spec.env.test_levels, seed=spec.env.level_seed, **spec.env.params)
    agent, _ = _build_agent(spec, split)
    result = evaluate_levels(split.make_env, split.train, spec.budget.eval_episodes, seed=12345,
                             gamma=agent.config.gamma, policy=greedy_policy(agent))
    return float(np.mean(result.successes))


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("agent", list(AGENTS))
def test_agent_reaches_the_training_goals(specs: dict[str, dict[int, RunSpec]], agent: str,
                                          seed: int) -> None:
    spec = specs[agent][seed]
    record = run_one(spec)
    assert record.status == "ok", record.error
    m = record.metrics
    assert m["success/train"] >= 0.75
    assert m["return/train"] > m["return/random/train"] + 3.0
    # the task is not trivial: neither the uniform-random nor the untrained policy solves it
    assert untrained_success(spec) < 0.5

