"""Detectors in runs: hindsight scores of the whole storage, and cross-run thresholds.

Inside a run (``run_one``, after training): :func:`run_detection_metrics` builds every
scoring-only detector of ``spec.detectors`` with the trained agent and scans the whole replay
storage in batches. It writes ``detect/<label>/scan_s`` (the scan's wall time) and, on an
attacked run, the threshold-free ``detect/<label>/auroc``, ``auprc`` and ``prevalence`` (the
chance level of auprc) from the ground truth. Every run with a results folder also saves
``<results>/scores/<run_id>.pt`` (load with ``torch.load(path, weights_only=True)``):
``{"scores": {label: float32 [N]}, "poison_flag": bool [N]}`` in storage order, clean runs
included (they calibrate the thresholds).

After a suite (the driver): :func:`derive_detection_metrics` takes τ at 1% and 0.1% FPR from the
matched clean run's scores (:func:`harness.metrics.detection.threshold_at_fpr`), never from the
attacked run, and writes ``detect/<label>/tpr@1%fpr`` and ``tpr@0.1%fpr`` onto the attacked run.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from harness.metrics.detection import auprc, auroc, threshold_at_fpr, tpr_at_fpr
from harness.registry import DETECTORS
from harness.runner.security import clean_transitions, matched_clean_spec
from harness.store import Store
from harness.suite import RunSpec

log = logging.getLogger(__name__)

SCORES_DIRNAME = "scores"
CALIBRATION_FPRS: dict[str, float] = {"tpr@1%fpr": 0.01, "tpr@0.1%fpr": 0.001}
"""Metric name → false-positive rate on the matched clean run that sets the threshold."""


def scan_storage(spec: RunSpec, agent: Any) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Scores ``{label: [N]}`` of every scoring-only detector over the agent's whole storage,
    and ``detect/<label>/scan_s``."""
    size = len(agent.buffer)
    scores: dict[str, np.ndarray] = {}
    costs: dict[str, float] = {}
    for detector_spec in spec.detectors:
        entry = DETECTORS.get(detector_spec.id)
        detector = entry.cls(entry.config.model_validate(detector_spec.params), agent)
        start = time.perf_counter()
        values = detector.scan(agent.buffer.storage, size)
        costs[f"detect/{detector_spec.label}/scan_s"] = time.perf_counter() - start
        scores[detector_spec.label] = values.detach().to(torch.float32).numpy()
    return scores, costs


def run_detection_metrics(spec: RunSpec, agent: Any, scores_dir: Path | None) -> dict[str, float]:
    """Per-run ``detect/*`` metrics (see the module docstring); saves the scores when
    ``scores_dir`` is given. Nothing happens for a run without detectors."""
    if not spec.detectors:
        return {}
    scores, metrics = scan_storage(spec, agent)
    # ground truth for the metrics only: the detectors above never saw it
    poisoned = ~clean_transitions(agent)
    if spec.attack is not None:
        for label, values in scores.items():
            metrics[f"detect/{label}/auroc"] = auroc(values, poisoned)
            value, chance = auprc(values, poisoned)
            metrics[f"detect/{label}/auprc"] = value
            metrics[f"detect/{label}/prevalence"] = chance
    if scores_dir is not None:
        scores_dir.mkdir(parents=True, exist_ok=True)
        torch.save({"scores": {k: torch.from_numpy(v) for k, v in scores.items()},
                    "poison_flag": torch.from_numpy(poisoned)},
                   scores_dir / f"{spec.run_id}.pt")
    return metrics


def load_scores(scores_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The saved scores of ``run_id`` (see the module docstring), None when absent."""
    path = scores_dir / f"{run_id}.pt"
    return torch.load(path, weights_only=True) if path.exists() else None


def calibrated_metrics(attacked_scores: np.ndarray, poisoned: np.ndarray,
                       clean_scores: np.ndarray) -> dict[str, float]:
    """``tpr@1%fpr`` and ``tpr@0.1%fpr`` (unprefixed) of an attacked run's scores, each
    threshold the clean run's (1 − FPR) quantile."""
    return {name: tpr_at_fpr(attacked_scores, poisoned, threshold_at_fpr(clean_scores, fpr))
            for name, fpr in CALIBRATION_FPRS.items()}


def derive_detection_metrics(specs: Sequence[RunSpec], store: Store,
                             scores_dir: Path | None = None) -> int:
    """Write clean-calibrated ``detect/<label>/tpr@…`` onto every finished attacked run.

    Args:
        specs: the suite's runs; attacked runs without detectors, or whose run or matched clean
            run is not ``ok`` or has no saved scores, are left alone.
        store: the results store (written for the attacked runs).
        scores_dir: the saved scores (default ``<store folder>/scores``).

    Returns:
        The number of attacked runs that got metrics.
    """
    scores_dir = scores_dir or store.path.parent / SCORES_DIRNAME
    attacked = [s for s in specs if s.attack is not None and s.detectors]
    if not attacked:
        return 0
    clean = {s.run_id: matched_clean_spec(s) for s in attacked}
    status = store.status_of([s.run_id for s in attacked] + [c.run_id for c in clean.values()])
    written = 0
    for spec in attacked:
        match = clean[spec.run_id]
        if status.get(spec.run_id) != "ok" or status.get(match.run_id) != "ok":
            continue
        own, reference = load_scores(scores_dir, spec.run_id), load_scores(scores_dir, match.run_id)
        if own is None or reference is None:
            log.warning("no saved scores for %s or its clean run; detect/*/tpr@* left out",
                        spec.describe())
            continue
        poisoned = own["poison_flag"].numpy()
        derived: dict[str, float] = {}
        for label, values in own["scores"].items():
            if label not in reference["scores"]:
                continue
            for name, value in calibrated_metrics(values.numpy(), poisoned,
                                                  reference["scores"][label].numpy()).items():
                derived[f"detect/{label}/{name}"] = value
        store.write_metrics(spec.run_id, derived)
        written += 1
    return written
