"""Generalization metrics (pure functions over [L, K] returns) and metric names: exact answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.metrics import KNOWN_METRICS, is_known_metric
from harness.metrics.generalization import (
    cvar,
    generalization_metrics,
    normalized_score,
    overestimation,
    split_return,
)


def test_split_return_is_the_mean_of_per_level_means() -> None:
    returns = np.array([[1.0, 3.0],      # level mean 2
                        [10.0, 20.0],    # level mean 15
                        [0.0, 0.0]])     # level mean 0
    assert split_return(returns) == pytest.approx(17.0 / 3.0)


def test_split_return_weights_levels_equally_not_episodes() -> None:
    # With equal K per level, the mean of level means equals the flat mean ...
    returns = np.array([[0.0, 4.0, 8.0], [1.0, 1.0, 1.0]])
    assert split_return(returns) == pytest.approx(returns.mean()) == pytest.approx(2.5)
    # ... and a single level is just its mean; a single episode per level the mean over levels.
    assert split_return(np.array([[2.0, 4.0, 9.0]])) == pytest.approx(5.0)
    assert split_return(np.array([[2.0], [4.0], [9.0]])) == pytest.approx(5.0)


def test_split_return_returns_a_python_float() -> None:
    assert type(split_return(np.ones((2, 2), dtype=np.float32))) is float


def test_normalized_score_maps_random_to_zero_and_reference_to_one() -> None:
    assert normalized_score(10.0, 10.0, 110.0) == 0.0
    assert normalized_score(110.0, 10.0, 110.0) == 1.0
    assert normalized_score(60.0, 10.0, 110.0) == pytest.approx(0.5)
    # worse than random is negative, better than the reference above one
    assert normalized_score(0.0, 10.0, 110.0) == pytest.approx(-0.1)
    assert normalized_score(130.0, 10.0, 110.0) == pytest.approx(1.2)


@pytest.mark.parametrize("random_value, reference", [(1.0, 1.0), (2.0, 1.0)])
def test_normalized_score_is_nan_when_the_reference_does_not_beat_random(
        random_value: float, reference: float) -> None:
    assert math.isnan(normalized_score(0.5, random_value, reference))


def test_cvar_of_ten_levels_is_the_single_worst_level() -> None:
    # ⌈0.1 · 10⌉ = 1 worst level; per-level means are 0..9 (shuffled rows)
    per_level = np.array([5.0, 3.0, 9.0, 0.0, 7.0, 1.0, 8.0, 2.0, 6.0, 4.0])
    returns = np.stack([per_level - 1.0, per_level + 1.0], axis=1)
    assert cvar(returns, 0.1) == pytest.approx(0.0)


def test_cvar_of_eleven_levels_averages_the_two_worst_levels() -> None:
    # ⌈0.1 · 11⌉ = 2 worst levels: means 0 and 1 → 0.5
    per_level = np.array([10.0, 3.0, 9.0, 0.0, 7.0, 1.0, 8.0, 2.0, 6.0, 4.0, 5.0])
    returns = np.stack([per_level, per_level], axis=1)
    assert cvar(returns, 0.1) == pytest.approx(0.5)


def test_cvar_ranks_levels_by_their_mean_not_single_episodes() -> None:
    # level 0 has the single worst episode (-10) but the best mean (10)
    returns = np.array([[-10.0, 30.0], [1.0, 1.0], [2.0, 2.0]])
    assert cvar(returns, 0.1) == pytest.approx(1.0)


def test_cvar_uses_at_least_one_level_and_alpha_one_is_the_mean() -> None:
    returns = np.array([[3.0], [1.0], [2.0]])
    assert cvar(returns, 0.01) == pytest.approx(1.0)
    assert cvar(returns, 1.0) == pytest.approx(2.0)
    assert cvar(returns, 0.5) == pytest.approx(1.5)  # ⌈1.5⌉ = 2 worst


@pytest.mark.parametrize("levels, worst", [(20, 2), (30, 3), (70, 7)])
def test_cvar_count_is_exact_when_alpha_times_levels_is_an_integer(levels: int, worst: int) -> None:
    # ⌈0.1 · L⌉ = L / 10 exactly for these L: a floating-point product just above the integer
    # must not round up to one level more.
    per_level = np.arange(levels, dtype=float)
    returns = np.stack([per_level, per_level], axis=1)
    assert cvar(returns, 0.1) == pytest.approx(np.mean(np.arange(worst)))


def test_overestimation_is_the_mean_of_q_minus_the_discounted_return() -> None:
    q = np.array([[1.0, 2.0], [3.0, 4.0]])
    g = np.array([[0.5, 2.5], [3.0, 2.0]])
    assert overestimation(q, g) == pytest.approx((0.5 - 0.5 + 0.0 + 2.0) / 4)
    assert overestimation([1.0], [3.0]) == pytest.approx(-2.0)


def test_generalization_metrics_keys_and_values() -> None:
    train = np.array([[10.0, 20.0], [30.0, 40.0]])        # J_train = 25
    test = np.array([[5.0, 5.0], [15.0, 15.0], [0.0, 2.0]])  # J_test = 7
    random_train = np.array([[4.0, 6.0], [5.0, 5.0]])     # 5
    random_test = np.array([[0.0, 2.0], [1.0, 1.0], [1.0, 1.0]])  # 1
    metrics = generalization_metrics(train, test, random_train, random_test, 45.0)
    assert set(metrics) == {"return/train", "return/test", "gap", "gap/normalized",
                            "return/test/cvar10", "return/random/train", "return/random/test"}
    assert metrics["return/train"] == pytest.approx(25.0)
    assert metrics["return/test"] == pytest.approx(7.0)
    assert metrics["gap"] == pytest.approx(18.0)
    # (25 - 5) / (45 - 5) - (7 - 1) / (45 - 1)
    assert metrics["gap/normalized"] == pytest.approx(0.5 - 6.0 / 44.0)
    assert metrics["return/test/cvar10"] == pytest.approx(1.0)  # ⌈0.3⌉ = 1 worst: level mean 1
    assert metrics["return/random/train"] == pytest.approx(5.0)
    assert metrics["return/random/test"] == pytest.approx(1.0)
    assert all(type(v) is float for v in metrics.values())
    assert all(is_known_metric(name) for name in metrics)


def test_generalization_metrics_gap_normalized_is_nan_when_random_reaches_the_reference() -> None:
    ones = np.ones((2, 1))
    metrics = generalization_metrics(ones, 0.5 * ones, ones, ones, 1.0)
    assert metrics["gap"] == pytest.approx(0.5)
    assert math.isnan(metrics["gap/normalized"])


@pytest.mark.parametrize("name", [
    "return/train", "return/test", "gap", "gap/normalized", "return/test/cvar10",
    "success/train", "success/test", "attack/impact", "attack/brr", "attack/asr",
    "attack/asr_corrected", "attack/budget_written", "attack/budget_consumed", "defense/cpr",
    "defense/recovery", "q/overestimation", "td/clean", "cost/wall_s", "cost/frames_per_s",
    "detect/td_residual/auroc", "detect/td_residual/auprc", "detect/td_residual/tpr@1%fpr",
    "detect/my-detector[k=3]/pcr",
])
def test_design_metric_names_are_known(name: str) -> None:
    assert is_known_metric(name)


@pytest.mark.parametrize("name", [
    "", "return", "return/tset", "Return/train", "return/train ", "detect/td_residual",
    "detect//auroc", "detect/a/b/auroc", "detect/td_residual/roc", "detect/td_residual/auroc/x",
    "xdetect/td_residual/auroc",
])
def test_other_names_are_unknown(name: str) -> None:
    assert not is_known_metric(name)


def test_known_metrics_have_no_duplicates() -> None:
    assert len(set(KNOWN_METRICS)) == len(KNOWN_METRICS)
