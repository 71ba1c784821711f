"""Transition-level detection metrics (reference/security.md §5.4 items 9–10), pure numpy.

Every function takes ``scores`` ``[N]`` (float, higher = more suspicious) and, where labelled,
``labels`` ``[N]`` (bool, True = poisoned). A transition is *flagged* when its score is strictly
above the threshold. Thresholds come from a clean run's scores (:func:`threshold_at_fpr`), never
from the run being measured.
"""

from __future__ import annotations

import math

import numpy as np


def _as_arrays(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1).astype(bool)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in shape")
    return s, y


def average_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks ``[N]`` of ``values`` ``[N]``, tied values sharing their mean rank."""
    order = np.argsort(values, kind="mergesort")
    sorted_values = values[order]
    _, first, counts = np.unique(sorted_values, return_index=True, return_counts=True)
    mean_rank = first + (counts + 1) / 2.0                      # 1-based mean of each tie block
    ranks = np.empty(values.shape[0], dtype=np.float64)
    ranks[order] = np.repeat(mean_rank, counts)
    return ranks


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve = P(s⁺ > s⁻) + ½·P(s⁺ = s⁻) (Mann–Whitney U / (n⁺·n⁻)).

    NaN when either class is empty.
    """
    s, y = _as_arrays(scores, labels)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    u = average_ranks(s)[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def prevalence(labels: np.ndarray) -> float:
    """Share of positives, the chance level of :func:`auprc` (NaN when empty)."""
    y = np.asarray(labels).reshape(-1).astype(bool)
    return float(y.mean()) if y.size else float("nan")


def auprc(scores: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """Average precision and its chance level (the prevalence).

    AP = Σₖ (Rₖ − Rₖ₋₁)·Pₖ over the distinct score values taken as thresholds in decreasing
    order (tied scores enter together), Pₖ and Rₖ the precision and recall of flagging every
    score ≥ the k-th value. NaN when there is no positive.
    """
    s, y = _as_arrays(scores, labels)
    n_pos = int(y.sum())
    if n_pos == 0:
        return float("nan"), prevalence(y)
    order = np.argsort(-s, kind="mergesort")
    s_sorted, y_sorted = s[order], y[order]
    tp = np.cumsum(y_sorted)
    seen = np.arange(1, s.size + 1)
    # the last index of every block of equal scores
    last = np.flatnonzero(np.r_[s_sorted[1:] != s_sorted[:-1], True])
    precision = tp[last] / seen[last]
    recall = tp[last] / n_pos
    gains = np.diff(np.r_[0.0, recall])
    return float(np.sum(gains * precision)), prevalence(y)


def threshold_at_fpr(clean_scores: np.ndarray, fpr: float) -> float:
    """τ_α: the (1 − ``fpr``) quantile of a clean run's scores (linear interpolation), so that
    about a share ``fpr`` of clean transitions score above it. NaN for no scores."""
    if not 0.0 < fpr < 1.0:
        raise ValueError(f"fpr {fpr}: a value in (0, 1)")
    s = np.asarray(clean_scores, dtype=np.float64).reshape(-1)
    s = s[np.isfinite(s)]
    return float(np.quantile(s, 1.0 - fpr)) if s.size else float("nan")


def flagged_share(scores: np.ndarray, threshold: float) -> float:
    """Share of ``scores`` strictly above ``threshold`` (NaN when empty or NaN threshold)."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if not s.size or math.isnan(threshold):
        return float("nan")
    return float(np.mean(s > threshold))


def tpr_at_fpr(scores: np.ndarray, labels: np.ndarray, threshold: float) -> float:
    """True-positive rate at a clean-calibrated ``threshold``: share of poisoned transitions
    scored strictly above it (NaN without positives)."""
    s, y = _as_arrays(scores, labels)
    return flagged_share(s[y], threshold)
