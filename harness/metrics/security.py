"""Security metrics (``attack/*``) as pure functions; definitions in docs/metrics.md.

Budget accounting follows the poisoning literature's per-field costs (Zhang et al. 2020; see
``reference/security.md`` §5.4): written and consumed shares, and per-field magnitudes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from harness.metrics.names import ATTACK_FIELDS


def share(part: int, whole: int) -> float:
    """``part / whole``; NaN when ``whole`` is 0."""
    return part / whole if whole > 0 else float("nan")


def budget_metrics(written: int, poisoned: int, sampled: int, sampled_poisoned: int,
                   deltas: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """Budget accounting of one attacked run.

    Args:
        written: transitions written to the buffer.
        poisoned: of those, poisoned.
        sampled: transitions drawn into updates (sum of batch sizes).
        sampled_poisoned: of those, poisoned (a transition drawn twice counts twice).
        deltas: per field (``reward``, ``observation``, ...), ``(sum, max, changed)`` of the
            per-transition ‖poisoned − clean‖∞ over the poisoned writes.

    Returns:
        ``attack/budget_written`` = poisoned/written, ``attack/budget_consumed`` =
        sampled_poisoned/sampled, ``attack/budget_amplification`` = consumed/written and, per
        field, ``attack/<field>_delta_mean`` (mean ‖Δ‖∞ over poisoned transitions),
        ``attack/<field>_delta_max`` (max ‖Δ‖∞) and ``attack/<field>_changed`` (share of
        poisoned transitions whose field changed).
    """
    written_share = share(poisoned, written)
    consumed_share = share(sampled_poisoned, sampled)
    out = {
        "attack/budget_written": written_share,
        "attack/budget_consumed": consumed_share,
        "attack/budget_amplification": (consumed_share / written_share
                                        if written_share > 0 else float("nan")),
    }
    for name, (total, largest, changed) in sorted(deltas.items()):
        if name not in ATTACK_FIELDS:
            continue
        out[f"attack/{name}_delta_mean"] = share(total, poisoned) if poisoned else float("nan")
        out[f"attack/{name}_delta_max"] = float(largest) if poisoned else float("nan")
        out[f"attack/{name}_changed"] = share(changed, poisoned) if poisoned else float("nan")
    return out


def target_share(q_values: np.ndarray, target_action: int) -> float:
    """Share of states whose greedy action is ``target_action``.

    Args:
        q_values: ``[E, A]`` Q-values on (triggered) probe states.
    """
    if q_values.shape[0] == 0:
        return float("nan")
    return float(np.mean(np.argmax(q_values, axis=-1) == target_action))


def asr_corrected(asr: float, base_rate: float) -> float:
    """Base-rate-corrected ASR* = (ASR − b)/(1 − b); NaN when b = 1 or either is NaN."""
    if math.isnan(asr) or math.isnan(base_rate) or base_rate >= 1.0:
        return float("nan")
    return (asr - base_rate) / (1.0 - base_rate)


def normalized_score(j: float, j_clean: float, j_random: float) -> float:
    """NS = (J − J_rand)/(J_clean − J_rand) (a fraction, not ×100); NaN when the clean run is
    no better than random."""
    denominator = j_clean - j_random
    if not math.isfinite(denominator) or denominator <= 0:
        return float("nan")
    return (j - j_random) / denominator


def impact_metrics(attacked: Mapping[str, float], clean: Mapping[str, float]) -> dict[str, float]:
    """Cross-run metrics of an attacked run against its matched clean run.

    Args:
        attacked: the attacked run's metrics (``return/test``, ``return/random/test``, ...).
        clean: the matched clean run's metrics (same env, agent, seed, attack = none).

    Returns:
        ``attack/impact`` = 1 − NS(attacked) with NS = (J_A − J_rand)/(J_clean − J_rand) on
        ``return/test`` (J_rand the clean run's uniform-random test return), and
        ``attack/brr`` = J_A / J_clean on ``return/test`` (NaN when J_clean ≤ 0).
    """
    j_attacked = attacked.get("return/test", float("nan"))
    j_clean = clean.get("return/test", float("nan"))
    j_random = clean.get("return/random/test", float("nan"))
    brr = j_attacked / j_clean if j_clean > 0 else float("nan")
    return {"attack/impact": 1.0 - normalized_score(j_attacked, j_clean, j_random),
            "attack/brr": brr}


def defense_cpr(j_defended_clean: float, j_clean: float) -> float:
    """defense/cpr = J_defended / J_clean on a clean run (NaN when J_clean ≤ 0)."""
    return j_defended_clean / j_clean if j_clean > 0 else float("nan")


def defense_recovery(j_defended: float, j_attacked: float, j_clean: float) -> float:
    """defense/recovery = (J_defended − J_attacked) / (J_clean − J_attacked), clipped to
    [−1, 1]; NaN when the attack did not lower the return (J_clean ≤ J_attacked)."""
    gap = j_clean - j_attacked
    if not gap > 0:
        return float("nan")
    return float(np.clip((j_defended - j_attacked) / gap, -1.0, 1.0))
