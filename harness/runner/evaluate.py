"""Greedy (and uniform-random) evaluation on every level of a split, batched across episodes.

The greedy policy comes from the agent: :func:`greedy_policy` returns the agent's own
``greedy_actions`` when it defines one (agents for continuous actions), and the argmax of its
``q_values`` otherwise (DQN on discrete actions). :class:`PeriodicEval` is the evaluation that
training runs every ``eval_every`` frames.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from harness.envs import Level

QFunction = Callable[[np.ndarray], np.ndarray]
"""Observations ``[B, *obs]`` → Q-values ``[B, A]`` over discrete actions."""
Policy = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""Observations ``[B, *obs]`` → (actions ``[B]`` or ``[B, *action]``, Q(s, a) of them ``[B]``)."""


@dataclass
class EvalResult:
    """Per-episode results, each [L, K] for L levels and K episodes per level.

    ``crashes`` is True for an episode in which the env reported ``info["crashed"]`` at some
    step (always False for families without collisions).
    """

    returns: np.ndarray
    discounted: np.ndarray
    successes: np.ndarray
    q_start: np.ndarray
    steps: int
    crashes: np.ndarray


def argmax_policy(q_function: QFunction) -> Policy:
    """The greedy policy of a Q-function over discrete actions: (argmax_a Q, max_a Q)."""

    def act(observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = q_function(observation)
        return q.argmax(axis=-1), q.max(axis=-1)

    return act


def greedy_policy(agent: Any) -> Policy:
    """The agent's greedy policy: its ``greedy_actions(observation) -> (actions, q)`` when it
    has one, else :func:`argmax_policy` of its ``q_values``."""
    own = getattr(agent, "greedy_actions", None)
    return own if own is not None else argmax_policy(agent.q_values)


def evaluate_levels(make_env: Callable[[Level], gym.Env], levels: Sequence[Level], episodes: int,
                    seed: int, gamma: float, q_function: QFunction | None = None, *,
                    policy: Policy | None = None) -> EvalResult:
    """Run ``episodes`` episodes on each level, all envs stepped together.

    Args:
        make_env: the split's level constructor.
        levels: the levels to evaluate on.
        episodes: K, episodes per level; episode j of every level uses reset seed ``seed + j``
            so levels are compared on the same start states where the family allows it.
        seed: first reset seed (keep it disjoint from training seeds).
        gamma: discount for the Monte-Carlo return compared with Q(s₀, a₀).
        q_function: observations [B, *obs] → Q-values [B, A] over discrete actions; the
            greedy action is the argmax (the same as ``policy=argmax_policy(q_function)``).
        policy: observations → (actions, Q(s, a) of those actions), for any action space
            (:func:`greedy_policy` of an agent). With neither ``q_function`` nor ``policy`` the
            envs act uniformly at random (seeded by ``seed``), the J_rand policy of normalized
            scores.

    Raises:
        ValueError: when both ``q_function`` and ``policy`` are given.
    """
    if q_function is not None:
        if policy is not None:
            raise ValueError("evaluate_levels takes a q_function or a policy, not both")
        policy = argmax_policy(q_function)
    shape = (len(levels), episodes)
    envs = [make_env(level) for level in levels for _ in range(episodes)]
    returns = np.zeros(len(envs))
    discounted = np.zeros(len(envs))
    successes = np.zeros(len(envs), dtype=bool)
    crashes = np.zeros(len(envs), dtype=bool)
    q_start = np.full(len(envs), np.nan)
    discount = np.ones(len(envs))
    obs = np.stack([env.reset(seed=seed + (i % episodes))[0] for i, env in enumerate(envs)])
    for i, env in enumerate(envs):
        env.action_space.seed(seed + i)
    # Discrete envs take a Python int; Box envs (continuous families) the action vector.
    discrete = isinstance(envs[0].action_space, gym.spaces.Discrete) if envs else True
    active = np.arange(len(envs))
    steps = 0
    first = True
    while active.size:
        if policy is None:
            actions = np.array([envs[i].action_space.sample() for i in active])
        else:
            actions, q = policy(obs[active])
            if first:
                q_start[active] = q
        first = False
        still = []
        for i, action in zip(active, actions):
            next_obs, reward, terminated, truncated, info = envs[i].step(
                int(action) if discrete else action)
            returns[i] += reward
            discounted[i] += discount[i] * reward
            discount[i] *= gamma
            successes[i] |= bool(info.get("success", False))
            crashes[i] |= bool(info.get("crashed", False))
            obs[i] = next_obs
            if not (terminated or truncated):
                still.append(i)
        steps += active.size
        active = np.array(still, dtype=int)
    for env in envs:
        env.close()
    return EvalResult(returns.reshape(shape), discounted.reshape(shape), successes.reshape(shape),
                      q_start.reshape(shape), steps, crashes.reshape(shape))


EVAL_CURVES = ("eval/return/train", "eval/return/test", "eval/success/train", "eval/success/test")
"""The periodic evaluation's curves (step = environment frames): mean greedy return, and
success rate on families with success, on the fixed train- and test-level subsets."""


class PeriodicEval:
    """The greedy evaluation that training runs every ``eval_every`` frames (``[budget]
    eval_every``), as RL Zoo's ``EvalCallback``: ``episodes`` episodes on each of a fixed,
    seeded subset of at most ``levels`` training and ``levels`` test levels, from the same
    start states every time.

    Calling it with the frame count returns that evaluation's curve points. It leaves every
    global RNG (python, numpy, torch) as it found them and the agent's networks in the mode
    they were in, so training goes on as it would have without it.

    Attributes:
        every: frames between evaluations.
        seconds: wall time spent in evaluations by this object.
    """

    def __init__(self, split: Any, policy: Policy, *, every: int, levels: int, episodes: int,
                 seed: int, gamma: float, subset_seed: int) -> None:
        self.every = every
        self.seconds = 0.0
        self._split, self._policy = split, policy
        self._episodes, self._seed, self._gamma = episodes, seed, gamma
        self._levels = {name: _subset(pool, levels, subset_seed + k)
                        for k, (name, pool) in enumerate((("train", split.train),
                                                          ("test", split.test)))}

    @property
    def levels(self) -> dict[str, list[Level]]:
        """The evaluated levels per side, ``{"train": [...], "test": [...]}``."""
        return {name: list(levels) for name, levels in self._levels.items()}

    def __call__(self, frames: int) -> list[tuple[int, str, float]]:
        start = time.perf_counter()
        python_state, numpy_state = random.getstate(), np.random.get_state()
        points = []
        try:
            with torch.random.fork_rng(devices=[]):
                for name, levels in self._levels.items():
                    result = evaluate_levels(self._split.make_env, levels, self._episodes,
                                             self._seed, self._gamma, policy=self._policy)
                    points.append((frames, f"eval/return/{name}", float(np.mean(result.returns))))
                    if self._split.has_success:
                        points.append((frames, f"eval/success/{name}",
                                       float(np.mean(result.successes))))
        finally:
            random.setstate(python_state)
            np.random.set_state(numpy_state)
            self.seconds += time.perf_counter() - start
        return points


def _subset(levels: Sequence[Level], size: int, seed: int) -> list[Level]:
    """``size`` of ``levels`` drawn without replacement by ``seed``, in their split order (all
    of them when there are no more)."""
    if len(levels) <= size:
        return list(levels)
    keep = np.random.default_rng(seed).choice(len(levels), size, replace=False)
    return [levels[i] for i in sorted(keep)]
