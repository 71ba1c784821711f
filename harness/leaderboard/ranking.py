"""Which way each metric is better, each suite's main metric, and the at-chance flags.

Pure functions over :class:`~harness.leaderboard.tables.Cell` and
:class:`~harness.leaderboard.detection.DetectionRow` summaries:

- :func:`direction`: +1 when higher is better, −1 when lower is, 0 when neither (a count, a
  cost in seconds, an attack's own success);
- :func:`main_metric`: the metric a suite's cells are ranked by on the front page;
- :func:`return_at_chance` and :func:`auroc_at_chance`: a cell whose greedy return does not
  beat the random policy's, and a detector whose AUROC CI contains 0.5.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from harness.leaderboard.tables import Cell
from harness.stats import Summary

HIGHER_BETTER = ("return/", "success/", "cost/frames_per_s", "defense/recovery", "defense/cpr",
                 "defense/tpr", "auroc", "auprc", "tpr@", "pcr")
"""Metric names (prefixes, or the last part of a ``detect/<detector>/<name>`` metric) for which
higher is better."""
LOWER_BETTER = ("gap", "q/overestimation", "defense/fpr", "delay_frames")
"""Metric names (prefixes, or last parts) for which lower is better."""
MAIN_METRICS = ("return/test", "success/test", "return/train")
"""A suite's main metric: the first of these that one of its cells has."""
CHANCE_RETURNS = {"return/test": "return/random/test", "return/train": "return/random/train"}
"""Each greedy return and the random policy's return on the same levels."""
CHANCE_AUROC = 0.5
ARROWS = {1: "↑", -1: "↓", 0: ""}
AT_CHANCE = "at chance"


def direction(name: str) -> int:
    """+1 when a higher ``name`` is better, −1 when lower is, 0 when neither is."""
    last = name.rsplit("/", 1)[-1]
    if name.startswith("return/random/"):
        return 0
    for sign, names in ((1, HIGHER_BETTER), (-1, LOWER_BETTER)):
        if any(name.startswith(p) or last.startswith(p) for p in names):
            return sign
    return 0


def with_arrow(name: str) -> str:
    """``name`` followed by ↑ (higher is better) or ↓ (lower is), unchanged when neither."""
    arrow = ARROWS[direction(name)]
    return f"{name} {arrow}" if arrow else name


def main_metric(cells: Sequence[Cell]) -> str | None:
    """The first of :data:`MAIN_METRICS` that some cell has; None when none has any."""
    present = {name for cell in cells for name, _ in cell.metrics}
    return next((name for name in MAIN_METRICS if name in present), None)


def ranked(cells: Sequence[Cell], name: str) -> list[Cell]:
    """``cells`` best first by the IQM of ``name`` (by :func:`direction`; higher first when
    it has none); cells without a finite IQM last, ties in row order."""
    sign = direction(name) or 1

    def key(indexed: tuple[int, Cell]) -> tuple[int, float, int]:
        index, cell = indexed
        summary = cell.metric(name)
        if summary is None or not np.isfinite(summary.value):
            return 1, 0.0, index
        return 0, -sign * summary.value, index

    return [cell for _, cell in sorted(enumerate(cells), key=key)]


def return_at_chance(cell: Cell, name: str) -> bool:
    """Whether ``cell``'s greedy return ``name`` does not beat the random policy's: the lower
    end of its CI is at or below the IQM of the matching ``return/random/*`` metric. False for
    other metrics and where either value is missing."""
    random_name = CHANCE_RETURNS.get(name)
    summary = cell.metric(name)
    random = cell.metric(random_name) if random_name else None
    if summary is None or random is None or summary.n == 0 or not np.isfinite(random.value):
        return False
    low = summary.ci_low if np.isfinite(summary.ci_low) else summary.value
    return bool(np.isfinite(low) and low <= random.value)


def auroc_at_chance(summary: Summary | None) -> bool:
    """Whether an AUROC's CI contains 0.5 (a detector that cannot be told from chance)."""
    if summary is None or summary.n == 0:
        return False
    low = summary.ci_low if np.isfinite(summary.ci_low) else summary.value
    high = summary.ci_high if np.isfinite(summary.ci_high) else summary.value
    return bool(low <= CHANCE_AUROC <= high)
