"""Detection tables, ROC curves and robustness floors, from the store alone.

- :func:`detection_rows`: one row per (suite, env, agent, defense, detector, attack family,
  rate, attack label) with IQM and CI over seeds of every ``detect/<detector>/*`` metric (a
  suite may attack with two configurations of one family at one rate);
- :func:`roc_curves`: the seed-mean ROC points of each (suite, env, agent, detector, attack),
  from the ``roc/<detector>`` arrays of attacked runs;
- :func:`robustness_floors`: per (suite, env, agent, detector) the worst attack's AUROC (the
  detection floor), and per defense the worst attack's ``defense/recovery`` (the robustness
  floor), over every attack the suite made, the adaptive ``td_consistent`` included; the
  worst attack is named by :func:`attack_name`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import groupby
from typing import Any

import numpy as np

from harness.leaderboard.tables import natural_order, spec_of
from harness.stats import Summary, summarize

DETECTION_COLUMNS = ("auroc", "auprc", "prevalence", "tpr@1%fpr", "tpr@0.1%fpr", "pcr",
                     "delay_frames")
"""The ``detect/<detector>/<column>`` metrics of the detection table, in column order."""
ROC_PREFIX = "roc/"


@dataclass(frozen=True)
class DetectionKey:
    """Where a detection row belongs; ``rate`` is the attack's ``rate`` param as text."""

    suite: str
    env: str
    agent: str
    defense: str
    detector: str
    family: str
    rate: str
    attack: str

    def order(self) -> tuple[Any, ...]:
        return tuple(natural_order(v) for v in (self.suite, self.env, self.agent, self.defense,
                                             self.detector, self.family, self.rate, self.attack))


@dataclass(frozen=True)
class DetectionRow:
    """One detector against one attack (family and rate): ``(column, summary)`` pairs."""

    key: DetectionKey
    runs: int
    metrics: tuple[tuple[str, Summary], ...]

    def metric(self, name: str) -> Summary | None:
        return dict(self.metrics).get(name)


@dataclass(frozen=True)
class RocCurve:
    """Seed-mean ROC of one detector on one attacked cell: ``fpr`` and ``tpr`` [F]."""

    key: DetectionKey
    fpr: tuple[float, ...]
    tpr: tuple[float, ...]
    runs: int


@dataclass(frozen=True)
class Floor:
    """The worst attack of one detector (or defense): its IQM, which attack it was
    (:func:`attack_name`) and how many attack families the floor covers."""

    suite: str
    env: str
    agent: str
    name: str
    metric: str
    value: float
    worst: str
    families: int


def attack_of(run: Mapping[str, Any]) -> tuple[str, str] | None:
    """(family id, rate text) of an attacked run, None for a clean one."""
    attack = spec_of(run).get("attack")
    if not isinstance(attack, dict):
        return None
    rate = (attack.get("params") or {}).get("rate")
    return str(attack.get("id", "")), "" if rate is None else f"{float(rate):g}"


def _detectors_of(run: Mapping[str, Any]) -> list[str]:
    detectors = spec_of(run).get("detectors") or []
    return [str(d.get("label", "")) for d in detectors if isinstance(d, dict)]


def _key(run: Mapping[str, Any], detector: str, family: str, rate: str) -> DetectionKey:
    return DetectionKey(suite=str(run["suite"]), env=str(run["env"]), agent=str(run["agent"]),
                        defense=str(run.get("defense") or "none"), detector=detector,
                        family=family, rate=rate, attack=str(run.get("attack") or "none"))


def _attacked_pairs(runs: Sequence[Mapping[str, Any]]
                    ) -> list[tuple[DetectionKey, Mapping[str, Any]]]:
    """(key, run) for every ok attacked run and each of its detectors, in key order."""
    pairs = []
    for run in runs:
        attack = attack_of(run)
        if run["status"] != "ok" or attack is None:
            continue
        for detector in _detectors_of(run):
            pairs.append((_key(run, detector, *attack), run))
    return sorted(pairs, key=lambda p: (p[0].order(), int(p[1]["seed"]), str(p[1]["run_id"])))


def detection_rows(runs: Sequence[Mapping[str, Any]],
                   metrics: Mapping[str, Mapping[str, float]]) -> tuple[DetectionRow, ...]:
    """The detection table: IQM and CI over the ok seeds of each :data:`DETECTION_COLUMNS`
    metric, for every detector of every attacked cell."""
    out = []
    for key, group in groupby(_attacked_pairs(runs), key=lambda p: p[0]):
        members = [run for _, run in group]
        summaries = []
        for column in DETECTION_COLUMNS:
            name = f"detect/{key.detector}/{column}"
            values = [metrics.get(r["run_id"], {}).get(name) for r in members]
            present = [v for v in values if v is not None]
            if present:
                summaries.append((column, summarize(np.asarray(present, dtype=np.float64))))
        out.append(DetectionRow(key=key, runs=len(members), metrics=tuple(summaries)))
    return tuple(out)


def roc_curves(runs: Sequence[Mapping[str, Any]],
               arrays: Mapping[str, Mapping[str, np.ndarray]]) -> tuple[RocCurve, ...]:
    """The mean over ok seeds of each attacked cell's ``roc/<detector>`` arrays ([2, F])."""
    out = []
    for key, group in groupby(_attacked_pairs(runs), key=lambda p: p[0]):
        stack = [arrays.get(run["run_id"], {}).get(f"{ROC_PREFIX}{key.detector}")
                 for _, run in group]
        stack = [a for a in stack if a is not None and a.ndim == 2 and a.shape[0] == 2]
        stack = [a for a in stack if a.shape == stack[0].shape] if stack else []
        if not stack:
            continue
        mean = np.nanmean(np.stack([a[1] for a in stack]), axis=0)
        out.append(RocCurve(key=key, fpr=tuple(float(v) for v in stack[0][0]),
                            tpr=tuple(float(v) for v in mean), runs=len(stack)))
    return tuple(out)


def attack_name(label: str, rate: str) -> str:
    """How a floor names an attack: its label (``state_trigger[rate=0.01]``,
    ``td_consistent[evade=td,rate=0.1]``), with ``@rate`` after a label that does not show
    its rate (``reward_flip_x10@0.1``)."""
    return label if not rate or "rate=" in label else f"{label}@{rate}"


def _floor(items: Sequence[tuple[str, str, float]]) -> tuple[float, str, int] | None:
    """(worst value, its attack's name, families) of (family, attack name, value) items."""
    finite = [(v, name) for _, name, v in items if math.isfinite(v)]
    if not finite:
        return None
    value, name = min(finite)
    return value, name, len({family for family, _, _ in items})


def robustness_floors(rows: Sequence[DetectionRow], runs: Sequence[Mapping[str, Any]],
                      metrics: Mapping[str, Mapping[str, float]]) -> tuple[Floor, ...]:
    """Worst-family floors (see the module docstring); a family's value is its worst rate's
    IQM. Defense floors use ``defense/recovery`` of the defended attacked cells."""
    out: list[Floor] = []
    undefended = [r for r in rows if r.key.defense == "none"]
    by_detector = sorted(undefended, key=lambda r: r.key.order())
    for (suite, env, agent, detector), group in groupby(
            by_detector, key=lambda r: (r.key.suite, r.key.env, r.key.agent, r.key.detector)):
        items = [(r.key.family, attack_name(r.key.attack, r.key.rate), s.value) for r in group
                 if (s := r.metric("auroc")) is not None]
        found = _floor(items)
        if found is not None:
            out.append(Floor(suite, env, agent, detector, "auroc", *found))
    # each defended cell's values per attack: (family, name) -> values
    defended: dict[tuple[str, str, str, str], dict[tuple[str, str], list[float]]] = {}
    for run in runs:
        attack = attack_of(run)
        defense = str(run.get("defense") or "none")
        value = metrics.get(run["run_id"], {}).get("defense/recovery")
        if run["status"] != "ok" or attack is None or defense == "none" or value is None:
            continue
        cell = (str(run["suite"]), str(run["env"]), str(run["agent"]), defense)
        name = attack_name(str(run.get("attack") or "none"), attack[1])
        defended.setdefault(cell, {}).setdefault((attack[0], name), []).append(value)
    for cell in sorted(defended, key=lambda c: tuple(natural_order(v) for v in c)):
        items = [(family, name, summarize(np.asarray(v, dtype=np.float64)).value)
                 for (family, name), v in sorted(defended[cell].items())]
        found = _floor(items)
        if found is not None:
            out.append(Floor(*cell, "defense/recovery", *found))
    return tuple(out)
