"""Detectors (registry ``DETECTORS``): per-transition suspicion scores, higher = more suspicious.

Each is a :class:`~harness.detectors.base.Detector` built as ``cls(config, agent)``; see that
module for the protocol and capabilities, and ``harness.runner.detection`` for when scores are
taken and how they are measured.
"""

from harness.detectors.base import SCAN_CHUNK, Detector, without_labels
from harness.detectors.td_residual import (
    TDResidualConfig,
    TDResidualDetector,
    robust_standardize,
)

__all__ = ["SCAN_CHUNK", "Detector", "TDResidualConfig", "TDResidualDetector",
           "robust_standardize", "without_labels"]
