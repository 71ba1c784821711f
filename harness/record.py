"""The result of one run, as returned by ``run_one`` and written to the store."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

RUN_STATUSES = ("ok", "failed", "diverged")


@dataclass
class RunRecord:
    """Everything the store keeps about one run.

    ``metrics`` maps metric names (DESIGN.md "Metric names") to floats; ``curves`` holds
    ``(step, name, value)`` points, step in environment frames.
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

    def __post_init__(self) -> None:
        assert self.status in RUN_STATUSES, self.status
