"""``gymnasium/seeds`` and ``gymnasium/params`` end to end through the CLI: tiny suites reach
``ok`` with generalization metrics, on standard envs and on an env of the user's own module."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from harness.cli import main
from harness.store import Store

ROOT = Path(__file__).resolve().parents[2]

SUITE = """
[suite]
name = "{name}"
seeds = [0]

[budget]
frames = {frames}
eval_episodes = 1

[[env]]
id = "{family}"
split = "{split}"
train_levels = 2
test_levels = 2
params = {params}

[[agent]]
name = "{agent}"
id = "{agent}"
params = {{ learning_starts = 32, batch_size = 16, num_envs = 2, {agent_params} }}
critic = {{ id = "mlp", params = {{ hidden = [16] }} }}
"""

# A user's env module: importing it registers the env (gymnasium's "module:EnvId" syntax
# imports it in every process that builds the env).
USER_ENV_MODULE = '''
import gymnasium as gym
import numpy as np


class Chain(gym.Env):
    """Walk right along a chain of cells from a random start; the last cell pays 1."""

    def __init__(self, cells=6):
        self.cells = cells
        self.observation_space = gym.spaces.Box(0.0, 1.0, (cells,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)

    def _obs(self):
        obs = np.zeros(self.cells, dtype=np.float32)
        obs[self.position] = 1.0
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = int(self.np_random.integers(self.cells - 1))
        return self._obs(), {}

    def step(self, action):
        self.position = max(0, min(self.cells - 1, self.position + (1 if action else -1)))
        done = self.position == self.cells - 1
        return self._obs(), float(done), done, False, {}


gym.register("UserChain-v0", entry_point=Chain, max_episode_steps=20)
'''


def _suite(tmp_path: Path, **fields: str) -> Path:
    defaults = {"name": "gym", "frames": "300", "split": "iid", "agent": "dqn",
                "agent_params": "collect_frames = 32"}
    path = tmp_path / "suite.toml"
    path.write_text(SUITE.format(**{**defaults, **fields}))
    return path


def _runs(results: Path) -> list[tuple[dict, dict]]:
    with Store.in_results(results, create=False) as store:
        metrics = store.metrics()
        return [(run, metrics.get(run["run_id"], {})) for run in store.runs()]


def _assert_ok_with_returns(results: Path, family: str) -> None:
    runs = _runs(results)
    assert runs, "no run was stored"
    for run, metrics in runs:
        assert run["env"] == family
        assert run["status"] == "ok", run["error"]
        assert {"return/train", "return/test"} <= set(metrics)


def test_gymnasium_seeds_on_cartpole_runs_to_ok(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = _suite(tmp_path, family="gymnasium/seeds", params='{ env_id = "CartPole-v1" }')
    results = tmp_path / "results"
    code = main(["run", str(suite), "--results", str(results), "--executor", "serial",
                 "--quiet", "--no-leaderboard"])
    assert code == 0, capsys.readouterr().err
    _assert_ok_with_returns(results, "gymnasium/seeds")


def test_gymnasium_params_on_pendulum_runs_sac_to_ok(
        tmp_path: Path, capsys) -> None:  # noqa: ANN001
    params = ('{ env_id = "Pendulum-v1", max_episode_steps = 40, '
              'grid = { g = { low = 2.0, high = 12.0 } } }')
    suite = _suite(tmp_path, family="gymnasium/params", split="extrapolation", params=params,
                   agent="sac", agent_params="collect_frames = 32, actor_hidden = [16]")
    results = tmp_path / "results"
    code = main(["run", str(suite), "--results", str(results), "--executor", "serial",
                 "--quiet", "--no-leaderboard"])
    assert code == 0, capsys.readouterr().err
    _assert_ok_with_returns(results, "gymnasium/params")


@pytest.mark.parametrize(("family", "params", "agent", "path", "detail"), [
    ("gymnasium/seeds", '{ env_id = "CartPole-v1" }', "sac", "agent[0].id",
     "an agent for discrete actions"),
    ("gymnasium/params", '{ env_id = "Pendulum-v1", grid = { g = { low = 9.0, high = 10.0 } } }',
     "dqn", None, None),
    ("gymnasium/seeds", '{ env_id = "Blackjack-v1" }', "dqn", "env[0].params.env_id",
     "observation space Tuple("),
    ("gymnasium/params", '{ env_id = "Pendulum-v1", grid = { gravity = [9.0, 10.0] } }',
     "dqn", "env[0].params.grid.gravity", "given keyword 'gravity'; allowed: g"),
])
def test_validate_checks_the_env_against_the_agent(
        tmp_path: Path, capsys, family: str, params: str, agent: str,  # noqa: ANN001
        path: str | None, detail: str | None) -> None:
    agent_params = "collect_frames = 32" + (", actor_hidden = [16]" if agent == "sac" else "")
    suite = _suite(tmp_path, family=family, params=params, agent=agent,
                   agent_params=agent_params)
    code = main(["validate", str(suite)])
    err = " ".join(capsys.readouterr().err.split())
    if path is None:  # dqn acts on Box actions as DecQN
        assert code == 0, err
        return
    assert code == 2
    assert f"{suite}: {path}: given" in err and detail in err and "allowed" in err


@pytest.fixture
def chain_registered_here(tmp_path: Path):  # noqa: ANN201
    """``UserChain-v0``, registered in this process by loading the user's module from its file
    (no import path needed: the serial executor builds every env here)."""
    path = tmp_path / "user_envs_here.py"
    path.write_text(USER_ENV_MODULE)
    spec = importlib.util.spec_from_file_location("user_envs_here", path)
    assert spec is not None and spec.loader is not None
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    yield "UserChain-v0"
    gym.registry.pop("UserChain-v0")


ATTACK_AND_DETECTOR = """
[[attack]]
id = "state_trigger"
params = { rate = 0.1, dims = [0], value = 5.0, target_action = 1, reward = 1.0, mode = "weak" }

[[detector]]
id = "td_residual"
"""


def test_a_users_env_registered_in_this_process_gets_security_and_detection_metrics(
        chain_registered_here: str, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = _suite(tmp_path, family="gymnasium/seeds",
                   params=f'{{ env_id = "{chain_registered_here}" }}')
    suite.write_text(suite.read_text() + ATTACK_AND_DETECTOR)
    results = tmp_path / "results"
    code = main(["run", str(suite), "--results", str(results), "--executor", "serial",
                 "--quiet", "--no-leaderboard"])
    assert code == 0, capsys.readouterr().err
    _assert_ok_with_returns(results, "gymnasium/seeds")
    by_attack = {run["attack"]: metrics for run, metrics in _runs(results)}
    assert set(by_attack) == {"none", "state_trigger"}
    assert {"attack/impact", "attack/asr"} <= set(by_attack["state_trigger"])
    assert "detect/td_residual/auroc" in by_attack["state_trigger"]


@pytest.mark.slow
def test_a_users_own_env_runs_through_gymnasium_seeds_in_spawned_workers(
        tmp_path: Path) -> None:
    """The env is registered by the user's module, which the driver and each spawn-started
    worker import through ``env_id = "module:EnvId"``; the module is on ``PYTHONPATH``."""
    (tmp_path / "user_envs.py").write_text(USER_ENV_MODULE)
    suite = _suite(tmp_path, family="gymnasium/seeds",
                   params='{ env_id = "user_envs:UserChain-v0", make_kwargs = { cells = 5 } }')
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), str(ROOT),
                                         env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    results = tmp_path / "results"
    # one worker with a time limit still runs in a spawn-started process
    done = subprocess.run([sys.executable, "-m", "harness", "run", str(suite), "--results",
                           str(results), "--executor", "process", "--workers", "1",
                           "--run-timeout-s", "300", "--quiet", "--no-leaderboard"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=400,
                          check=False)
    assert done.returncode == 0, done.stderr
    _assert_ok_with_returns(results, "gymnasium/seeds")
    [(run, _)] = _runs(results)
    assert '"env_id":"user_envs:UserChain-v0"' in run["spec_json"].replace(" ", "")
