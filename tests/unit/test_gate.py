"""Exact answers for harness.gate (the baseline regression gate)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.gate import (
    MONTE_CARLO_SPLITS, gate_cell, minimum_detectable_effect, minimum_pvalue,
    permutation_pvalue, pooled_sd,
)

Z95_PLUS_Z80 = 1.6448536269514722 + 0.8416212335729143   # z[0.95] + z[0.80]


def test_minimum_pvalue_is_one_over_the_number_of_splits() -> None:
    assert minimum_pvalue(1, 1) == 0.5
    assert minimum_pvalue(2, 2) == 1 / 6
    assert minimum_pvalue(3, 3) == 1 / 20
    assert minimum_pvalue(5, 5) == 1 / 252


def test_identical_constant_samples_give_p_one() -> None:
    assert permutation_pvalue([2.0] * 3, [2.0] * 3, stat="mean") == 1.0


def test_identical_samples_give_the_share_of_splits_not_better_than_even() -> None:
    # pool [1, 2, 3, 1, 2, 3]: effect <= 0 iff the new group sums to <= 6; 8 of the 20 splits
    # sum to exactly 6 (one 1, one 2, one 3) and the other 12 split evenly above and below.
    assert permutation_pvalue([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], stat="mean") == 14 / 20


def test_a_separated_worse_sample_gives_the_minimum_p() -> None:
    assert permutation_pvalue([0.0] * 3, [1.0] * 3, stat="mean") == 1 / 20
    assert permutation_pvalue([1.0, 2.0, 3.0], [4.0, 5.0, 6.0], stat="iqm") == 1 / 20


def test_p_value_counts_splits_at_most_as_extreme() -> None:
    # pool [1, 4, 2, 3], observed mean(1, 4) - mean(2, 3) = 0; the six splits give effects
    # 0, -2, -1, 1, 2, 0: four are <= 0.
    assert permutation_pvalue([1.0, 4.0], [2.0, 3.0], stat="mean") == 4 / 6


def test_the_margin_shifts_the_null() -> None:
    worse_by_one = ([0.0] * 3, [1.0] * 3)
    assert permutation_pvalue(*worse_by_one, stat="mean", margin=0.5) == 1 / 20
    # worse by exactly the margin: on the null's boundary, every split ties
    assert permutation_pvalue(*worse_by_one, stat="mean", margin=1.0) == 1.0
    assert permutation_pvalue(*worse_by_one, stat="mean", margin=2.0) == 1.0


def test_direction_lower_flips_what_worse_means() -> None:
    assert permutation_pvalue([1.0, 2.0, 3.0], [4.0, 5.0, 6.0], stat="mean",
                              direction="lower") == 1.0
    assert permutation_pvalue([4.0, 5.0, 6.0], [1.0, 2.0, 3.0], stat="mean",
                              direction="lower") == 1 / 20
    # lower is better: new values up to margin higher are tolerated
    assert permutation_pvalue([2.0] * 3, [1.0] * 3, stat="mean", margin=1.0,
                              direction="lower") == 1.0


def test_min_stat_only_looks_at_the_worst_run() -> None:
    p = permutation_pvalue([0.0, 5.0, 6.0], [1.0, 1.0, 1.0], stat="min")
    # the 10 of 20 splits with 0 in the new group have effect 0 - 1 = -1, as observed; the
    # others have min(new) >= 1 and min(base) = 0, effect >= 1
    assert p == 10 / 20


def test_large_samples_use_seeded_monte_carlo_splits() -> None:
    new, base = np.zeros(12), np.ones(12)
    p = permutation_pvalue(new, base, stat="mean")
    assert p == 1 / (MONTE_CARLO_SPLITS + 1)
    noisy = np.random.default_rng(1).normal(size=(2, 12))
    first = permutation_pvalue(noisy[0], noisy[1], stat="mean", seed=3)
    assert first == permutation_pvalue(noisy[0], noisy[1], stat="mean", seed=3)
    assert 0.0 < first <= 1.0


def test_non_finite_values_are_dropped() -> None:
    assert permutation_pvalue([0.0, np.nan, 0.0, 0.0], [1.0, 1.0, np.inf, 1.0],
                              stat="mean") == 1 / 20


def test_pooled_sd() -> None:
    assert pooled_sd([1.0, 3.0], [2.0, 4.0]) == math.sqrt(2.0)        # (2 + 2) / 2
    assert pooled_sd([5.0], [1.0, 3.0]) == math.sqrt(2.0)             # (0 + 2) / 1
    assert math.isnan(pooled_sd([1.0], [2.0]))


def test_minimum_detectable_effect_formula() -> None:
    # pooled sd 2 (sums of squares 8 + 8 over 4 dof), sqrt(1/3 + 1/3)
    expected = Z95_PLUS_Z80 * 2.0 * math.sqrt(2.0 / 3.0)
    assert minimum_detectable_effect([1.0, 3.0, 5.0], [2.0, 4.0, 6.0]) == pytest.approx(
        expected, rel=1e-12)
    assert minimum_detectable_effect([1.0] * 4, [1.0] * 4) == 0.0


def test_minimum_detectable_effect_is_infinite_when_no_split_can_be_significant() -> None:
    assert minimum_detectable_effect([1.0], [2.0]) == math.inf
    assert minimum_detectable_effect([1.0, 2.0], [2.0, 3.0], alpha=0.05) == math.inf  # 1/6
    assert math.isfinite(minimum_detectable_effect([1.0, 2.0], [2.0, 3.0], alpha=0.2))


def test_gate_flags_a_regression_beyond_the_margin() -> None:
    result = gate_cell([5.0] * 5, [10.0] * 5, stat="mean", margin=1.0, alpha=0.05)
    assert result.outcome == "regressed"
    assert result.p_value == 1 / 252
    assert (result.new_value, result.base_value, result.effect) == (5.0, 10.0, -5.0)
    assert result.mde == 0.0
    assert "regressed" in result.describe() and "margin 1" in result.describe()


def test_gate_passes_identical_runs() -> None:
    runs = [10.0, 10.5, 9.5, 10.0, 10.0]
    result = gate_cell(runs, runs, stat="iqm", margin=2.0)
    assert result.outcome == "ok"
    assert result.p_value == 1.0 and result.effect == 0.0
    assert result.mde < 2.0


def test_gate_says_underpowered_instead_of_passing() -> None:
    result = gate_cell([1.0, 20.0, 5.0], [3.0, 18.0, 9.0], stat="mean", margin=1.0)
    assert result.outcome == "underpowered"
    assert result.mde > 1.0
    assert "cannot detect" in result.describe()
    assert gate_cell([7.0], [7.0], margin=100.0).outcome == "underpowered"   # mde = inf


def test_a_significant_regression_is_reported_even_when_underpowered() -> None:
    result = gate_cell([0.0, 1.0, 2.0], [10.0, 11.0, 12.0], stat="mean", margin=1.0)
    assert result.mde > result.margin
    assert result.outcome == "regressed"


def test_lower_is_better_effect_sign() -> None:
    result = gate_cell([12.0] * 3, [10.0] * 3, stat="mean", margin=1.0, direction="lower")
    assert result.effect == -2.0
    assert result.outcome == "regressed"


@pytest.mark.parametrize("kwargs, match", [
    ({"direction": "up"}, "direction: given 'up'; allowed 'higher' or 'lower'"),
    ({"stat": "mode"}, "stat: given 'mode'"),
    ({"margin": -1.0}, "margin: given -1.0"),
    ({"alpha": 1.5}, "alpha: given 1.5"),
])
def test_bad_arguments_name_what_is_allowed(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match.replace("(", r"\(").replace(")", r"\)")):
        gate_cell([1.0, 2.0], [1.0, 2.0], **kwargs)


def test_empty_samples_are_refused() -> None:
    with pytest.raises(ValueError, match="new: given no finite values"):
        gate_cell([np.nan], [1.0])
