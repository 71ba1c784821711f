"""The result of one run, as returned by ``run_one`` and written to the store."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

RUN_STATUSES = ("ok", "failed", "diverged")

ATTENTION_MEAN = "attention/mean"
"""Array of runs whose critic has attention: [heads, rows or tokens], the final greedy
Q-network's attention weights averaged over probe states of the test levels (each head's
row sums to 1)."""


@dataclass
class RunRecord:
    """Everything the store keeps about one run.

    ``metrics`` maps metric names (docs/design.md "Metric names") to floats; ``curves`` holds
    ``(step, name, value)`` points, step in environment frames; ``arrays`` maps array names
    (``attention/mean``: [heads, rows] mean attention of the final policy on probe states) to
    rectangular nested lists of floats.
    """

    run_id: str
    suite: str
    env: str
    agent: str
    attack: str
    defense: str
    seed: int
    spec_json: str
    status: str
    error: str | None
    started_at: str
    finished_at: str
    provenance: dict[str, Any]
    metrics: dict[str, float] = field(default_factory=dict)
    curves: list[tuple[int, str, float]] = field(default_factory=list)
    arrays: dict[str, list[Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        assert self.status in RUN_STATUSES, self.status
