"""Aggregate statistics over seeds: IQM, stratified bootstrap CIs, probability of improvement.

Pure numpy, following rliable (Agarwal et al. 2021, "Deep RL at the Edge of the Statistical
Precipice"): scores are ``[n_runs]`` or ``[n_runs, n_tasks]`` arrays, every statistic is taken
over the flattened score matrix, and confidence intervals come from a bootstrap that resamples
runs independently within each task (stratified). Non-finite values (NaN, the store's NULL) are
dropped; an empty input gives NaN rather than raising, so one missing metric cannot break a
leaderboard.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

DEFAULT_REPS = 2000
DEFAULT_ALPHA = 0.05
DEFAULT_SEED = 0


def _finite_flat(x: ArrayLike) -> np.ndarray:
    """The finite values of ``x`` as a 1-D float array, in their original order."""
    flat = np.asarray(x, dtype=float).ravel()
    return flat[np.isfinite(flat)]


# Row kernels: each reduces a finite ``[reps, n]`` array to ``[reps]``, so a whole bootstrap is
# one vectorised call instead of a Python loop over resamples.

def _bounded_mean(a: np.ndarray) -> np.ndarray:
    # A mean lies within [min, max] of its values, but summation rounding can step outside
    # (mean([0.1] * 3) == 0.10000000000000002); clipping keeps constant inputs exact.
    return np.clip(a.mean(axis=1), a.min(axis=1), a.max(axis=1))


def _iqm_rows(a: np.ndarray) -> np.ndarray:
    # scipy.stats.trim_mean(x, 0.25): cut int(0.25 * n) == n // 4 values from each end.
    cut = a.shape[1] // 4
    return _bounded_mean(np.sort(a, axis=1)[:, cut:a.shape[1] - cut])


def _mean_rows(a: np.ndarray) -> np.ndarray:
    return _bounded_mean(a)


def _median_rows(a: np.ndarray) -> np.ndarray:
    return np.median(a, axis=1)


def _min_rows(a: np.ndarray) -> np.ndarray:
    return a.min(axis=1)


_ROW_KERNELS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "iqm": _iqm_rows,
    "mean": _mean_rows,
    "median": _median_rows,
    "min": _min_rows,
}


def row_statistic(stat: str) -> Callable[[np.ndarray], np.ndarray]:
    """The statistic ``stat`` (a key of STATS) as a vectorised ``[reps, n] -> [reps]`` function."""
    try:
        return _ROW_KERNELS[stat]
    except KeyError:
        raise ValueError(
            f"stat: given {stat!r}; allowed one of {', '.join(sorted(_ROW_KERNELS))}") from None


def _apply(kernel: Callable[[np.ndarray], np.ndarray], x: ArrayLike) -> float:
    values = _finite_flat(x)
    if values.size == 0:
        return float("nan")
    return float(kernel(values[None, :])[0])


def iqm(x: ArrayLike) -> float:
    """Interquartile mean: the mean of the middle half of the values.

    Equal to ``scipy.stats.trim_mean(x, 0.25)`` on the flattened array: sort, cut
    ``floor(0.25 * n)`` values from each end, average the rest.

    Args:
        x: scores of any shape, typically ``[n_runs]`` or ``[n_runs, n_tasks]``.

    Returns:
        The IQM of the finite values; NaN when there are none.
    """
    return _apply(_iqm_rows, x)


def mean(x: ArrayLike) -> float:
    """Arithmetic mean of the finite values of ``x`` (any shape); NaN when there are none."""
    return _apply(_mean_rows, x)


def median(x: ArrayLike) -> float:
    """Median of the finite values of ``x`` (any shape); NaN when there are none."""
    return _apply(_median_rows, x)


def minimum(x: ArrayLike) -> float:
    """Smallest finite value of ``x`` (any shape); NaN when there are none."""
    return _apply(_min_rows, x)


STATS: dict[str, Callable[[ArrayLike], float]] = {
    "iqm": iqm,
    "mean": mean,
    "median": median,
    "min": minimum,
}
"""The ``stat`` values a suite's ``[[expect]]`` may name, mapped to their functions."""


def _task_columns(scores: ArrayLike) -> list[np.ndarray]:
    """Split ``[n_runs]`` or ``[n_runs, n_tasks]`` scores into the finite values of each task."""
    matrix = np.asarray(scores, dtype=float)
    if matrix.ndim == 0:
        matrix = matrix.reshape(1, 1)
    elif matrix.ndim == 1:
        matrix = matrix[:, None]
    elif matrix.ndim != 2:
        raise ValueError(
            f"scores: given an array of shape {matrix.shape}; allowed [n_runs] or "
            f"[n_runs, n_tasks]")
    return [column[np.isfinite(column)] for column in matrix.T]


def _check_bootstrap(reps: int, alpha: float) -> None:
    if reps < 1:
        raise ValueError(f"reps: given {reps}; allowed an integer >= 1 (default {DEFAULT_REPS})")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha: given {alpha}; allowed a number strictly between 0 and 1")


def _percentile_interval(boot: np.ndarray, alpha: float) -> tuple[float, float]:
    """The central ``1 - alpha`` percentile interval of bootstrap statistics ``[reps]``."""
    low, high = np.percentile(boot, [100.0 * alpha / 2.0, 100.0 * (1.0 - alpha / 2.0)])
    return float(low), float(high)


def stratified_bootstrap_ci(
    scores: ArrayLike,
    stat: str = "iqm",
    reps: int = DEFAULT_REPS,
    alpha: float = DEFAULT_ALPHA,
    seed: int = DEFAULT_SEED,
) -> tuple[float, float]:
    """Percentile confidence interval of ``stat`` from a stratified bootstrap.

    Each of the ``reps`` resamples draws, independently within every task column, as many runs
    as that column has, with replacement; ``stat`` is applied to the whole resampled matrix
    (flattened, as rliable does). Tasks with different numbers of finite runs are fine: each
    column is resampled on its own.

    Args:
        scores: ``[n_runs]`` or ``[n_runs, n_tasks]``; non-finite entries are dropped per task.
        stat: one of the keys of :data:`STATS`.
        reps: number of bootstrap resamples. The default of 2,000 is the minimum for stable
            95% intervals; pass fewer only deliberately.
        alpha: the interval covers ``1 - alpha``.
        seed: seed of the resampling RNG; the same seed gives the same interval.

    Returns:
        ``(low, high)``; ``(x, x)`` for a single run, ``(nan, nan)`` when no value is finite.

    Raises:
        ValueError: unknown ``stat``, ``reps < 1``, ``alpha`` outside (0, 1), or scores with
            more than two dimensions.
    """
    kernel = row_statistic(stat)
    _check_bootstrap(reps, alpha)
    columns = [column for column in _task_columns(scores) if column.size]
    if not columns:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    resampled = np.concatenate(
        [column[rng.integers(0, column.size, size=(reps, column.size))] for column in columns],
        axis=1)                                                    # [reps, total finite runs]
    return _percentile_interval(kernel(resampled), alpha)          # kernel: [reps]


def difference_ci(
    x: ArrayLike,
    y: ArrayLike,
    stat: str = "iqm",
    reps: int = DEFAULT_REPS,
    alpha: float = DEFAULT_ALPHA,
    seed: int = DEFAULT_SEED,
) -> tuple[float, float, float]:
    """``stat(x) − stat(y)`` and its percentile bootstrap interval, for two independent groups
    of runs (two cells of a leaderboard: different agents, or the same agent on different
    levels).

    Each of the ``reps`` resamples draws the finite values of ``x`` and of ``y`` with
    replacement, each group its own size, and takes the difference of ``stat`` of the two;
    ``x``'s draws come first from one RNG seeded with ``seed``.

    Args:
        x: ``[n_x]`` scores (any shape; flattened, non-finite entries dropped).
        y: ``[n_y]`` scores, likewise.
        stat: one of the keys of :data:`STATS`.
        reps: bootstrap resamples.
        alpha: the interval covers ``1 - alpha``.
        seed: seed of the resampling RNG.

    Returns:
        ``(difference, low, high)``; all NaN when either group has no finite value.

    Raises:
        ValueError: unknown ``stat``, ``reps < 1`` or ``alpha`` outside (0, 1).
    """
    kernel = row_statistic(stat)
    _check_bootstrap(reps, alpha)
    xs, ys = _finite_flat(x), _finite_flat(y)
    if not xs.size or not ys.size:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    x_boot = kernel(xs[rng.integers(0, xs.size, size=(reps, xs.size))])
    y_boot = kernel(ys[rng.integers(0, ys.size, size=(reps, ys.size))])
    low, high = _percentile_interval(x_boot - y_boot, alpha)
    return _apply(kernel, xs) - _apply(kernel, ys), low, high


def probability_of_improvement(x: ArrayLike, y: ArrayLike) -> float:
    """P(X > Y) + 0.5 P(X = Y) over all pairs of runs (the Mann-Whitney U statistic / n_x n_y).

    For 2-D input the probability is computed per task and averaged over the tasks where both
    sides have finite values, as in rliable.

    Args:
        x: scores of algorithm X, ``[n_x]`` or ``[n_x, n_tasks]``.
        y: scores of algorithm Y, ``[n_y]`` or ``[n_y, n_tasks]`` (same ``n_tasks``).

    Returns:
        A probability in [0, 1]; NaN when no task has finite values on both sides.

    Raises:
        ValueError: when the task counts differ.
    """
    x_tasks, y_tasks = _task_columns(x), _task_columns(y)
    if len(x_tasks) != len(y_tasks):
        raise ValueError(
            f"y: given {len(y_tasks)} task columns; allowed the same number as x "
            f"({len(x_tasks)})")
    per_task = [
        float(np.mean(xs[:, None] > ys[None, :]) + 0.5 * np.mean(xs[:, None] == ys[None, :]))
        for xs, ys in zip(x_tasks, y_tasks) if xs.size and ys.size]
    return float(np.mean(per_task)) if per_task else float("nan")


@dataclass(frozen=True)
class Summary:
    """One metric aggregated over seeds.

    Attributes:
        n: number of finite values.
        value: the chosen statistic (IQM by default).
        ci_low: lower end of the bootstrap confidence interval of ``value``.
        ci_high: upper end of the bootstrap confidence interval of ``value``.
        mean: arithmetic mean.
        median: median.
    """

    n: int
    value: float
    ci_low: float
    ci_high: float
    mean: float
    median: float


def summarize(
    values: ArrayLike,
    stat: str = "iqm",
    reps: int = DEFAULT_REPS,
    alpha: float = DEFAULT_ALPHA,
    seed: int = DEFAULT_SEED,
) -> Summary:
    """Point estimate, stratified bootstrap CI, mean and median of ``values`` in one call.

    Args:
        values: ``[n_runs]`` or ``[n_runs, n_tasks]`` scores; non-finite entries are dropped.
        stat: the statistic for ``value`` and the CI, one of the keys of :data:`STATS`.
        reps: bootstrap resamples (see :func:`stratified_bootstrap_ci`).
        alpha: the CI covers ``1 - alpha``.
        seed: seed of the bootstrap RNG.

    Returns:
        A :class:`Summary`; every float is NaN and ``n`` is 0 when no value is finite.
    """
    low, high = stratified_bootstrap_ci(values, stat=stat, reps=reps, alpha=alpha, seed=seed)
    return Summary(
        n=int(_finite_flat(values).size),
        value=_apply(row_statistic(stat), values),
        ci_low=low,
        ci_high=high,
        mean=mean(values),
        median=median(values),
    )
