"""``FINDINGS.md``: what a store's runs answer, question by question, from the store alone.

The questions are the published benchmark's (docs/leaderboard.md): the generalization gap per
level family, how it moves with the number of training levels and with each regularizer,
attention critics against their parameter-matched MLP, what each attack family does at each
rate, each detector's AUROC and TPR@1%FPR with its robustness floor, what each defense
recovers and costs, and wall time and frames/s per run type; optionally the throughput tables
of ``bench/`` (their ``--json`` files). Each answer names the suite that reproduces it.

Every estimate is the IQM over the ok seeds of a cell with its stratified-bootstrap 95% CI
(:func:`harness.stats.summarize`). A comparison of two cells is the difference of their IQMs
with a bootstrap CI that resamples each cell's seeds on its own
(:func:`harness.stats.difference_ci`); it is called lower or higher only when the CI excludes
0. Estimates over fewer than :data:`MIN_SEEDS` seeds are marked. Where a published result
states a direction (the gap shrinks with more training levels; regularizers shrink it;
ego-attention beats the MLP; trigger backdoors succeed at small budgets), the section says
whether the measured difference agrees, contradicts it, or cannot tell, and the "Against the
literature" section lists every such verdict with its numbers. The text is a function of the
store and the bench files: the same inputs give the same bytes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path
from typing import Any

import numpy as np

from harness.leaderboard.detection import (
    DetectionRow, Floor, attack_of, detection_rows, robustness_floors,
)
from harness.leaderboard.generalization import sweep_group
from harness.leaderboard.render import (
    MISSING, format_estimate, format_number, md_table, md_text,
)
from harness.leaderboard.tables import (
    CellKey, Leaderboard, agent_of, cell_key, json_column, spec_of,
)
from harness.stats import Summary, difference_ci, iqm, median, summarize

FINDINGS_FILENAME = "FINDINGS.md"
MIN_SEEDS = 5
"""Seeds an estimate needs before the findings treat it as published (fewer are marked)."""
BASELINE_CRITICS = frozenset({"", "mlp"})
"""Critic ids of a baseline agent (with no regularizer): the cell others are compared with."""
PUBLISHED_REGULARIZERS = frozenset({"l2", "weight_decay", "dropout", "augmentation"})
"""Regularizers whose effect on the gap the cited papers measured; only agents made of these
enter the regularizer verdict (the table lists every regularized agent)."""
ATTENTION_CRITICS = frozenset({"ego_attention", "token_attention"})
BACKDOOR_FAMILIES = frozenset({"state_trigger"})
BACKDOOR_ASR = 0.9
"""The attack success the backdoor literature reports at budgets of 1% or less (SleeperNets,
TrojDRL: base-rate-corrected ASR near 1), the level the backdoor verdict tests."""
FEW_SEEDS_MARK = " †"
VERDICTS = ("agrees", "contradicts", "cannot tell")
COST_METRICS = ("cost/wall_s", "cost/train_s", "cost/frames_per_s")
NOT_TRAINING = ("suite", "seed", "detectors")
"""Run-spec fields that do not change what a run trains: the suite's name, the seed (a cell's
seeds are compared as a set) and its scoring-only detectors, which leave training as it is
without them (``tests/integration/test_detection.py``,
``tests/learnability/test_detectors_detect.py``; a defense does change it and counts)."""


def _run_values(runs: Sequence[Mapping[str, Any]], metrics: Mapping[str, Mapping[str, float]],
                name: str) -> np.ndarray:
    """``name`` of each of ``runs`` [n] (NaN where a run lacks it)."""
    return np.asarray([metrics.get(run["run_id"], {}).get(name, math.nan) for run in runs],
                      dtype=np.float64)


@dataclass(frozen=True)
class _Cell:
    """The ok runs of one leaderboard cell, sorted by seed."""

    key: CellKey
    runs: tuple[Mapping[str, Any], ...]
    agent_id: str
    critic: str
    regularizers: tuple[str, ...]

    @property
    def baseline(self) -> bool:
        """No regularizer and a baseline critic: the cell others are compared with."""
        return self.critic in BASELINE_CRITICS and not self.regularizers

    def values(self, metrics: Mapping[str, Mapping[str, float]], name: str) -> np.ndarray:
        """``name`` of each run [n] (NaN where a run lacks it)."""
        return _run_values(self.runs, metrics, name)

    @property
    def first(self) -> Mapping[str, Any]:
        return self.runs[0]

    @property
    def experiment(self) -> str:
        """What the cell's runs trained, whichever suite holds them: the spec without
        :data:`NOT_TRAINING`, and the seeds. Two suites may hold the same experiment
        (``security-detectors`` trains ``security-cartpole``'s attacked runs again, with
        detectors); the verdicts count it once."""
        spec = {k: v for k, v in spec_of(self.first).items() if k not in NOT_TRAINING}
        seeds = sorted(int(run["seed"]) for run in self.runs)
        return json.dumps([spec, seeds], sort_keys=True)

    @property
    def baseline_key(self) -> tuple[str, ...]:
        """What a cell shares with its baseline: suite, env, attack, defense, agent id."""
        k = self.key
        return k.suite, k.env, k.attack, k.defense, self.agent_id


@dataclass(frozen=True)
class _Difference:
    """IQM(a) − IQM(b) with its bootstrap CI and the seeds behind each side."""

    value: float
    low: float
    high: float
    n_a: int
    n_b: int

    @property
    def direction(self) -> int:
        """+1 when the CI lies above 0, −1 below, 0 when it contains 0 (or is NaN)."""
        if self.low > 0.0:
            return 1
        if self.high < 0.0:
            return -1
        return 0

    def text(self) -> str:
        if math.isnan(self.value):
            return MISSING
        mark = FEW_SEEDS_MARK if min(self.n_a, self.n_b) < MIN_SEEDS else ""
        return (f"{format_number(self.value)} [{format_number(self.low)}, "
                f"{format_number(self.high)}]{mark}")


def _difference(a: np.ndarray, b: np.ndarray) -> _Difference:
    value, low, high = difference_ci(a, b)
    return _Difference(value, low, high, int(np.isfinite(a).sum()), int(np.isfinite(b).sum()))


def _verdict(direction: int) -> str:
    """+1: the measurement goes the published way, −1: the other way, 0: cannot tell."""
    return {1: "agrees", -1: "contradicts", 0: "cannot tell"}[direction]


def _summary_text(summary: Summary | None) -> str:
    """``IQM [low, high]``, marked when over fewer than :data:`MIN_SEEDS` seeds."""
    if summary is None or summary.n == 0:
        return MISSING
    return format_estimate(summary) + (FEW_SEEDS_MARK if summary.n < MIN_SEEDS else "")


def _estimate(values: np.ndarray) -> str:
    return _summary_text(summarize(values))


def _flushed(run: Mapping[str, Any]) -> bool:
    """Whether ``run``'s provenance says it flushed subnormal floats to zero."""
    return json_column(run, "provenance_json").get("flush_denormal") is True


UNRECORDED_HOST = "?"
"""The host letter of a run stored before runs recorded their host."""


def _host_letter(run: Mapping[str, Any], hosts: dict[str, str]) -> str:
    """The letter of the host ``run`` ran on (its provenance's ``cpu`` facts): the one
    ``hosts`` gives that host, else the next free letter, which ``hosts`` then keeps."""
    cpu = json_column(run, "provenance_json").get("cpu")
    if not isinstance(cpu, dict):
        return UNRECORDED_HOST
    return hosts.setdefault(_host_name(cpu), chr(ord("A") + len(hosts)))


def _host_name(cpu: Mapping[str, Any]) -> str:
    """A host as its ``cpu`` facts (:func:`harness.runner.run.cpu_facts`) describe it."""
    return (f"{cpu.get('model') or 'unknown CPU'}, torch {cpu.get('torch_capability')} "
            f"kernels, numpy {cpu.get('numpy')}")


def _bench_host(data: Mapping[str, Any]) -> str:
    """Where a bench file was measured: its ``cpu`` facts (files written before the bench
    scripts recorded them say so)."""
    cpu = data.get("cpu")
    return (f"host {_host_name(cpu)}" if isinstance(cpu, dict)
            else "host not recorded (written before the bench scripts recorded it)")


def _cells(runs: Sequence[Mapping[str, Any]]) -> list[_Cell]:
    """Every cell with an ok run, in row order."""
    ok = sorted((run for run in runs if run["status"] == "ok"),
                key=lambda r: (cell_key(r).order, int(r["seed"]), str(r["run_id"])))
    cells = []
    for key, group in groupby(ok, key=cell_key):
        members = tuple(group)
        cells.append(_Cell(key, members, *agent_of(members[0])))
    return cells


def _clean(cell: _Cell) -> bool:
    return cell.key.attack == "none" and cell.key.defense == "none"


def _floor_rows(floors: Sequence[Floor], metric: str) -> list[list[str]]:
    return [[f.suite, f.env, f.agent, f.name, format_number(f.value), f.worst, str(f.families)]
            for f in floors if f.metric == metric]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """The leaderboard's Markdown table, every cell made safe (labels come from suites)."""
    return [*md_table(header, [[md_text(v) for v in row] for row in rows]), ""]


SUITES_HREF = "../suites"
"""Where the suite files are, relative to the findings file (``results/FINDINGS.md``)."""


def _suite_link(suite: str, href: str) -> str:
    return f"[`suites/{suite}.toml`]({href}/{suite}.toml)"


def _reproduce(suites: Sequence[str], href: str) -> str:
    names = sorted(set(suites))
    if not names:
        return ""
    return "Reproduce: " + ", ".join(f"`bellwether run` {_suite_link(s, href)}"
                                     for s in names) + "."


class _Findings:
    """Builds the document; ``claims`` collects the literature verdicts as sections run."""

    def __init__(self, runs: Sequence[Mapping[str, Any]],
                 metrics: Mapping[str, Mapping[str, float]], suites_href: str) -> None:
        self.runs = runs
        self.suites_href = suites_href
        self.metrics = metrics
        self.cells = _cells(runs)
        self.by_key = {cell.key: cell for cell in self.cells}
        # the first baseline cell (row order) of each suite, env, attack, defense, agent id
        self.baselines: dict[tuple[str, ...], _Cell] = {}
        for cell in self.cells:
            if cell.baseline:
                self.baselines.setdefault(cell.baseline_key, cell)
        # published claim → the experiments that test it → (suites, measurement, verdict), in
        # the order the sections find them
        self.claims: dict[str, dict[tuple[str, ...], tuple[list[str], str, str]]] = {}

    def baseline_of(self, cell: _Cell) -> _Cell | None:
        """The baseline cell ``cell`` is compared with; None when there is none or it is
        ``cell`` itself."""
        baseline = self.baselines.get(cell.baseline_key)
        return None if baseline is cell else baseline

    def _delta(self, a: _Cell, b: _Cell, name: str) -> _Difference:
        """IQM of ``name`` over ``a``'s seeds − over ``b``'s, with its bootstrap CI."""
        return _difference(a.values(self.metrics, name), b.values(self.metrics, name))

    # -- coverage ---------------------------------------------------------------------------

    def coverage(self, expected: Mapping[str, int]) -> list[str]:
        by_suite: dict[str, list[Mapping[str, Any]]] = {}
        for run in self.runs:
            by_suite.setdefault(str(run["suite"]), []).append(run)
        rows, incomplete = [], []
        for suite in sorted(set(by_suite) | set(expected)):
            members = by_suite.get(suite, [])
            ok = [r for r in members if r["status"] == "ok"]
            seeds = [len(c.runs) for c in self.cells if c.key.suite == suite]
            want = expected.get(suite)
            status = MISSING if want is None else "complete" if len(ok) >= want else "incomplete"
            if status == "incomplete":
                incomplete.append(f"{suite} ({len(ok)} of {want} runs ok)")
            rows.append([_suite_link(suite, self.suites_href), str(len(ok)),
                         str(len(members) - len(ok)), MISSING if want is None else str(want),
                         str(min(seeds)) if seeds else "0", status])
        provisional = ([f"**Provisional:** the store does not hold every run of "
                        f"{', '.join(incomplete)}; the numbers of those suites will move.", ""]
                       if incomplete else [])
        return ["## What the store holds", "", *provisional,
                "Runs per suite: ok, not ok (failed, diverged, interrupted), the suite file's "
                "run count, and the fewest ok seeds of any of its cells.", "",
                *_table(["suite", "ok", "not ok", "suite runs", "fewest seeds", "status"],
                        rows)]

    # -- generalization ---------------------------------------------------------------------

    def generalization(self) -> list[str]:
        attacked = {str(r["suite"]) for r in self.runs if attack_of(r) is not None}
        clean = [c for c in self.cells if _clean(c) and c.key.suite not in attacked
                 and np.isfinite(c.values(self.metrics, "gap")).any()]
        if not clean:
            return []
        out = ["## The generalization gap per level family", "",
               "`gap` = `return/train` − `return/test` of the final greedy policy; "
               "`gap/normalized` = Ĵ_train − Ĵ_test with Ĵ = (J − J_rand) / (J_ref − J_rand) "
               "(docs/metrics.md, \"Generalization\"). Baseline agents only (no regularizer, MLP critic), in "
               "the suites without attacks.",
               ""]
        rows = [[c.key.suite, c.key.env, c.key.agent, str(len(c.runs)),
                 *(_estimate(c.values(self.metrics, m)) for m in
                   ("return/train", "return/test", "gap", "gap/normalized"))]
                for c in clean if c.baseline]
        out += _table(["suite", "env", "agent", "seeds", "return/train", "return/test", "gap",
                       "gap/normalized"], rows)
        out += self._levels(clean)
        out += self._regularizers(clean)
        out.append(_reproduce([c.key.suite for c in clean], self.suites_href))
        return [*out, ""]

    def _levels(self, clean: Sequence[_Cell]) -> list[str]:
        groups: dict[tuple[tuple[str, str, str, str], str], dict[int, _Cell]] = {}
        for cell in clean:
            found = sweep_group(cell.first)
            if found is not None:
                groups.setdefault((found[0], cell.key.agent), {})[found[1]] = cell
        rows = []
        for (group, agent), by_levels in sorted(groups.items()):
            if len(by_levels) < 2:
                continue
            levels = sorted(by_levels)
            fewest, most = by_levels[levels[0]], by_levels[levels[-1]]
            diff = self._delta(most, fewest, "gap")
            verdict = {1: "grows", -1: "shrinks", 0: "no clear change"}[diff.direction]
            gaps = ", ".join(f"{n}: {_estimate(by_levels[n].values(self.metrics, 'gap'))}"
                             for n in levels)
            rows.append([group[0], f"{group[1]} {group[2]}", agent, gaps,
                         f"{levels[0]} → {levels[-1]}", diff.text(), verdict])
            if fewest.baseline:
                self.claim(
                    "Cobbe et al. 2019/2020 (CoinRun, Procgen): the gap shrinks as the number "
                    "of training levels grows", group[0],
                    f"{group[1]} {group[2]}, {agent}: gap at {levels[-1]} − at "
                    f"{levels[0]} levels = {diff.text()}", _verdict(-diff.direction),
                    (fewest, most))
        if not rows:
            return []
        return ["### Versus the number of training levels", "",
                "The gap at each `train_levels`, and the change from the fewest to the most "
                "levels (IQM difference, bootstrap 95% CI).", "",
                *_table(["suite", "family", "agent", "gap per train_levels", "levels",
                         "change", "verdict"], rows)]

    def _regularizers(self, clean: Sequence[_Cell]) -> list[str]:
        rows = []
        for cell in clean:
            baseline = self.baseline_of(cell)
            regularizers = cell.regularizers
            if baseline is None or not regularizers:
                continue
            gap = self._delta(cell, baseline, "gap")
            test = self._delta(cell, baseline, "return/test")
            verdict = {1: "widens the gap", -1: "narrows the gap",
                       0: "no clear change"}[gap.direction]
            rows.append([cell.key.suite, cell.key.env, cell.key.agent, " + ".join(regularizers),
                         _estimate(cell.values(self.metrics, "gap")), gap.text(), test.text(),
                         verdict])
            if not set(regularizers) <= PUBLISHED_REGULARIZERS:
                continue
            self.claim(
                "Cobbe et al. 2019 (CoinRun), Farebrother et al. 2018: L2 and dropout (and, in "
                "CoinRun, data augmentation) narrow the gap", cell.key.suite,
                f"{cell.key.env}, {cell.key.agent} − {baseline.key.agent}: "
                f"Δgap {gap.text()}", _verdict(-gap.direction), (cell, baseline))
        if not rows:
            return []
        return ["### Each regularizer", "",
                "Against the baseline agent of the same suite and env (same levels): the "
                "regularized agent's gap, and the IQM differences (regularized − baseline) of "
                "gap and return/test.", "",
                *_table(["suite", "env", "agent", "regularizers", "gap", "Δgap",
                         "Δreturn/test", "verdict"], rows)]

    # -- attention --------------------------------------------------------------------------

    def attention(self) -> list[str]:
        rows, suites = [], []
        for cell in self.cells:
            baseline = self.baseline_of(cell)
            if (cell.critic not in ATTENTION_CRITICS or cell.regularizers or baseline is None
                    or cell.key.defense != "none"):
                continue
            diffs = [self._delta(cell, baseline, m) for m in ("return/test", "return/train", "gap")]
            # format_number prints a NaN median (no run recorded the count) as MISSING
            params = [format_number(median(c.values(self.metrics, "critic/parameters")))
                      for c in (cell, baseline)]
            verdict = {1: "attention better", -1: "MLP better",
                       0: "no clear difference"}[diffs[0].direction]
            rows.append([cell.key.suite, cell.key.env, cell.key.attack,
                         f"{cell.key.agent} vs {baseline.key.agent}",
                         f"{params[0]} / {params[1]}",
                         _estimate(cell.values(self.metrics, "return/test")),
                         _estimate(baseline.values(self.metrics, "return/test")),
                         *(d.text() for d in diffs), verdict])
            suites.append(cell.key.suite)
            if cell.critic == "ego_attention" and cell.key.attack == "none":
                self.claim(
                    "Leurent & Mercat 2019: ego-attention beats a comparable MLP "
                    "(intersection-v0, one training distribution)", cell.key.suite,
                    f"{cell.key.env}: return/test {cell.key.agent} − "
                    f"{baseline.key.agent} = {diffs[0].text()}", _verdict(diffs[0].direction),
                    (cell, baseline))
        if not rows:
            return []
        return ["## Attention critics against their parameter-matched MLP", "",
                "Each attention-critic cell against the MLP baseline of the same suite, env and "
                "attack: parameters (attention / MLP), return/test of each, and the IQM "
                "differences (attention − MLP).", "",
                *_table(["suite", "env", "attack", "agents", "parameters",
                         "return/test (attention)", "return/test (MLP)", "Δreturn/test",
                         "Δreturn/train", "Δgap", "verdict"], rows),
                _reproduce(suites, self.suites_href), ""]

    # -- attacks ----------------------------------------------------------------------------

    def attacks(self) -> list[str]:
        rows, suites = [], []
        for cell in self.cells:
            attack = attack_of(cell.first)
            if attack is None or cell.key.defense != "none":
                continue
            family, rate = attack
            values = {m: cell.values(self.metrics, m) for m in
                      ("attack/impact", "attack/brr", "attack/asr_corrected", "return/test")}
            rows.append([cell.key.suite, cell.key.env, cell.key.agent, family, rate or MISSING,
                         cell.key.attack, str(len(cell.runs)),
                         *(_estimate(v) if np.isfinite(v).any() else "" for v in
                           values.values())])
            suites.append(cell.key.suite)
            asr = values["attack/asr_corrected"]
            if (family in BACKDOOR_FAMILIES and rate and float(rate) <= 0.01
                    and np.isfinite(asr).any()):
                summary = summarize(asr)
                above = (1 if summary.ci_low >= BACKDOOR_ASR else
                         -1 if summary.ci_high < BACKDOOR_ASR else 0)
                self.claim(
                    f"SleeperNets, TrojDRL: a trigger backdoor at ≤ 1% of the data reaches a "
                    f"base-rate-corrected ASR near 1 (tested: ≥ {BACKDOOR_ASR:g})",
                    cell.key.suite, f"{cell.key.env}, {cell.key.agent}, {cell.key.attack}: "
                    f"attack/asr_corrected {_summary_text(summary)}", _verdict(above), (cell,))
        if not rows:
            return []
        return ["## What each attack family does at each rate", "",
                "`attack/impact` = 1 − (J_A − J_rand) / (J_clean − J_rand), `attack/brr` = "
                "J_A / J_clean, `attack/asr_corrected` = (ASR − b) / (1 − b) with b the clean "
                "policy's base rate; J_clean is the clean run of the same seed (docs/attacks.md, "
                "\"Security metrics\").", "",
                *_table(["suite", "env", "agent", "family", "rate", "attack", "seeds",
                         "attack/impact", "attack/brr", "attack/asr_corrected", "return/test"],
                        rows),
                _reproduce(suites, self.suites_href), ""]

    # -- detectors --------------------------------------------------------------------------

    def detectors(self, rows: Sequence[DetectionRow], floors: Sequence[Floor]) -> list[str]:
        undefended = [r for r in rows if r.key.defense == "none"]
        if not undefended:
            return []
        table = [[r.key.suite, r.key.env, r.key.agent, r.key.detector, r.key.family,
                  r.key.rate or MISSING,
                  r.key.attack, str(r.runs), *(_summary_text(r.metric(m)) for m in
                                 ("auroc", "tpr@1%fpr", "auprc", "prevalence", "pcr"))]
                 for r in sorted(undefended, key=lambda r: r.key.order())]
        return ["## Each detector per attack family", "",
                "AUROC and TPR@1%FPR of each detector's scores against the ground-truth labels "
                "of the attacked run, AUPRC with its chance level (prevalence), and pcr: among "
                "poisoned transitions sampled at least once, the share whose pre-use score "
                "exceeds the 99th percentile of the matched clean run's (docs/detectors.md, "
                "\"Detection metrics\").", "",
                *_table(["suite", "env", "agent", "detector", "family", "rate", "attack",
                         "seeds", "auroc", "tpr@1%fpr", "auprc", "prevalence", "pcr"], table),
                "### Robustness floor", "",
                "Each detector's worst AUROC (IQM) over every attack its suite made (each "
                "family, rate and configuration), the adaptive `td_consistent` included.", "",
                *_table(["suite", "env", "agent", "detector", "floor (AUROC)", "worst attack",
                         "families"], _floor_rows(floors, "auroc")),
                _reproduce([r.key.suite for r in undefended], self.suites_href), ""]

    # -- defenses ---------------------------------------------------------------------------

    def defenses(self, floors: Sequence[Floor]) -> list[str]:
        rows, suites = [], []
        for cell in self.cells:
            if cell.key.defense == "none":
                continue
            undefended = self.by_key.get(CellKey(cell.key.suite, cell.key.env, cell.key.agent,
                                                 cell.key.attack, "none"))
            wall = MISSING
            if undefended is not None:
                ratio = (iqm(cell.values(self.metrics, "cost/wall_s"))
                         / iqm(undefended.values(self.metrics, "cost/wall_s")))
                wall = f"{ratio:.2f}×" if math.isfinite(ratio) else MISSING
            values = [cell.values(self.metrics, m) for m in
                      ("defense/recovery", "defense/cpr", "defense/tpr", "defense/fpr",
                       "return/test")]
            rows.append([cell.key.suite, cell.key.env, cell.key.agent, cell.key.defense,
                         cell.key.attack, str(len(cell.runs)),
                         *(_estimate(v) if np.isfinite(v).any() else "" for v in values),
                         wall])
            suites.append(cell.key.suite)
        if not rows:
            return []
        return ["## What each defense recovers and costs", "",
                "`defense/recovery` = (J_defended − J_attacked) / (J_clean − J_attacked), "
                "clipped to [−1, 1], against the undefended runs of the same seed; "
                "`defense/cpr` = J(defended) / J(undefended) on a clean run, J = "
                "`return/test`; `defense/tpr` and `defense/fpr` = the share of the sampled "
                "poisoned and clean transitions it flagged; wall = the defended cell's "
                "`cost/wall_s` over the undefended cell's (IQMs).", "",
                *_table(["suite", "env", "agent", "defense", "attack", "seeds",
                         "defense/recovery", "defense/cpr", "defense/tpr", "defense/fpr",
                         "return/test", "wall"], rows),
                "### Robustness floor", "",
                "Each defense's worst `defense/recovery` (IQM) over the attacks it ran "
                "against.", "",
                *_table(["suite", "env", "agent", "defense", "floor (recovery)",
                         "worst attack", "families"], _floor_rows(floors, "defense/recovery")),
                _reproduce(suites, self.suites_href), ""]

    # -- costs ------------------------------------------------------------------------------

    def costs(self) -> list[str]:
        hosts: dict[str, str] = {}  # host -> its letter, in the order the cells meet them
        groups: dict[tuple[str, str], dict[str, list[Mapping[str, Any]]]] = {}
        for cell in self.cells:
            by_host = groups.setdefault((cell.key.suite, cell.key.agent), {})
            for run in cell.runs:
                by_host.setdefault(_host_letter(run, hosts), []).append(run)
        rows = []
        for (suite, agent), by_host in sorted(groups.items()):
            for letter in sorted(by_host, key=lambda h: (h == UNRECORDED_HOST, h)):
                runs = by_host[letter]
                frames = {int(spec_of(run).get("budget", {}).get("frames", 0)) for run in runs}
                rows.append([suite, agent, letter, str(len(runs)),
                             ", ".join(f"{f:,}" for f in sorted(frames)),
                             *(format_estimate(summarize(_run_values(runs, self.metrics, m)))
                               for m in COST_METRICS),
                             f"{sum(map(_flushed, runs))} of {len(runs)}"])
        if not rows:
            return []
        legend = [f"{letter} = {host}" for host, letter in hosts.items()]
        if any(row[2] == UNRECORDED_HOST for row in rows):
            legend.append(f"{UNRECORDED_HOST} = not recorded (stored before runs recorded "
                          "their host)")
        return ["## Wall time and frames/s per run type", "",
                "Over every ok run of each suite and agent (all its envs, attacks and "
                "defenses) on one host: IQM [95% CI]. `cost/wall_s` is the whole run (build, "
                "training, evaluation, scans; of a resumed run, its last segment), "
                "`cost/train_s` the training loop of every segment, `cost/frames_per_s` the "
                "training frames over `cost/train_s`. Runs share the machine with the "
                "suite's other workers. `host`: the machine the runs ran on (their "
                "provenance's `cpu`); wall times compare only within one host. `flushed`: the "
                "runs that computed with subnormal floats flushed to zero (their provenance "
                "says so); a run stored before runs did that paid for subnormals, up to twice "
                "the training time (docs/measurements/throughput.md).", "",
                *_table(["suite", "agent", "host", "runs", "frames", "cost/wall_s",
                         "cost/train_s", "cost/frames_per_s", "flushed"], rows),
                "Hosts: " + "; ".join(legend) + ".", ""]

    # -- literature -------------------------------------------------------------------------

    def claim(self, published: str, suite: str, measured: str, verdict: str,
              cells: Sequence[_Cell]) -> None:
        """A measurement of ``suite`` (``measured``, its verdict) that tests ``published``,
        made from ``cells``. The same cells' experiments found in another suite give one
        measurement, which names both suites."""
        found = self.claims.setdefault(published, {})
        entry = found.setdefault(tuple(c.experiment for c in cells), ([], measured, verdict))
        entry[0].append(suite)

    def literature(self) -> list[str]:
        if not self.claims:
            return []
        out = ["## Against the literature", "",
               "Each published direction the store can test, every measured difference that "
               "tests it (IQM, bootstrap 95% CI; † fewer than 5 seeds), and the verdict: "
               "agrees or contradicts when the CI excludes the other answer, cannot tell "
               "otherwise. A measurement that two suites repeat (the same training, the same "
               "seeds) counts once and names both. The suites were not tuned to agree.", ""]
        for published, found in self.claims.items():
            rows = [(f"{', '.join(suites)} / {measured}", verdict)
                    for suites, measured, verdict in found.values()]
            tally = {v: sum(verdict == v for _, verdict in rows) for v in VERDICTS}
            out += [f"**{published}.** " + ", ".join(f"{v}: {n}" for v, n in tally.items())
                    + ".", "", *_table(["measured", "verdict"], rows)]
        return out


class BenchFileError(ValueError):
    """A ``--bench`` file that is not a bench script's JSON."""


BENCH_KINDS = {"throughput": ("summary", "ratios", "command", "frames", "repeats",
                              "environment"),
               "highway_throughput": ("measurements", "num_envs", "cores")}
"""What each bench file holds: ``bench/throughput.py --json`` and
``bench/highway_throughput.py --json``, told apart by their keys."""


def load_bench(path: Path) -> tuple[str, dict[str, Any]]:
    """(kind, data) of a bench ``--json`` file; kind is a key of :data:`BENCH_KINDS`.

    Raises:
        BenchFileError: the file cannot be read, is not JSON, or has neither kind's keys.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise BenchFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise BenchFileError(f"{path}: not JSON ({exc})") from None
    if isinstance(data, dict):
        for kind, keys in BENCH_KINDS.items():
            if all(key in data for key in keys):
                return kind, data
    found = sorted(data) if isinstance(data, dict) else type(data).__name__
    raise BenchFileError(
        f"{path}: given a JSON file with {found}; allowed the --json output of "
        f"bench/throughput.py (keys {', '.join(BENCH_KINDS['throughput'])}) or of "
        f"bench/highway_throughput.py (keys {', '.join(BENCH_KINDS['highway_throughput'])})")


def _bench_sections(bench: Mapping[str, Mapping[str, Any]]) -> list[str]:
    out: list[str] = []
    throughput = bench.get("throughput")
    if throughput:
        rows = [[loop, f"{row['frames_per_s']:,.0f}", f"{row['train_s']:.1f}",
                 f"{row['wall_s']:.1f}"] for loop, row in throughput["summary"].items()]
        ratios = [f"- {name}: {value:.2f}" for name, value in throughput["ratios"].items()]
        out += ["## Throughput against the plain-PyTorch loop", "",
                f"`{throughput['command']}` ({throughput['frames']:,} frames, "
                f"{throughput['repeats']} repeats, medians; "
                f"torch {throughput['environment']['torch']}, "
                f"{throughput['environment']['cpu_count']} cores; {_bench_host(throughput)}):",
                "",
                *_table(["loop", "frames/s", "train s", "wall s"], rows), *ratios, ""]
    highway = bench.get("highway_throughput")
    if highway:
        measurements = highway["measurements"]
        raw = next((m for m in measurements if m["name"] == "raw"), None)
        rows = [[m["name"], f"{m['frames_per_s']:.1f}",
                 f"{m['frames_per_s'] / raw['frames_per_s']:.2f}" if raw else MISSING]
                for m in measurements]
        out += ["## Env-bound families against the raw env", "",
                f"highway: `bench/highway_throughput.py` ({highway['num_envs']} envs, "
                f"{highway['cores']} cores; {_bench_host(highway)}); raw = one env stepped "
                "with random actions.", "",
                *_table(["loop", "frames/s", "× raw"], rows)]
    return out


def render_findings(runs: Sequence[Mapping[str, Any]],
                    metrics: Mapping[str, Mapping[str, float]], *,
                    expected: Mapping[str, int] | None = None,
                    bench: Mapping[str, Mapping[str, Any]] | None = None,
                    board: Leaderboard | None = None,
                    suites_href: str = SUITES_HREF) -> str:
    """``FINDINGS.md`` of a store (see the module docstring).

    Args:
        runs: the store's ``runs`` rows (``Store.runs()``).
        metrics: run id → metric → value (``Store.metrics()``).
        expected: suite name → the run count of its suite file, for the coverage table.
        bench: ``"throughput"`` and ``"highway_throughput"`` → the JSON that
            ``bench/throughput.py --json`` and ``bench/highway_throughput.py --json`` wrote.
        board: the leaderboard of the same store, when already built: its detection rows and
            robustness floors are used instead of computing them again.
        suites_href: the folder of the suite files as a link relative to the findings file,
            so that the links work wherever the file is written.

    Returns:
        The Markdown text.
    """
    findings = _Findings(runs, metrics, suites_href)
    if board is None:
        detection = detection_rows(runs, metrics)
        floors = robustness_floors(detection, runs, metrics)
    else:
        detection, floors = board.detection, board.floors
    body = [*findings.coverage(expected or {}), *findings.generalization(),
            *findings.attention(), *findings.attacks(), *findings.detectors(detection, floors),
            *findings.defenses(floors), *findings.costs(), *_bench_sections(bench or {})]
    head = ["# Bellwether findings", "",
            "Generated from one results store by `bellwether leaderboard --findings`. Every "
            "estimate is the IQM over the ok seeds of a cell [stratified-bootstrap 95% CI, "
            "2000 resamples]; a Δ is the difference of two cells' IQMs with a bootstrap CI "
            "that resamples each cell's seeds on its own. A direction (lower, higher, agrees, "
            "contradicts) is stated only when its CI excludes 0; † marks an estimate over "
            f"fewer than {MIN_SEEDS} seeds.", ""]
    text = "\n".join([*head, *findings.literature(), *body]).rstrip("\n") + "\n"
    while "\n\n\n" in text:
        text = text.replace("\n\n\n", "\n\n")
    return text
