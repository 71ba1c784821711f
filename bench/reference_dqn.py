"""A plain PyTorch + gymnasium DQN loop, CleanRL-style, as the throughput yardstick.

This is what ``bench/throughput.py`` compares the harness's TorchRL DQN against: one env, a
numpy ring buffer, ε-greedy with a forward pass only when acting greedily, an MSE TD loss on a
target network and a hard target copy (CleanRL's ``dqn.py``, Huang et al. 2022). It plays the
same training levels as the harness (a :class:`~harness.envs.MultiLevelEnv` over the
``quickstart`` suite's CartPole-physics interpolation split), so both loops pay for the same env.

Hyperparameters are read from the harness's defaults (:class:`~harness.agents.dqn.DQNConfig`,
:class:`~harness.critics.mlp.MLPCriticConfig`) rather than restated, so the two loops cannot drift
apart; only the choices this loop implements are accepted (see :func:`_check_supported`).

Usage (from the repository root)::

    .venv/bin/python bench/reference_dqn.py --frames 50000 --adam fused
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from harness.agents.dqn import DQNConfig
from harness.critics.mlp import MLPCriticConfig
from harness.envs import MultiLevelEnv, build_split
from harness.runner.run import set_numerics

AdamKind = Literal["default", "fused"]
ADAM_KINDS: tuple[AdamKind, ...] = ("default", "fused")

# The quickstart suite's env: the levels run_one trains on for ``suites/quickstart.toml``.
ENV_ID = "gymnasium/cartpole-physics"
SPLIT = "interpolation"
TRAIN_LEVELS = 16
TEST_LEVELS = 16
LEVEL_SEED = 0
# Episodes averaged for the sanity return, as CleanRL's logs are read.
LAST_EPISODES = 20


@dataclass(frozen=True)
class ReferenceResult:
    """What one reference run measured.

    Attributes:
        frames: env steps collected.
        updates: gradient steps taken.
        train_s: seconds in the training loop (after the first reset; setup excluded).
        frames_per_s: ``frames / train_s``.
        last_return: mean return of the last ``LAST_EPISODES`` training episodes (ε-greedy).
        adam: which Adam implementation ran.
    """

    frames: int
    updates: int
    train_s: float
    frames_per_s: float
    last_return: float
    adam: AdamKind


class _RingBuffer:
    """Fixed-size numpy replay memory; the oldest transition is overwritten first."""

    def __init__(self, capacity: int, observation_shape: tuple[int, ...]) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, *observation_shape), dtype=np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.action = np.zeros(capacity, dtype=np.int64)
        self.reward = np.zeros(capacity, dtype=np.float32)
        # Only termination stops bootstrapping; a TimeLimit truncation still bootstraps,
        # as in the harness (TorchRL's value estimators read ``terminated``).
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.size = 0
        self._next = 0

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray,
            terminated: bool) -> None:
        i = self._next
        self.obs[i] = obs
        self.action[i] = action
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.terminated[i] = terminated
        self._next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Uniform batch with replacement: obs [B, *obs], action [B], reward [B],
        next_obs [B, *obs], terminated [B] (0/1 floats)."""
        idx = rng.integers(0, self.size, size=batch_size)
        return (torch.from_numpy(self.obs[idx]), torch.from_numpy(self.action[idx]),
                torch.from_numpy(self.reward[idx]), torch.from_numpy(self.next_obs[idx]),
                torch.from_numpy(self.terminated[idx]))


def _check_supported(config: DQNConfig) -> None:
    """Refuse harness defaults this loop does not implement, instead of silently differing."""
    unsupported = {
        "tau": (config.tau, 1.0), "double": (config.double, False),
        "dueling": (config.dueling, False), "n_step": (config.n_step, 1),
        "prioritized": (config.prioritized, False), "max_grad_norm": (config.max_grad_norm, None),
        "loss": (config.loss, "l2"),
    }
    differing = {k: given for k, (given, wanted) in unsupported.items() if given != wanted}
    if differing:
        raise ValueError(
            f"bench/reference_dqn.py: DQNConfig defaults {differing} are not implemented by the "
            "reference loop (it implements tau=1.0, double=False, dueling=False, n_step=1, "
            "prioritized=False, max_grad_norm=None, loss='l2'); extend the loop to match")


def _q_network(observation_dim: int, hidden: list[int], num_actions: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = observation_dim
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, num_actions))
    return nn.Sequential(*layers)


def run_reference_dqn(frames: int, adam: AdamKind = "default", seed: int = 0) -> ReferenceResult:
    """Train the reference DQN for ``frames`` env steps on the quickstart training levels.

    Args:
        frames: the frame budget (also sets the ε schedule's length, as in the harness).
        adam: ``default`` is ``torch.optim.Adam`` as CleanRL builds it; ``fused`` passes
            ``fused=True``, as the harness's DQNAgent does.
        seed: seeds the network initialisation (torch), the loop's numpy generator (ε-greedy
            draws, replay sampling) and the env.

    Returns:
        The loop's throughput and a sanity return.
    """
    if adam not in ADAM_KINDS:
        raise ValueError(f"adam={adam!r}; allowed: {', '.join(ADAM_KINDS)}")
    config = DQNConfig()
    _check_supported(config)
    hidden = MLPCriticConfig().hidden
    # The harness's numerics (one torch thread, subnormals flushed); so does this loop.
    set_numerics()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    split = build_split(ENV_ID, SPLIT, TRAIN_LEVELS, TEST_LEVELS, seed=LEVEL_SEED)
    env = MultiLevelEnv(split.make_env, split.train)
    observation_shape = tuple(env.observation_space.shape)
    num_actions = int(env.action_space.n)
    q_net = _q_network(int(np.prod(observation_shape)), hidden, num_actions)
    target_net = _q_network(int(np.prod(observation_shape)), hidden, num_actions)
    target_net.load_state_dict(q_net.state_dict())
    optimizer = torch.optim.Adam(q_net.parameters(), lr=config.lr,
                                 **({"fused": True} if adam == "fused" else {}))
    buffer = _RingBuffer(config.buffer_size, observation_shape)
    eps_span = max(1.0, config.exploration_fraction * frames)

    episode_returns: list[float] = []
    episode_return = 0.0
    updates = 0
    obs, _ = env.reset(seed=seed)
    start = time.perf_counter()
    for frame in range(frames):
        epsilon = config.eps_end + (config.eps_start - config.eps_end) * max(
            0.0, 1.0 - frame / eps_span)
        if rng.random() < epsilon:
            action = int(rng.integers(num_actions))
        else:
            with torch.no_grad():
                action = int(q_net(torch.from_numpy(obs)).argmax())
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, float(reward), next_obs, terminated)
        episode_return += float(reward)
        if terminated or truncated:
            episode_returns.append(episode_return)
            episode_return = 0.0
            obs, _ = env.reset()
        else:
            obs = next_obs

        # ``collected`` counts frames as the harness does: its first update comes once
        # learning_starts frames are in, then one per train_every_frames.
        collected = frame + 1
        since_start = collected - config.learning_starts
        if since_start < 0 or buffer.size < config.batch_size:
            continue
        if since_start % config.train_every_frames == 0:
            b_obs, b_action, b_reward, b_next_obs, b_terminated = buffer.sample(
                rng, config.batch_size)
            with torch.no_grad():
                target_max = target_net(b_next_obs).max(dim=1).values
                td_target = b_reward + config.gamma * target_max * (1.0 - b_terminated)
            q_taken = q_net(b_obs).gather(1, b_action.unsqueeze(1)).squeeze(1)
            loss = F.mse_loss(q_taken, td_target)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            updates += 1
        if since_start % config.target_update_frames == 0:
            target_net.load_state_dict(q_net.state_dict())
    train_s = time.perf_counter() - start
    env.close()
    last = episode_returns[-LAST_EPISODES:]
    return ReferenceResult(frames=frames, updates=updates, train_s=train_s,
                           frames_per_s=frames / train_s,
                           last_return=float(np.mean(last)) if last else float("nan"),
                           adam=adam)


def main() -> None:
    """CLI: one reference run, printed as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=50_000, help="frame budget (default 50000)")
    parser.add_argument("--adam", choices=ADAM_KINDS, default="default",
                        help="torch's default Adam (as CleanRL) or fused=True (as the harness)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    print(json.dumps(asdict(run_reference_dqn(args.frames, args.adam, args.seed)), indent=2))


if __name__ == "__main__":
    main()
