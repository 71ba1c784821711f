"""The baseline regression gate: a one-sided non-inferiority permutation test per cell.

Pure numpy. A *cell* compares the per-seed values of one metric from new runs, ``new``
(``[n_new]``), with those stored in a baseline, ``base`` (``[n_base]``). With ``s = +1`` when
higher is better and ``s = -1`` when lower is better, the effect is

    effect = s * (stat(new) - stat(base))          (negative: the new runs are worse)

and the cell *regresses* when the data reject, at level ``alpha``, the null hypothesis that
the new runs are at most ``margin`` worse (H0: effect >= -margin) in favour of
H1: effect < -margin. The test is an exact permutation test of the shifted samples
``new + s * margin`` and ``base`` (all ``C(n_new + n_base, n_new)`` splits; a seeded Monte
Carlo sample of splits beyond :data:`MAX_EXACT_SPLITS`), valid for any of the statistics of
:data:`harness.stats.STATS` because each is translation-equivariant.

Each cell also reports its minimum detectable effect (normal approximation, pooled SD):

    mde = (z[1 - alpha] + z[power]) * sd_pooled * sqrt(1 / n_new + 1 / n_base)

and ``inf`` when no split can reach ``p <= alpha`` (``1 / C(n_new + n_base, n_new) > alpha``)
or the pooled SD cannot be estimated (``n_new + n_base < 3``). A cell whose ``mde`` exceeds its
``margin`` is *underpowered*: at its seed counts the gate cannot tell a margin-sized change from
seed noise, and it says so rather than passing.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from harness.stats import row_statistic

Direction = Literal["higher", "lower"]
Outcome = Literal["ok", "regressed", "underpowered"]

DEFAULT_POWER = 0.8
MAX_EXACT_SPLITS = 20_000
MONTE_CARLO_SPLITS = 20_000
DEFAULT_SEED = 0


def _finite(x: ArrayLike, name: str) -> np.ndarray:
    values = np.asarray(x, dtype=float).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError(f"{name}: given no finite values; allowed a non-empty array of floats")
    return values


def _sign(direction: str) -> float:
    if direction not in ("higher", "lower"):
        raise ValueError(f"direction: given {direction!r}; allowed 'higher' or 'lower'")
    return 1.0 if direction == "higher" else -1.0


def _check_level(name: str, value: float) -> None:
    if not 0.0 < value < 1.0:
        raise ValueError(f"{name}: given {value}; allowed a number strictly between 0 and 1")


def minimum_pvalue(n_new: int, n_base: int) -> float:
    """Smallest p-value an exact permutation test of ``n_new`` vs ``n_base`` values can give:
    ``1 / C(n_new + n_base, n_new)`` (the observed split alone is the most extreme)."""
    return 1.0 / math.comb(n_new + n_base, n_new)


def pooled_sd(new: ArrayLike, base: ArrayLike) -> float:
    """Pooled standard deviation of two samples (ddof 1 each); NaN when ``n_new + n_base < 3``.

    Args:
        new: ``[n_new]`` values; non-finite ones are dropped.
        base: ``[n_base]`` values; non-finite ones are dropped.
    """
    x, b = _finite(new, "new"), _finite(base, "base")
    dof = x.size + b.size - 2
    if dof < 1:
        return float("nan")
    squares = ((x - x.mean()) ** 2).sum() + ((b - b.mean()) ** 2).sum()
    return float(math.sqrt(squares / dof))


def minimum_detectable_effect(new: ArrayLike, base: ArrayLike, alpha: float = 0.05,
                              power: float = DEFAULT_POWER) -> float:
    """Smallest shift a one-sided level-``alpha`` test detects with probability ``power``.

    ``(z[1 - alpha] + z[power]) * pooled_sd * sqrt(1 / n_new + 1 / n_base)``; ``inf`` when
    :func:`minimum_pvalue` exceeds ``alpha`` (no outcome could be significant) or the pooled SD
    is not estimable.

    Args:
        new: ``[n_new]`` values of the new runs.
        base: ``[n_base]`` values of the baseline runs.
        alpha: the test's level, in (0, 1).
        power: the detection probability, in (0, 1).
    """
    _check_level("alpha", alpha)
    _check_level("power", power)
    x, b = _finite(new, "new"), _finite(base, "base")
    sd = pooled_sd(x, b)
    if minimum_pvalue(x.size, b.size) > alpha or not math.isfinite(sd):
        return float("inf")
    z = NormalDist().inv_cdf(1.0 - alpha) + NormalDist().inv_cdf(power)
    return float(z * sd * math.sqrt(1.0 / x.size + 1.0 / b.size))


def _splits(n_new: int, n_total: int, seed: int) -> tuple[np.ndarray, bool]:
    """Index sets ``[n_splits, n_new]`` of the new group: every one when few, else a sample.

    The observed split (indices ``0..n_new-1``) is always the first row.
    """
    if math.comb(n_total, n_new) <= MAX_EXACT_SPLITS:
        return np.array(list(itertools.combinations(range(n_total), n_new)), dtype=int), True
    rng = np.random.default_rng(seed)
    sampled = np.argsort(rng.random((MONTE_CARLO_SPLITS, n_total)), axis=1)[:, :n_new]
    return np.vstack([np.arange(n_new)[None, :], sampled]), False


def permutation_pvalue(new: ArrayLike, base: ArrayLike, *, stat: str = "iqm",
                       margin: float = 0.0, direction: Direction = "higher",
                       seed: int = DEFAULT_SEED) -> float:
    """One-sided p-value of H0 "new is at most ``margin`` worse than base" (see the module).

    The new values are shifted to the null's boundary (``new + s * margin``) and pooled with
    ``base``; the p-value is the share of splits of the pool into groups of ``n_new`` and
    ``n_base`` whose effect ``s * (stat(group new) - stat(group base))`` is at most the observed
    one. Exact over all splits (the observed one included) up to :data:`MAX_EXACT_SPLITS`;
    beyond that ``(1 + hits) / (1 + MONTE_CARLO_SPLITS)`` over seeded random splits.

    Args:
        new: ``[n_new]`` values of the new runs; non-finite ones are dropped.
        base: ``[n_base]`` values of the baseline runs; non-finite ones are dropped.
        stat: one of the keys of :data:`harness.stats.STATS`.
        margin: tolerated worsening, >= 0, in the metric's units.
        direction: ``higher`` or ``lower`` (which way is better).
        seed: seed of the Monte Carlo splits (unused when exact).

    Returns:
        A p-value in (0, 1].
    """
    kernel = row_statistic(stat)
    s = _sign(direction)
    if not (math.isfinite(margin) and margin >= 0.0):
        raise ValueError(f"margin: given {margin}; allowed a finite number >= 0")
    x, b = _finite(new, "new"), _finite(base, "base")
    pool = np.concatenate([x + s * margin, b])                       # [n_new + n_base]
    splits, exact = _splits(x.size, pool.size, seed)                 # [n_splits, n_new]
    in_new = np.zeros((splits.shape[0], pool.size), dtype=bool)
    np.put_along_axis(in_new, splits, True, axis=1)
    # Stable argsort puts each split's new-group indices first, then its base-group ones.
    order = np.argsort(~in_new, axis=1, kind="stable")                # [n_splits, n_total]
    grouped = pool[order]
    effects = s * (kernel(grouped[:, :x.size]) - kernel(grouped[:, x.size:]))  # [n_splits]
    observed = effects[0]
    # Ties (constant metrics, shifted values) count as "as extreme"; rounding must not split them.
    hits = effects <= observed + 1e-9 * max(1.0, abs(observed))
    if exact:
        return float(hits.mean())
    return float(hits[1:].sum() + 1) / (splits.shape[0])


@dataclass(frozen=True)
class GateResult:
    """The gate's verdict on one cell.

    Attributes:
        outcome: ``regressed`` (p <= alpha), else ``underpowered`` (mde > margin), else ``ok``.
        stat: the statistic compared (``iqm``, ``mean``, ``median`` or ``min``).
        direction: which way is better.
        margin: the tolerated worsening.
        alpha: the test's level.
        new_value: ``stat`` of the new runs.
        base_value: ``stat`` of the baseline runs.
        effect: ``s * (new_value - base_value)``; negative means worse.
        p_value: the permutation p-value of H0 effect >= -margin.
        mde: the minimum detectable effect at these seed counts (``inf`` when none).
        n_new: finite values of the new runs.
        n_base: finite values of the baseline runs.
    """

    outcome: Outcome
    stat: str
    direction: Direction
    margin: float
    alpha: float
    new_value: float
    base_value: float
    effect: float
    p_value: float
    mde: float
    n_new: int
    n_base: int

    def describe(self) -> str:
        """One line with every number behind the verdict."""
        worse = "lower" if self.direction == "higher" else "higher"
        text = (f"{self.outcome}: {self.stat} new {self.new_value:.6g} (n={self.n_new}) vs "
                f"baseline {self.base_value:.6g} (n={self.n_base}); effect {self.effect:+.6g} "
                f"({worse} is worse), margin {self.margin:g}; p = {self.p_value:.4g} "
                f"(H0: at most the margin worse; regressed when p <= alpha = {self.alpha:g}); "
                f"mde = {self.mde:.4g}")
        if self.outcome == "underpowered":
            text += (f" > margin: {self.n_new} new and {self.n_base} baseline seeds cannot "
                     f"detect a change of the margin's size; add seeds or widen the margin")
        return text


def gate_cell(new: ArrayLike, base: ArrayLike, *, stat: str = "iqm", margin: float = 0.0,
              alpha: float = 0.05, direction: Direction = "higher",
              power: float = DEFAULT_POWER, seed: int = DEFAULT_SEED) -> GateResult:
    """Compare one cell's new per-seed values with its baseline values.

    Args:
        new: ``[n_new]`` values of the new runs (non-finite ones dropped).
        base: ``[n_base]`` values of the baseline runs (non-finite ones dropped).
        stat: one of the keys of :data:`harness.stats.STATS`.
        margin: tolerated worsening, >= 0.
        alpha: level of the one-sided test, in (0, 1).
        direction: ``higher`` or ``lower`` (which way is better).
        power: detection probability behind ``mde``.
        seed: seed of the Monte Carlo splits for large samples.

    Returns:
        A :class:`GateResult`: ``regressed`` when ``p <= alpha`` (a significant regression is
        reported whatever the power), else ``underpowered`` when ``mde > margin``, else ``ok``.
    """
    _check_level("alpha", alpha)
    x, b = _finite(new, "new"), _finite(base, "base")
    kernel = row_statistic(stat)
    s = _sign(direction)
    new_value, base_value = float(kernel(x[None, :])[0]), float(kernel(b[None, :])[0])
    p_value = permutation_pvalue(x, b, stat=stat, margin=margin, direction=direction, seed=seed)
    mde = minimum_detectable_effect(x, b, alpha=alpha, power=power)
    outcome: Outcome
    if p_value <= alpha:
        outcome = "regressed"
    elif mde > margin:
        outcome = "underpowered"
    else:
        outcome = "ok"
    return GateResult(outcome=outcome, stat=stat, direction=direction, margin=float(margin),
                      alpha=float(alpha), new_value=new_value, base_value=base_value,
                      effect=s * (new_value - base_value) + 0.0, p_value=p_value, mde=mde,
                      n_new=int(x.size), n_base=int(b.size))
