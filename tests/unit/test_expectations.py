"""``[[expect]]`` bounds: inclusive, and met when the statistic misses them by rounding only."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from harness.baseline import RunSet, check_expectation, within_bounds
from harness.suite import ExpectEntry, expand, load_suite

QUICKSTART = Path(__file__).resolve().parents[2] / "suites" / "quickstart.toml"


@pytest.mark.parametrize(("value", "low", "high", "inside"), [
    (0.8, 0.8, None, True),                   # bounds are inclusive
    (0.7999999999999999, 0.8, None, True),    # one rounding step below
    (0.79999, 0.8, None, False),
    (0.8000000000000002, None, 0.8, True),
    (0.80001, None, 0.8, False),
    (5.0, 1.0, 10.0, True),
    (-1e-13, 0.0, None, True),                # absolute slack at a bound of 0
    (-1e-6, 0.0, None, False),
    (math.nan, None, 1.0, False),
    (math.inf, 0.0, None, False),
])
def test_within_bounds(value: float, low: float | None, high: float | None,
                       inside: bool) -> None:
    assert within_bounds(value, low, high) is inside


def _runs(values: dict[int, float]) -> RunSet:
    """The quickstart's specs, with ``success/train`` of the dqn runs of the given seeds."""
    specs = tuple(expand(load_suite(QUICKSTART)))
    dqn = {s.seed: s.run_id for s in specs if s.agent.label == "dqn"}
    assert sorted(dqn) == sorted(values)
    return RunSet(specs=specs, status={dqn[seed]: "ok" for seed in values}, errors={},
                  metrics={dqn[seed]: {"success/train": v} for seed, v in values.items()})


@pytest.mark.parametrize(("bounds", "passed"), [
    ({"min": 0.8}, True), ({"min": 0.81}, False), ({"max": 0.8}, True), ({"max": 0.79}, False),
])
def test_an_iqm_equal_to_the_bound_up_to_rounding_meets_it(bounds: dict[str, float],
                                                           passed: bool) -> None:
    # three seeds' success rates 27/50, 46/50 and 47/50: IQM 120/150 = 0.8 exactly, which
    # floating point gives as 0.7999999999999999
    runs = _runs({0: 27 / 50, 1: 46 / 50, 2: 47 / 50})
    expect = ExpectEntry(metric="success/train", where={"agent": "dqn"}, **bounds)
    result = check_expectation(expect, runs)
    assert result.value < 0.8
    assert result.passed is passed
    assert ("ok" if passed else "FAILED") in result.describe().splitlines()[0]


def test_floats_are_the_values_numbers_in_the_same_order() -> None:
    runs = _runs({0: 0.5, 1: math.nan, 2: 0.25})
    values = runs.values("success/train", {"agent": "dqn"})
    assert [(v.seed, type(v).__name__) for v in values] == [(0, "RunValue"), (1, "RunValue"),
                                                            (2, "RunValue")]
    floats = runs.floats("success/train", {"agent": "dqn"})
    assert floats[0::2] == [0.5, 0.25] and math.isnan(floats[1])
    assert all(type(x) is float for x in floats)
    assert runs.floats("success/train", {"agent": "dqn"}, finite=True) == [0.5, 0.25]
    assert runs.floats("success/train") == floats          # every run: only dqn's are ok
    assert runs.floats("success/train", {"agent": "no-such-agent"}) == []
