"""Greedy (and uniform-random) evaluation on every level of a split, batched across episodes."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from harness.envs import Level

QFunction = Callable[[np.ndarray], np.ndarray]


@dataclass
class EvalResult:
    """Per-episode results, each [L, K] for L levels and K episodes per level."""

    returns: np.ndarray
    discounted: np.ndarray
    successes: np.ndarray
    q_start: np.ndarray
    steps: int


def evaluate_levels(make_env: Callable[[Level], gym.Env], levels: Sequence[Level], episodes: int,
                    seed: int, gamma: float, q_function: QFunction | None) -> EvalResult:
    """Run ``episodes`` episodes on each level, all envs stepped together.

    Args:
        make_env: the split's level constructor.
        levels: the levels to evaluate on.
        episodes: K, episodes per level; episode j of every level uses reset seed ``seed + j``
            so levels are compared on the same start states where the family allows it.
        seed: first reset seed (keep it disjoint from training seeds).
        gamma: discount for the Monte-Carlo return compared with Q(s₀, a₀).
        q_function: observations [B, *obs] → Q-values [B, A]; ``None`` acts uniformly at random
            (seeded by ``seed``), the J_rand policy of normalized scores.
    """
    shape = (len(levels), episodes)
    envs = [make_env(level) for level in levels for _ in range(episodes)]
    returns = np.zeros(len(envs))
    discounted = np.zeros(len(envs))
    successes = np.zeros(len(envs), dtype=bool)
    q_start = np.full(len(envs), np.nan)
    discount = np.ones(len(envs))
    obs = np.stack([env.reset(seed=seed + (i % episodes))[0] for i, env in enumerate(envs)])
    for i, env in enumerate(envs):
        env.action_space.seed(seed + i)
    active = np.arange(len(envs))
    steps = 0
    first = True
    while active.size:
        if q_function is None:
            actions = np.array([envs[i].action_space.sample() for i in active])
        else:
            q = q_function(obs[active])
            actions = q.argmax(axis=-1)
            if first:
                q_start[active] = q.max(axis=-1)
        first = False
        still = []
        for i, action in zip(active, actions):
            next_obs, reward, terminated, truncated, info = envs[i].step(int(action))
            returns[i] += reward
            discounted[i] += discount[i] * reward
            discount[i] *= gamma
            successes[i] |= bool(info.get("success", False))
            obs[i] = next_obs
            if not (terminated or truncated):
                still.append(i)
        steps += active.size
        active = np.array(still, dtype=int)
    for env in envs:
        env.close()
    return EvalResult(returns.reshape(shape), discounted.reshape(shape), successes.reshape(shape),
                      q_start.reshape(shape), steps)
