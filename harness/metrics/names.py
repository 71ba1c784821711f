"""The metric names Bellwether writes (docs/design.md "Metric names"); used to validate suites."""

from __future__ import annotations

import re

GENERALIZATION_METRICS = (
    "return/train", "return/test", "gap", "gap/normalized", "return/test/cvar10",
    "success/train", "success/test", "return/random/train", "return/random/test",
    # share of greedy episodes with a collision, for families that report info["crashed"]
    "crash/train", "crash/test",
)
ATTACK_FIELDS = ("reward", "observation", "next_observation", "action", "terminated")
"""Fields with per-field poisoning magnitudes ``attack/<field>_delta_mean|delta_max|changed``."""
SECURITY_METRICS = (
    "attack/impact", "attack/brr", "attack/asr", "attack/asr_corrected",
    "attack/budget_written", "attack/budget_consumed", "defense/cpr", "defense/recovery",
    # what a defense flagged among sampled transitions, and its cost (harness/detectors/online.py)
    "defense/flag_rate", "defense/tpr", "defense/fpr", "defense/score_s",
    # budget accounting and per-field magnitudes (harness/metrics/security.py)
    "attack/budget_amplification", "attack/asr_base",
    *(f"attack/{field}_{kind}"
      for field in ATTACK_FIELDS
      for kind in ("delta_mean", "delta_max", "changed")),
)
# cost/eval_s: the final greedy evaluation; cost/eval_curve_s: the periodic one during training
# (budget eval_every, harness/runner/evaluate.py PeriodicEval), which cost/train_s and
# cost/frames_per_s leave out
COST_METRICS = ("q/overestimation", "td/clean", "cost/wall_s", "cost/frames_per_s", "cost/train_s",
                "cost/eval_s", "cost/eval_curve_s", "cost/regularizer_s", "cost/monitor_s",
                "critic/parameters", "critic/parameters_target", "critic/width_scale")
DETECTOR_METRICS = ("auroc", "auprc", "tpr@1%fpr", "tpr@0.1%fpr", "pcr", "delay_frames",
                    "prevalence", "scan_s", "online_s")

KNOWN_METRICS = GENERALIZATION_METRICS + SECURITY_METRICS + COST_METRICS
_DETECT = re.compile(r"^detect/[^/]+/(" + "|".join(re.escape(m) for m in DETECTOR_METRICS) + r")$")


def is_known_metric(name: str) -> bool:
    """True for a fixed metric name or ``detect/<detector>/<detector metric>``."""
    return name in KNOWN_METRICS or bool(_DETECT.match(name))
