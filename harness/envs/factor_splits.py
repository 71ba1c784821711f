"""Splits over independent level factors, shared by the families whose level is a vector of
values (``gymnasium/cartpole-physics``, ``gymnasium/params``).

A :class:`Factor` is one level parameter with a domain: a range (:class:`RangeFactor`,
:class:`OuterRangeFactor`) or an ordered list of values (:class:`ChoiceFactor`). Every factor
of a level is drawn independently, with the split deciding which part of each domain a train or
a test value comes from:

- ``iid``: the whole domain for both.
- ``interpolation``: train and test parts interleave, so every test value lies between values
  that training uses.
- ``extrapolation``: test values lie beyond the training part.
- ``combinatorial``: each domain has a low and a high half; training levels have at most one
  factor in its high half (every such pattern appears), test levels at least two.

:func:`draw_distinct_levels` keeps the levels of a side distinct and off the other side, which
discrete domains need (a continuous draw never repeats).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Any

import numpy as np

from harness.envs.base import Level
from harness.errors import ConfigError

FACTOR_SPLITS: tuple[str, ...] = ("iid", "interpolation", "extrapolation", "combinatorial")
# Interpolation cuts a range into this many equal stripes; even stripes train, odd stripes
# test, so every test value lies strictly between values that training uses.
STRIPES = 5
_TRAIN_STRIPES = (0, 2, 4)
_TEST_STRIPES = (1, 3)
# Draw budget per requested level: generous for any count a discrete domain can hold (a
# coupon collector over n values needs about n·ln n draws), yet bounded so that an impossible
# request fails fast instead of looping.
_DRAWS_PER_LEVEL = 20
_EXTRA_DRAWS = 200


class Factor(ABC):
    """One level parameter: where its train and test values come from under each split.

    ``held_out`` selects the test part of the split's domain, otherwise the train part.
    """

    name: str

    @abstractmethod
    def uniform(self, rng: np.random.Generator) -> Any:
        """A value from the whole domain (``iid``)."""

    @abstractmethod
    def interpolated(self, rng: np.random.Generator, held_out: bool) -> Any:
        """A value of the ``interpolation`` split's train or test part."""

    @abstractmethod
    def extrapolated(self, rng: np.random.Generator, held_out: bool) -> Any:
        """A value of the ``extrapolation`` split's train or test part."""

    @abstractmethod
    def in_half(self, rng: np.random.Generator, high: bool) -> Any:
        """A value of the low or the high half of the domain (``combinatorial``)."""

    def check(self, split: str) -> str | None:
        """Why ``split`` cannot hold out values of this factor (None when it can)."""
        return None


@dataclass(frozen=True)
class RangeFactor(Factor):
    """A value in ``[low, high]``; ``extrapolation`` trains on the lower four fifths and holds
    out the top fifth ``(low + 4/5·(high − low), high]``."""

    name: str
    low: float
    high: float

    def uniform(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))

    def interpolated(self, rng: np.random.Generator, held_out: bool) -> float:
        stripes = _TEST_STRIPES if held_out else _TRAIN_STRIPES
        width = (self.high - self.low) / STRIPES
        stripe = stripes[int(rng.integers(len(stripes)))]
        return float(rng.uniform(self.low + stripe * width, self.low + (stripe + 1) * width))

    def extrapolated(self, rng: np.random.Generator, held_out: bool) -> float:
        cut = self.low + (STRIPES - 1) * (self.high - self.low) / STRIPES
        if not held_out:
            return float(rng.uniform(self.low, cut))                  # [low, cut)
        # Mirrored draw so that the value lies in (cut, high], never on ``cut``.
        return float(self.high - rng.uniform(0.0, self.high - cut))

    def in_half(self, rng: np.random.Generator, high: bool) -> float:
        mid = 0.5 * (self.low + self.high)
        return float(rng.uniform(mid, self.high) if high else rng.uniform(self.low, mid))


@dataclass(frozen=True)
class OuterRangeFactor(RangeFactor):
    """A training range ``[low, high]`` inside outer bounds; ``extrapolation`` trains on the
    whole training range and tests outside it, below or above with equal chance, in
    ``[outer_low, low) ∪ (high, outer_high]``."""

    outer_low: float = -math.inf
    outer_high: float = math.inf

    def extrapolated(self, rng: np.random.Generator, held_out: bool) -> float:
        if not held_out:
            return self.uniform(rng)
        if rng.random() < 0.5:
            return float(rng.uniform(self.outer_low, self.low))      # [outer_low, low)
        # Mirrored draw so that the value lies in (high, outer_high], never on ``high``.
        return float(self.outer_high - rng.uniform(0.0, self.outer_high - self.high))


@dataclass(frozen=True)
class ChoiceFactor(Factor):
    """One of ``values``, in their list order.

    ``interpolation`` holds out the values at odd positions that are not the last one (each lies
    between two training values); ``extrapolation`` holds out the top ⌈n/5⌉ values (at least
    one); the low half of ``combinatorial`` is the first ⌈n/2⌉ values.
    """

    name: str
    values: tuple[Any, ...]

    def uniform(self, rng: np.random.Generator) -> Any:
        return self._pick(rng, range(len(self.values)))

    def interpolated(self, rng: np.random.Generator, held_out: bool) -> Any:
        held = {i for i in range(1, len(self.values) - 1, 2)}
        return self._pick(rng, [i for i in range(len(self.values)) if (i in held) == held_out])

    def extrapolated(self, rng: np.random.Generator, held_out: bool) -> Any:
        cut = len(self.values) - math.ceil(len(self.values) / STRIPES)
        return self._pick(rng, range(cut, len(self.values)) if held_out else range(cut))

    def in_half(self, rng: np.random.Generator, high: bool) -> Any:
        mid = math.ceil(len(self.values) / 2)
        return self._pick(rng, range(mid, len(self.values)) if high else range(mid))

    def check(self, split: str) -> str | None:
        needed = {"interpolation": 3, "extrapolation": 2, "combinatorial": 2}.get(split, 1)
        if len(self.values) < needed:
            return f"a list of at least {needed} values for the {split} split"
        return None

    def _pick(self, rng: np.random.Generator, indices: Sequence[int]) -> Any:
        indices = list(indices)
        return self.values[indices[int(rng.integers(len(indices)))]]


def combinatorial_patterns(count: int) -> tuple[tuple[frozenset[int], ...],
                                                tuple[frozenset[int], ...]]:
    """Train and test patterns of ``count`` factors: the factors in their high half.

    Train: none, then each single factor; test: every set of two or more, in
    ``itertools.combinations`` order.
    """
    train = (frozenset(), *(frozenset({i}) for i in range(count)))
    test = tuple(frozenset(c) for k in range(2, count + 1) for c in combinations(range(count), k))
    return train, test


def draw_factor_levels(
    factors: Sequence[Factor],
    split: str,
    train_levels: int,
    test_levels: int,
    train_rng: np.random.Generator,
    test_rng: np.random.Generator,
    make: Callable[[dict[str, Any]], Level],
    factor_path: str = "params",
) -> tuple[list[Level], list[Level]]:
    """Draw distinct train and test levels of ``split`` (see the module docstring).

    Args:
        factors: the level parameters, drawn in this order for every level.
        split: one of :data:`FACTOR_SPLITS`.
        train_levels: number of training levels.
        test_levels: number of held-out levels.
        train_rng: generator of the training levels.
        test_rng: generator of the held-out levels.
        make: builds a level from ``{factor name: value}``.
        factor_path: where the factors are configured, for errors about one of them.

    Raises:
        ConfigError: at ``split`` when it needs more factors, at ``<factor_path>.<name>`` when a
            factor's domain cannot be split that way, at ``train_levels`` for a combinatorial
            split with fewer levels than training patterns, and at ``train_levels`` /
            ``test_levels`` when the domain holds fewer distinct levels than requested.
    """
    for factor in factors:
        reason = factor.check(split)
        if reason is not None:
            raise ConfigError(f"{factor_path}.{factor.name}", None, reason,
                              given_repr=f"a domain that {split} cannot split")
    if split == "combinatorial":
        train_patterns, test_patterns = combinatorial_patterns(len(factors))
        if not test_patterns:
            raise ConfigError("split", split, "a split that needs one factor (iid, "
                              "interpolation, extrapolation); combinatorial needs at least 2")
        if train_levels < len(train_patterns):
            raise ConfigError(
                "train_levels", train_levels,
                f"an integer >= {len(train_patterns)} for the combinatorial split",
                hint="one level per single-factor-high pattern plus the all-low one, so every "
                     "half-range is seen in training",
            )

    def draws(rng: np.random.Generator, held_out: bool) -> Iterator[Level]:
        while True:
            if split == "combinatorial" and held_out:
                pattern = test_patterns[int(rng.integers(len(test_patterns)))]
                yield make({f.name: f.in_half(rng, i in pattern) for i, f in enumerate(factors)})
            elif split == "combinatorial":
                # Shuffled blocks of all training patterns, so that every factor's high half
                # (and low half) appears in training.
                for index in rng.permutation(len(train_patterns)):
                    pattern = train_patterns[int(index)]
                    yield make({f.name: f.in_half(rng, i in pattern)
                                for i, f in enumerate(factors)})
            elif split == "iid":
                yield make({f.name: f.uniform(rng) for f in factors})
            elif split == "interpolation":
                yield make({f.name: f.interpolated(rng, held_out) for f in factors})
            else:
                yield make({f.name: f.extrapolated(rng, held_out) for f in factors})

    # Held-out levels first, so that training levels skip every one of them.
    test = draw_distinct_levels(draws(test_rng, True), test_levels, "test_levels")
    train = draw_distinct_levels(draws(train_rng, False), train_levels, "train_levels",
                                 exclude={level.fingerprint for level in test})
    return train, test


def draw_distinct_levels(draws: Iterator[Level], count: int, path: str,
                         exclude: Collection[str] = ()) -> list[Level]:
    """The first ``count`` levels of ``draws`` with distinct fingerprints not in ``exclude``.

    Raises:
        ConfigError: at ``path`` when ``20·count + 200`` draws do not find that many.
    """
    seen = set(exclude)
    found: list[Level] = []
    budget = _DRAWS_PER_LEVEL * count + _EXTRA_DRAWS
    for _ in range(budget):
        level = next(draws)
        if level.fingerprint in seen:
            continue
        seen.add(level.fingerprint)
        found.append(level)
        if len(found) == count:
            return found
    raise ConfigError(
        path, count,
        f"at most {len(found)}: {budget} draws found only {len(found)} distinct levels"
        + (" that are not held out" if exclude else ""),
        hint="request fewer levels, or widen the domain that levels are drawn from",
    )
