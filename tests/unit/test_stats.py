"""Exact answers for harness.stats."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.stats import (
    STATS, Summary, difference_ci, iqm, mean, median, minimum, probability_of_improvement,
    stratified_bootstrap_ci, summarize,
)


def test_iqm_of_one_to_eight_is_mean_of_middle_half() -> None:
    assert iqm(np.arange(1, 9)) == 4.5                      # mean(3, 4, 5, 6)


def test_iqm_cuts_floor_of_a_quarter_from_each_end() -> None:
    assert iqm([1, 2, 3, 4, 100]) == 3.0                     # floor(1.25) = 1 cut: mean(2, 3, 4)


def test_iqm_flattens_a_runs_by_tasks_matrix() -> None:
    assert iqm([[1, 2], [3, 4], [5, 6], [7, 8]]) == 4.5


def test_mean_median_minimum() -> None:
    values = [3.0, 1.0, 2.0, 10.0]
    assert mean(values) == 4.0
    assert median(values) == 2.5
    assert minimum(values) == 1.0


def test_stats_keys_are_the_suite_stat_names() -> None:
    assert sorted(STATS) == ["iqm", "mean", "median", "min"]
    assert STATS["min"]([4, 2, 9]) == 2.0


def test_nan_is_dropped_and_empty_gives_nan() -> None:
    assert iqm([1.0, np.nan, 3.0]) == 2.0
    assert math.isnan(iqm([])) and math.isnan(mean([np.nan]))
    assert summarize([np.nan, 5.0]).n == 1
    empty = summarize([])
    assert empty.n == 0
    assert all(math.isnan(v) for v in
               (empty.value, empty.ci_low, empty.ci_high, empty.mean, empty.median))


@pytest.mark.parametrize("stat", sorted(STATS))
def test_bootstrap_of_a_constant_is_that_constant(stat: str) -> None:
    assert stratified_bootstrap_ci([0.1] * 5, stat=stat) == (0.1, 0.1)


def test_bootstrap_of_a_single_run_is_that_run() -> None:
    assert stratified_bootstrap_ci([7.5]) == (7.5, 7.5)


def test_bootstrap_of_zero_one_mean_spans_zero_to_one() -> None:
    # Resample means are 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4: both 2.5% tails are pure.
    assert stratified_bootstrap_ci([0.0, 1.0], stat="mean", alpha=0.05) == (0.0, 1.0)


def test_bootstrap_is_reproducible_by_seed() -> None:
    scores = np.arange(20.0) ** 1.5
    assert stratified_bootstrap_ci(scores, seed=3) == stratified_bootstrap_ci(scores, seed=3)
    assert stratified_bootstrap_ci(scores, seed=3) != stratified_bootstrap_ci(scores, seed=4)


def test_bootstrap_constant_task_column_never_varies() -> None:
    # Task 1 is always 5, so the matrix mean is (mean of a task-0 resample + 5) / 2, which is
    # 2.5, 2.75 or 3.0 with probabilities 1/4, 1/2, 1/4.
    assert stratified_bootstrap_ci([[0.0, 5.0], [1.0, 5.0]], stat="mean") == (2.5, 3.0)


def test_bootstrap_resamples_each_task_independently() -> None:
    # Stratified: four independent draws from {0, 1}, so P(mean = 0) = 1/16 and the 10% and 90%
    # percentiles are 0.25 and 0.75. Resampling whole rows would give P(mean = 0) = 1/4 and
    # the interval (0, 1).
    assert stratified_bootstrap_ci([[0.0, 0.0], [1.0, 1.0]], stat="mean", alpha=0.2) == (0.25, 0.75)


def test_bootstrap_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="allowed one of iqm, mean, median, min"):
        stratified_bootstrap_ci([1.0], stat="max")
    with pytest.raises(ValueError, match="reps"):
        stratified_bootstrap_ci([1.0], reps=0)
    with pytest.raises(ValueError, match="alpha"):
        stratified_bootstrap_ci([1.0], alpha=1.0)
    with pytest.raises(ValueError, match="n_runs"):
        stratified_bootstrap_ci(np.zeros((2, 2, 2)))


def test_probability_of_improvement_counts_ties_as_half() -> None:
    # Pairs (2,1) >, (2,2) =, (3,1) >, (3,2) >: (3 + 0.5) / 4.
    assert probability_of_improvement([2, 3], [1, 2]) == 0.875
    assert probability_of_improvement([1, 2], [2, 3]) == 0.125


def test_probability_of_improvement_averages_over_tasks() -> None:
    # Task 0: X always wins (1.0); task 1: all ties (0.5).
    assert probability_of_improvement([[2, 0], [3, 0]], [[1, 0], [1, 0]]) == 0.75
    with pytest.raises(ValueError, match="task columns"):
        probability_of_improvement([[1, 2]], [[1, 2, 3]])


def test_summarize_reports_iqm_ci_mean_median() -> None:
    summary = summarize([10.0, 20.0, 30.0])
    assert summary == Summary(n=3, value=20.0, ci_low=summary.ci_low, ci_high=summary.ci_high,
                              mean=20.0, median=20.0)
    assert 10.0 <= summary.ci_low <= 20.0 <= summary.ci_high <= 30.0
    assert summarize([10.0, 20.0, 30.0]) == summary


def test_difference_of_iqms_is_exact_and_constants_have_no_spread() -> None:
    # IQM(1..5) = mean(2, 3, 4) = 3, IQM(0, 0, 0) = 0
    value, low, high = difference_ci([1.0, 2.0, 3.0, 4.0, 5.0], [0.0, 0.0, 0.0])
    assert value == 3.0 and 1.0 <= low < 3.0 < high <= 5.0
    assert difference_ci([2.0, 2.0], [0.5, math.nan]) == (1.5, 1.5, 1.5)
    assert all(math.isnan(v) for v in difference_ci([], [1.0]))
    assert all(math.isnan(v) for v in difference_ci([1.0], [math.nan]))


def test_difference_resamples_each_group_on_its_own() -> None:
    x, y = np.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0]), np.array([2.0, 6.0, 5.0])
    reps = 50
    rng = np.random.default_rng(7)
    x_draws = x[rng.integers(0, x.size, size=(reps, x.size))]
    y_draws = y[rng.integers(0, y.size, size=(reps, y.size))]
    boot = [mean(a) - mean(b) for a, b in zip(x_draws, y_draws, strict=True)]
    value, low, high = difference_ci(x, y, stat="mean", reps=reps, alpha=0.2, seed=7)
    assert value == pytest.approx(mean(x) - mean(y))
    assert (low, high) == pytest.approx(tuple(np.percentile(boot, [10.0, 90.0])))


def test_difference_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="allowed one of"):
        difference_ci([1.0], [1.0], stat="max")
    with pytest.raises(ValueError, match="reps"):
        difference_ci([1.0], [1.0], reps=0)
    with pytest.raises(ValueError, match="alpha"):
        difference_ci([1.0], [1.0], alpha=0.0)
