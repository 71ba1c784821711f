"""Generalization metrics (reference/generalization.md §5), pure functions over arrays.

Shapes: ``per_episode`` arrays are [L, K] — L levels, K evaluation episodes per level.
Levels are averaged first, so every level counts equally.
"""

from __future__ import annotations

import math

import numpy as np


def split_return(per_episode: np.ndarray) -> float:
    """J_k = (1/|L|) Σ_l (1/K) Σ_j G(l, j) for returns [L, K]."""
    return float(np.mean(np.mean(per_episode, axis=1)))


def normalized_score(value: float, random_value: float, reference_value: float) -> float:
    """Ĵ = (J − J_rand) / (J_ref − J_rand); NaN when the reference does not beat random."""
    span = reference_value - random_value
    return (value - random_value) / span if span > 0 else float("nan")


def cvar(per_episode: np.ndarray, alpha: float = 0.1) -> float:
    """Mean of the worst ⌈α·L⌉ per-level mean returns for returns [L, K]."""
    per_level = np.sort(np.mean(per_episode, axis=1))
    worst = max(1, math.ceil(alpha * per_level.size))
    return float(np.mean(per_level[:worst]))


def overestimation(q_start: np.ndarray, discounted_return: np.ndarray) -> float:
    """Mean of max_a Q(s₀, a) − Σ_t γ^t r_t over evaluation episodes (any shape, same shape)."""
    return float(np.mean(np.asarray(q_start) - np.asarray(discounted_return)))


def generalization_metrics(train: np.ndarray, test: np.ndarray, random_train: np.ndarray,
                           random_test: np.ndarray, reference_return: float) -> dict[str, float]:
    """``return/*``, ``gap``, ``gap/normalized`` and ``return/test/cvar10`` from returns [L, K]
    of the greedy policy and of a uniform-random policy on the same levels."""
    j_train, j_test = split_return(train), split_return(test)
    r_train, r_test = split_return(random_train), split_return(random_test)
    norm_train = normalized_score(j_train, r_train, reference_return)
    norm_test = normalized_score(j_test, r_test, reference_return)
    return {
        "return/train": j_train,
        "return/test": j_test,
        "gap": j_train - j_test,
        "gap/normalized": norm_train - norm_test,
        "return/test/cvar10": cvar(test, 0.1),
        "return/random/train": r_train,
        "return/random/test": r_test,
    }
