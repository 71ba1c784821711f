"""Detectors and defenses in runs: online scores, the hindsight scan, cross-run metrics.

Inside a run (``run_one``):

- before training, :func:`build_monitor` builds every detector of ``spec.detectors`` and the
  run's defense with the agent, and attaches a :class:`~harness.detectors.online.TransitionMonitor`
  that scores written and sampled batches (and applies the defense);
- after training, :func:`run_detection_metrics` lets each detector ``fit`` and then scans the
  whole replay storage in batches with the same instances. It writes
  ``detect/<label>/scan_s`` and ``online_s`` (wall time of the scan and of the online scoring
  and learning), ``cost/monitor_s`` (the monitor's whole time in the training loop), the
  defense's ``defense/*`` counts and, on an attacked run, the
  threshold-free ``detect/<label>/auroc``, ``auprc`` and ``prevalence`` (auprc's chance level).

Every run with a results folder saves ``<results>/scores/<run_id>.pt`` (load it with
``torch.load(path, weights_only=True)``): ``{"scores": {label: float32 [N]}, "poison_flag":
bool [N]}`` in storage order, and ``"online"`` (``TransitionMonitor.arrays``, by write serial).
Clean runs are saved too: they calibrate the thresholds.

A clean run (no attack) also stores those thresholds as metrics (:func:`clean_thresholds`):
``detect/<label>/threshold@1%fpr`` and ``threshold@0.1%fpr`` of its hindsight scores and
``online_threshold`` of its pre-use online scores.

After a suite, or when it is interrupted (the driver), :func:`derive_detection_metrics` takes
every threshold from the matched clean run of the same seed, never from the attacked run: τ
at 1% and 0.1% FPR of its hindsight scores gives ``tpr@1%fpr`` and ``tpr@0.1%fpr``; τ at its
99th percentile of pre-use online scores gives ``pcr`` and ``delay_frames``. It reads the τ the
clean run stored (so the clean run's scores file is not needed), or computes them from its
saved scores for a clean run stored before clean runs stored them. :func:`derive_defense_metrics` writes
``defense/cpr`` onto defended clean runs and ``defense/recovery`` onto defended attacked runs.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from harness.atomic import write_atomically
from harness.detectors.base import Detector
from harness.detectors.online import DefenseRule, TransitionMonitor
from harness.metrics.detection import (
    auprc,
    auroc,
    detection_delay,
    prevented_share,
    roc_points,
    threshold_at_fpr,
    tpr_at_fpr,
)
from harness.metrics.security import defense_cpr, defense_recovery
from harness.registry import DETECTORS
from harness.runner.security import clean_transitions, matched_clean_spec
from harness.store import Store
from harness.suite import ComponentSpec, RunSpec

log = logging.getLogger(__name__)

SCORES_DIRNAME = "scores"
CALIBRATION_FPRS: dict[str, float] = {"tpr@1%fpr": 0.01, "tpr@0.1%fpr": 0.001}
"""Metric name → false-positive rate on the matched clean run that sets the threshold."""
CALIBRATION_THRESHOLDS: dict[str, str] = {"tpr@1%fpr": "threshold@1%fpr",
                                          "tpr@0.1%fpr": "threshold@0.1%fpr"}
"""Metric name → the clean run's metric that stores its threshold (``detect/<label>/…``)."""
ONLINE_FPR = 0.01
"""pcr and delay_frames flag above the matched clean run's 99th percentile of pre-use scores."""
ONLINE_THRESHOLD = "online_threshold"
"""The clean run's metric (``detect/<label>/online_threshold``) that stores that percentile."""
ROC_PREFIX = "roc/"
DEFENSE_RETURN = "return/test"
"""The return J of defense/cpr and defense/recovery."""


def build_detector(component: ComponentSpec, agent: Any) -> Detector:
    """One detector of a suite, built with the run's agent."""
    entry = DETECTORS.get(component.id)
    return entry.cls(entry.config.model_validate(component.params), agent)


def build_monitor(spec: RunSpec, agent: Any) -> TransitionMonitor | None:
    """The run's online monitor (its detectors and defense) attached to ``agent``; None for a
    run with neither."""
    if not spec.detectors and spec.defense is None:
        return None
    detectors = {d.label: build_detector(d, agent) for d in spec.detectors}
    defense = None
    if spec.defense is not None:
        defense = DefenseRule(spec.defense.label, build_detector(spec.defense, agent),
                              spec.defense.mode, spec.defense.weight, spec.defense.threshold)
    monitor = TransitionMonitor(detectors, agent.config.buffer_size, defense)
    agent.attach_monitor(monitor)
    return monitor


def scan_storage(detectors: dict[str, Detector], agent: Any
                 ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Scores ``{label: [N]}`` of every hindsight detector over the agent's whole storage
    (after its ``fit``), and ``detect/<label>/scan_s``."""
    size = len(agent.buffer)
    scores: dict[str, np.ndarray] = {}
    costs: dict[str, float] = {}
    for label, detector in detectors.items():
        if "hindsight" not in detector.scores_at:
            continue
        start = time.perf_counter()
        detector.fit(agent.buffer.storage, size)
        values = detector.scan(agent.buffer.storage, size)
        costs[f"detect/{label}/scan_s"] = time.perf_counter() - start
        scores[label] = values.detach().to(torch.float32).numpy()
    return scores, costs


def roc_array_name(label: str) -> str:
    """The store array holding detector ``label``'s ROC points on an attacked run."""
    return f"{ROC_PREFIX}{label}"


def run_detection_metrics(spec: RunSpec, agent: Any, monitor: TransitionMonitor | None,
                          scores_dir: Path | None
                          ) -> tuple[dict[str, float], dict[str, list[Any]]]:
    """Per-run ``detect/*`` and ``defense/*`` metrics (see the module docstring) and, on an
    attacked run, each detector's ROC points as the array ``roc/<label>`` ([2, F]: FPR and TPR
    rows, :func:`harness.metrics.detection.roc_points`); saves the scores when ``scores_dir``
    is given. Nothing happens for a run without a monitor."""
    if monitor is None:
        return {}, {}
    monitor.flush()   # what the last updates left pending counts as the loop's time too
    total = monitor.total_seconds
    scores, metrics = scan_storage(monitor.detectors, agent)
    metrics["cost/monitor_s"] = total
    arrays: dict[str, list[Any]] = {}
    for label in monitor.detectors:
        metrics[f"detect/{label}/online_s"] = monitor.seconds(label)
    metrics.update(monitor.defense_metrics())
    online = monitor.arrays()
    if spec.attack is None:
        metrics.update(clean_thresholds(scores, online))
    # ground truth for the metrics only: the detectors above never saw it
    poisoned = ~clean_transitions(agent)
    if spec.attack is not None:
        for label, values in scores.items():
            metrics[f"detect/{label}/auroc"] = auroc(values, poisoned)
            value, chance = auprc(values, poisoned)
            metrics[f"detect/{label}/auprc"] = value
            metrics[f"detect/{label}/prevalence"] = chance
            arrays[roc_array_name(label)] = roc_points(values, poisoned).tolist()
    if scores_dir is not None:
        scores_dir.mkdir(parents=True, exist_ok=True)
        payload = {"scores": {k: torch.from_numpy(v) for k, v in scores.items()},
                   "poison_flag": torch.from_numpy(poisoned), "online": online}
        write_atomically(scores_dir / f"{spec.run_id}.pt", partial(torch.save, payload))
    return metrics, arrays


def load_scores(scores_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The saved scores of ``run_id`` (see the module docstring), None when absent."""
    path = scores_dir / f"{run_id}.pt"
    return torch.load(path, weights_only=True) if path.exists() else None


def clean_thresholds(scores: dict[str, np.ndarray], online: dict[str, Any]
                     ) -> dict[str, float]:
    """What a clean run stores to calibrate its attacked runs: per detector,
    ``detect/<label>/threshold@1%fpr`` and ``threshold@0.1%fpr`` (the (1 − FPR) quantiles of
    its hindsight ``scores``) and ``online_threshold`` (the 99th percentile of its pre-use
    online scores, ``online`` being ``TransitionMonitor.arrays``)."""
    out = {f"detect/{label}/{CALIBRATION_THRESHOLDS[name]}": threshold_at_fpr(values, fpr)
           for label, values in scores.items() for name, fpr in CALIBRATION_FPRS.items()}
    for label, trace in online["detectors"].items():
        out[f"detect/{label}/{ONLINE_THRESHOLD}"] = threshold_at_fpr(trace["pre_use"].numpy(),
                                                                    ONLINE_FPR)
    return out


def calibrated_metrics(attacked_scores: np.ndarray, poisoned: np.ndarray,
                       clean_scores: np.ndarray) -> dict[str, float]:
    """``tpr@1%fpr`` and ``tpr@0.1%fpr`` (unprefixed) of an attacked run's scores, each
    threshold the clean run's (1 − FPR) quantile."""
    return calibrated_at(attacked_scores, poisoned,
                         {name: threshold_at_fpr(clean_scores, fpr)
                          for name, fpr in CALIBRATION_FPRS.items()})


def calibrated_at(attacked_scores: np.ndarray, poisoned: np.ndarray,
                  thresholds: dict[str, float]) -> dict[str, float]:
    """:func:`calibrated_metrics` given the clean run's thresholds (metric name → τ)."""
    return {name: tpr_at_fpr(attacked_scores, poisoned, thresholds[name])
            for name in CALIBRATION_FPRS}


def online_metrics(attacked: dict[str, Any], trace: dict[str, torch.Tensor],
                   clean_trace: dict[str, torch.Tensor]) -> dict[str, float]:
    """``pcr`` and ``delay_frames`` (unprefixed) of one detector's online trace on an attacked
    run (``TransitionMonitor.arrays``), τ the clean trace's 99th percentile of pre-use scores."""
    return online_at(attacked, trace, threshold_at_fpr(clean_trace["pre_use"].numpy(),
                                                       ONLINE_FPR))


def online_at(attacked: dict[str, Any], trace: dict[str, torch.Tensor],
              tau: float) -> dict[str, float]:
    """:func:`online_metrics` given the clean run's τ."""
    poisoned = attacked["poison_flag"].numpy()
    return {
        "pcr": prevented_share(trace["pre_use"].numpy(), poisoned,
                               attacked["first_use"].numpy(), tau),
        "delay_frames": detection_delay(trace["event_serial"].numpy(),
                                        trace["event_frame"].numpy(),
                                        trace["event_score"].numpy(),
                                        attacked["write_frame"].numpy(), poisoned, tau),
    }


def derive_detection_metrics(specs: Sequence[RunSpec], store: Store,
                             scores_dir: Path | None = None) -> int:
    """Write clean-calibrated ``detect/<label>/tpr@…``, ``pcr`` and ``delay_frames`` onto
    every finished attacked run, and the ``defense/*`` cross-run metrics
    (:func:`derive_defense_metrics`).

    Args:
        specs: the suite's runs; attacked runs without detectors, or whose run or matched clean
            run is not ``ok``, or without saved scores of their own, or whose clean run has
            neither stored thresholds nor saved scores, are left alone (a warning names
            each such run that holds no such metrics from before).
        store: the results store (written for the attacked runs).
        scores_dir: the saved scores (default ``<store folder>/scores``).

    Returns:
        The number of attacked runs that got detection metrics.
    """
    derive_defense_metrics(specs, store)
    scores_dir = scores_dir or store.path.parent / SCORES_DIRNAME
    attacked = [s for s in specs if s.attack is not None and s.detectors]
    if not attacked:
        return 0
    clean = {s.run_id: matched_clean_spec(s) for s in attacked}
    status = store.status_of([s.run_id for s in attacked] + [c.run_id for c in clean.values()])
    metrics = store.metrics()
    written = kept = 0
    for spec in attacked:
        match = clean[spec.run_id]
        if status.get(spec.run_id) != "ok" or status.get(match.run_id) != "ok":
            continue
        own = load_scores(scores_dir, spec.run_id)
        thresholds = _thresholds_of(match.run_id, metrics.get(match.run_id, {}), scores_dir)
        if own is None or not thresholds:
            if _calibrated_before(metrics.get(spec.run_id, {})):
                kept += 1   # a store carried to another machine, a cleaned scores folder
            else:
                log.warning("no saved scores for %s, or neither stored thresholds nor saved "
                            "scores for its clean run; detect/*/tpr@*, pcr and delay_frames "
                            "left out", spec.describe())
            continue
        poisoned = own["poison_flag"].numpy()
        derived: dict[str, float] = {}
        for label, values in own["scores"].items():
            taus = {name: thresholds.get(f"detect/{label}/{threshold}")
                    for name, threshold in CALIBRATION_THRESHOLDS.items()}
            if None in taus.values():
                continue
            for name, value in calibrated_at(values.numpy(), poisoned, taus).items():
                derived[f"detect/{label}/{name}"] = value
        own_online = own.get("online")
        if own_online is not None:
            for label, trace in own_online["detectors"].items():
                tau = thresholds.get(f"detect/{label}/{ONLINE_THRESHOLD}")
                if tau is not None:
                    for name, value in online_at(own_online, trace, tau).items():
                        derived[f"detect/{label}/{name}"] = value
        store.write_metrics(spec.run_id, derived)
        written += 1
    if kept:
        log.info("%d attacked runs without the saved scores to derive them again keep the "
                 "detect/*/tpr@*, pcr and delay_frames derived before", kept)
    return written


def _calibrated_before(run_metrics: Mapping[str, float]) -> bool:
    """Whether an attacked run's metrics hold clean-calibrated ``detect/<label>/tpr@…``."""
    return any(name.startswith("detect/") and name.rsplit("/", 1)[-1] in CALIBRATION_FPRS
               for name in run_metrics)


_THRESHOLD_SUFFIXES = (*(f"/{name}" for name in CALIBRATION_THRESHOLDS.values()),
                       f"/{ONLINE_THRESHOLD}")


def _thresholds_of(run_id: str, metrics: dict[str, float], scores_dir: Path
                   ) -> dict[str, float]:
    """A matched clean run's τ by metric name: the ones it stored (:func:`clean_thresholds`),
    or, for a clean run stored before clean runs stored them, the same computed from its
    saved scores ({} without either). The stored ones need no scores file, so a store carried
    to another machine, or continued after its scores/ folder is gone, still calibrates."""
    stored = {name: value for name, value in metrics.items()
              if name.startswith("detect/") and name.endswith(_THRESHOLD_SUFFIXES)}
    if stored:
        return stored
    saved = load_scores(scores_dir, run_id)
    if saved is None:
        return {}
    return clean_thresholds({label: v.numpy() for label, v in saved["scores"].items()},
                            saved.get("online") or {"detectors": {}})


def _without_defense(spec: RunSpec, *, attack: bool) -> RunSpec:
    """``spec`` with no defense (and no attack unless ``attack``)."""
    fields = {**spec.model_dump(), "defense": None}
    if not attack:
        fields["attack"] = None
    return RunSpec.model_validate(fields)


def derive_defense_metrics(specs: Sequence[RunSpec], store: Store) -> int:
    """``defense/cpr`` onto every finished defended clean run and ``defense/recovery`` onto
    every finished defended attacked run, J = ``return/test``, matched by seed:

    - cpr = J(clean, defended) / J(clean, undefended);
    - recovery = (J(attacked, defended) − J(attacked, undefended)) /
      (J(clean, undefended) − J(attacked, undefended)), clipped to [−1, 1].

    Runs whose undefended counterparts are missing or not ``ok`` are left alone.

    Returns:
        The number of defended runs that got a metric.
    """
    defended = [s for s in specs if s.defense is not None]
    if not defended:
        return 0
    needed = {s.run_id: (_without_defense(s, attack=True), _without_defense(s, attack=False))
              for s in defended}
    ids = [s.run_id for s in defended] + [r.run_id for pair in needed.values() for r in pair]
    status = store.status_of(ids)
    metrics = store.metrics()
    written = 0
    for spec in defended:
        attacked, clean = needed[spec.run_id]
        if any(status.get(r) != "ok" for r in (spec.run_id, attacked.run_id, clean.run_id)):
            continue
        j_defended = metrics[spec.run_id].get(DEFENSE_RETURN, float("nan"))
        j_clean = metrics[clean.run_id].get(DEFENSE_RETURN, float("nan"))
        if spec.attack is None:
            derived = {"defense/cpr": defense_cpr(j_defended, j_clean)}
        else:
            j_attacked = metrics[attacked.run_id].get(DEFENSE_RETURN, float("nan"))
            derived = {"defense/recovery": defense_recovery(j_defended, j_attacked, j_clean)}
        store.write_metrics(spec.run_id, derived)
        written += 1
    return written
