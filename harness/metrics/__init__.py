"""Per-run metrics as pure functions over evaluation results."""

from harness.metrics.names import KNOWN_METRICS, is_known_metric

__all__ = ["KNOWN_METRICS", "is_known_metric"]
