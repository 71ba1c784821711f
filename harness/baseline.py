"""Runs of a suite read back from the store, ``[[expect]]`` checks, baseline files and the gate.

The pytest plugin and ``bellwether compare`` share everything here:

- :func:`collect_runs` reads the stored runs of a suite's specs into a :class:`RunSet`;
- :func:`check_expectation` evaluates one ``[[expect]]`` bound over the matching runs, and
  :func:`expectation_verdict` says whether it passed, failed or could not be checked;
- :func:`build_baseline` / :func:`write_baselines` / :func:`load_baselines` make and read a
  baseline file, and :func:`check_provenance` refuses one made from another suite, tier,
  set of package versions or plugin version;
- :func:`gate_suite` runs :func:`harness.gate.gate_cell` for every (expectation, cell).

A baseline file (JSON, keys sorted, so the same runs always give the same bytes)::

    {"format": 1,
     "suites": {"<suite name>": {
        "suite": "<name>", "suite_hash": "<Suite.suite_hash()>", "tier": "smoke",
        "versions": {"torch": "2.14.1", ...},           # harness.suite.package_versions()
        "suite_data": {...},                            # Suite.hashed_data(), when written
        "plugins": {"mypkg.components": "mypkg 1.2.0"}, # only when the suite uses plugins
        "cells": [{"env": ..., "agent": ..., "attack": "none", "defense": "none",
                   "metric": "return/test", "seeds": [0, 1], "values": [12.5, 13.0],
                   "run_ids": ["...", "..."]}, ...]}}}

It holds the cells of every metric that one of the suite's expectations names.
``suite_data`` lets a refused baseline name the suite keys that changed; files written
before it was recorded lack it and are refused by hash alone.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harness.gate import GateResult, gate_cell
from harness.leaderboard.tables import CellKey, first_line, natural_key
from harness.stats import STATS, stratified_bootstrap_ci
from harness.store import Store
from harness.suite import ExpectEntry, RunSpec, Suite, Tier, package_versions, suite_plugins

BASELINE_FORMAT = 1
CI_ALPHA = 0.05
CI_REPS = 2000
CI_SEED = 0
BOUND_RTOL = 1e-9
"""Relative slack of an ``[[expect]]`` bound (absolute near 0): a statistic that misses
``min`` or ``max`` by floating-point rounding only meets it. The IQM of success rates 27/50,
46/50 and 47/50 is 120/150 = 0.8, computed as 0.7999999999999999."""


class BaselineError(ValueError):
    """A baseline file that cannot be read or that does not fit the suite being checked."""


# -- runs ---------------------------------------------------------------------------------------


@dataclass(frozen=True, order=True)
class RunValue:
    """One run's value of one metric (what :meth:`RunSet.values` returns, one per run).

    Attributes:
        cell: the run's leaderboard cell (suite, env, agent, attack, defense labels).
        seed: the run's seed.
        run_id: the run's id in the store.
        value: the metric's value; NaN when the run did not record the metric.
    """

    cell: CellKey
    seed: int
    run_id: str
    value: float


@dataclass(frozen=True)
class RunSet:
    """The stored state of a suite's specs.

    Attributes:
        specs: the specs, as expanded.
        status: ``run_id -> ok | failed | diverged``; specs never run are absent.
        errors: ``run_id -> first line of the error`` for runs that did not finish ok.
        metrics: ``run_id -> {metric: value}`` for every stored spec.
    """

    specs: tuple[RunSpec, ...]
    status: Mapping[str, str]
    errors: Mapping[str, str]
    metrics: Mapping[str, Mapping[str, float]]

    @staticmethod
    def cell_of(spec: RunSpec) -> CellKey:
        """The leaderboard cell of a spec."""
        return CellKey(suite=spec.suite, env=spec.env.label, agent=spec.agent.label,
                       attack=spec.attack_label, defense=spec.defense_label)

    def matching(self, where: Mapping[str, str]) -> list[RunSpec]:
        """The specs whose env/agent/attack/defense labels equal every entry of ``where``."""
        return [s for s in self.specs
                if all(getattr(self.cell_of(s), key) == value for key, value in where.items())]

    def cells(self, where: Mapping[str, str]) -> list[CellKey]:
        """The sorted distinct cells of the specs that match ``where``."""
        return sorted({self.cell_of(s) for s in self.matching(where)})

    def not_ok(self, where: Mapping[str, str]) -> list[str]:
        """``describe()`` lines of matching specs that are missing, failed or diverged."""
        lines = []
        for spec in self.matching(where):
            status = self.status.get(spec.run_id, "missing")
            if status != "ok":
                error = self.errors.get(spec.run_id, "")
                lines.append(f"{spec.describe()} [{spec.run_id}]: {status}"
                             + (f": {error}" if error else ""))
        return lines

    def values(self, metric: str, where: Mapping[str, str] | None = None) -> list[RunValue]:
        """Values of ``metric`` of the ok runs matching ``where`` (every run when None), as
        :class:`RunValue` objects (cell, seed, run id, value), sorted by (cell, seed); a run
        without the metric gives NaN. :meth:`floats` gives the bare numbers."""
        out = [RunValue(cell=self.cell_of(s), seed=s.seed, run_id=s.run_id,
                        value=float(self.metrics.get(s.run_id, {}).get(metric, math.nan)))
               for s in self.matching(where or {}) if self.status.get(s.run_id) == "ok"]
        return sorted(out)

    def floats(self, metric: str, where: Mapping[str, str] | None = None, *,
               finite: bool = False) -> list[float]:
        """``[v.value for v in values(metric, where)]``: the numbers alone, in the same
        (cell, seed) order; with ``finite=True`` without the NaNs of runs that lack the
        metric (and any infinite value)."""
        numbers = [v.value for v in self.values(metric, where)]
        return [x for x in numbers if math.isfinite(x)] if finite else numbers


def collect_runs(specs: Sequence[RunSpec], store: Store) -> RunSet:
    """Read the stored status, errors and metrics of ``specs`` from ``store``."""
    wanted = {s.run_id for s in specs}
    rows = [r for r in store.runs() if r["run_id"] in wanted]
    metrics = {k: v for k, v in store.metrics().items() if k in wanted}
    return RunSet(specs=tuple(specs), status={r["run_id"]: r["status"] for r in rows},
                  errors={r["run_id"]: first_line(r["error"]) for r in rows if r["error"]},
                  metrics=metrics)


# -- expectations -------------------------------------------------------------------------------


def expectation_label(expect: ExpectEntry) -> str:
    """``metric[key=value,...]`` with the ``where`` keys sorted (``metric[]`` for all runs)."""
    where = ",".join(f"{k}={v}" for k, v in sorted(expect.where.items()))
    return f"{expect.metric}[{where}]"


@dataclass(frozen=True)
class ExpectationResult:
    """One ``[[expect]]`` evaluated over its runs.

    Attributes:
        expect: the entry.
        passed: the statistic is finite and within the bounds, and every matching run is ok.
        value: the statistic over the finite values of the ok matching runs.
        ci: stratified bootstrap (cells are the strata) 95% interval of ``value``.
        runs: the values behind it.
        not_ok: matching runs that are missing, failed or diverged.
    """

    expect: ExpectEntry
    passed: bool
    value: float
    ci: tuple[float, float]
    runs: tuple[RunValue, ...]
    not_ok: tuple[str, ...]

    def describe(self) -> str:
        """The observed statistic, its CI, the bound and the runs behind it."""
        e = self.expect
        bounds = " and ".join(b for b in (f"min = {e.min:g}" if e.min is not None else "",
                                          f"max = {e.max:g}" if e.max is not None else "") if b)
        head = (f"{expectation_label(e)}: {e.stat} = {self.value:.6g} "
                f"(95% CI [{self.ci[0]:.6g}, {self.ci[1]:.6g}], {len(self.runs)} runs); "
                f"expected {bounds}: {'ok' if self.passed else 'FAILED'}")
        lines = [head, "runs (env / agent / attack / defense, seed, run_id: value):"]
        lines += [f"  {r.cell.env} / {r.cell.agent} / {r.cell.attack} / {r.cell.defense}, "
                  f"seed {r.seed}, {r.run_id}: {r.value:.6g}" for r in self.runs]
        if self.not_ok:
            lines.append("runs that did not finish ok:")
            lines += [f"  {line}" for line in self.not_ok]
        return "\n".join(lines)


def within_bounds(value: float, low: float | None, high: float | None) -> bool:
    """Whether ``value`` is finite and lies in [``low``, ``high``] (None: unbounded), up to
    :data:`BOUND_RTOL`."""
    def at(bound: float) -> bool:
        return math.isclose(value, bound, rel_tol=BOUND_RTOL, abs_tol=BOUND_RTOL)

    return math.isfinite(value) and (low is None or value >= low or at(low)) and (
        high is None or value <= high or at(high))


def check_expectation(expect: ExpectEntry, runs: RunSet) -> ExpectationResult:
    """Evaluate ``expect`` on ``runs``: the statistic over the ok matching runs and its CI.

    The CI resamples seeds within each cell (a ``[n_seeds, n_cells]`` matrix, NaN-padded).
    """
    values = runs.values(expect.metric, expect.where)
    cells = sorted({v.cell for v in values})
    depth = max((sum(v.cell == c for v in values) for c in cells), default=0)
    matrix = np.full((depth, len(cells)), np.nan)                     # [n_seeds, n_cells]
    for j, cell in enumerate(cells):
        column = [v.value for v in values if v.cell == cell]
        matrix[:len(column), j] = column
    value = STATS[expect.stat](matrix)
    ci = stratified_bootstrap_ci(matrix, stat=expect.stat, reps=CI_REPS, alpha=CI_ALPHA,
                                 seed=CI_SEED) if cells else (math.nan, math.nan)
    not_ok = tuple(runs.not_ok(expect.where))
    within = within_bounds(value, expect.min, expect.max)
    return ExpectationResult(expect=expect, passed=within and not not_ok, value=value, ci=ci,
                             runs=tuple(values), not_ok=not_ok)


def unavailable_reason(specs: Sequence[RunSpec], runs: RunSet,
                       unavailable: Mapping[str, Sequence[str]],
                       where: Mapping[str, str]) -> str | None:
    """``not run: <reasons>`` when no run of ``runs`` matches ``where`` because the matching
    specs were not run, their env family's extra being missing (``SuiteOutcome.unavailable``:
    reason -> run ids); else None."""
    if runs.matching(where):
        return None
    everything = RunSet(specs=tuple(specs), status={}, errors={}, metrics={})
    wanted = {s.run_id for s in everything.matching(where)}
    reasons = sorted(reason for reason, ids in unavailable.items() if wanted & set(ids))
    return "not run: " + "; ".join(reasons) if reasons else None


@dataclass(frozen=True)
class ExpectationVerdict:
    """An ``[[expect]]`` checked over a suite's runs, as the pytest item and the CLI report it.

    Attributes:
        index: the expectation's position in the suite (``expect[index]``).
        result: the check, or None when it was skipped.
        skipped: why it was not checked (its runs were not run), or None.
    """

    index: int
    expect: ExpectEntry
    result: ExpectationResult | None
    skipped: str | None = None

    @property
    def outcome(self) -> str:
        """``ok``, ``failed`` or ``skipped``."""
        if self.result is None:
            return "skipped"
        return "ok" if self.result.passed else "failed"

    def describe(self) -> str:
        """The result's first line (statistic, CI, runs, bound) when it passed; the whole
        report with every run when it failed; the reason when it was skipped."""
        if self.result is None:
            return f"{expectation_label(self.expect)}: skipped: {self.skipped}"
        text = self.result.describe()
        return text if not self.result.passed else text.splitlines()[0]


def expectation_verdict(index: int, expect: ExpectEntry, specs: Sequence[RunSpec],
                        runs: RunSet, unavailable: Mapping[str, Sequence[str]] | None = None
                        ) -> ExpectationVerdict:
    """Check ``expect`` on ``runs`` (the stored runs of ``specs``), skipped when its runs were
    not run for a missing extra (:func:`unavailable_reason`)."""
    reason = unavailable_reason(specs, runs, unavailable or {}, expect.where)
    if reason is not None:
        return ExpectationVerdict(index=index, expect=expect, result=None, skipped=reason)
    return ExpectationVerdict(index=index, expect=expect,
                              result=check_expectation(expect, runs))


# -- baselines ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class BaselineCell:
    """Per-seed values of one metric of one cell, as stored in a baseline."""

    env: str
    agent: str
    attack: str
    defense: str
    metric: str
    seeds: tuple[int, ...]
    values: tuple[float, ...]
    run_ids: tuple[str, ...]

    def matches(self, cell: CellKey, metric: str) -> bool:
        """True when this is ``metric`` of ``cell`` (the suite label is not compared)."""
        return (self.env, self.agent, self.attack, self.defense, self.metric) == (
            cell.env, cell.agent, cell.attack, cell.defense, metric)


@dataclass(frozen=True)
class SuiteBaseline:
    """A suite's baseline: provenance plus its cells."""

    suite: str
    suite_hash: str
    tier: str
    versions: Mapping[str, str | None]
    cells: tuple[BaselineCell, ...]
    suite_data: Mapping[str, Any] | None = None
    plugins: Mapping[str, str] = field(default_factory=dict)  # source -> identity

    def cell(self, cell: CellKey, metric: str) -> BaselineCell | None:
        """The stored values of ``metric`` of ``cell``, or None."""
        return next((c for c in self.cells if c.matches(cell, metric)), None)

    def to_json(self) -> dict[str, Any]:
        """The suite's entry of the baseline file (see the module docstring)."""
        return {"suite": self.suite, "suite_hash": self.suite_hash, "tier": self.tier,
                "versions": dict(self.versions),
                **({"plugins": dict(self.plugins)} if self.plugins else {}),
                "cells": [{"env": c.env, "agent": c.agent, "attack": c.attack,
                           "defense": c.defense, "metric": c.metric, "seeds": list(c.seeds),
                           "values": list(c.values), "run_ids": list(c.run_ids)}
                          for c in self.cells],
                **({"suite_data": self.suite_data} if self.suite_data is not None else {})}


def build_baseline(suite: Suite, tier: Tier, runs: RunSet, *,
                   force: bool = False) -> SuiteBaseline:
    """The baseline of ``runs`` for every metric an expectation of ``suite`` names.

    Args:
        force: make it from the ok runs even when others are missing, failed or diverged.

    Raises:
        BaselineError: some run of the suite is missing, failed or diverged (a baseline is
            made from complete suites only, unless ``force``).
    """
    not_ok = runs.not_ok({})
    if not_ok and not force:
        raise BaselineError(f"suite {suite.name!r}: cannot save a baseline while runs are not "
                            "ok:\n  " + "\n  ".join(not_ok))
    metrics = sorted({e.metric for e in suite.expectations})
    cells = []
    for metric in metrics:
        values = runs.values(metric, {})
        for cell in sorted({v.cell for v in values}):
            mine = [v for v in values if v.cell == cell and math.isfinite(v.value)]
            cells.append(BaselineCell(
                env=cell.env, agent=cell.agent, attack=cell.attack, defense=cell.defense,
                metric=metric, seeds=tuple(v.seed for v in mine),
                values=tuple(v.value for v in mine), run_ids=tuple(v.run_id for v in mine)))
    return SuiteBaseline(suite=suite.name, suite_hash=suite.suite_hash(), tier=tier,
                         versions=package_versions(), cells=tuple(cells),
                         suite_data=suite.hashed_data(),
                         plugins=plugin_identities(suite))


def plugin_identities(suite: Suite) -> dict[str, str]:
    """``source -> identity`` of the plugins whose version enters the suite's run ids."""
    out = {}
    for source, plugin in suite_plugins(suite).items():
        if plugin.identity is not None:
            # a file by its path from the suite's folder, so a baseline fits every checkout
            name = (os.path.relpath(source, suite.file.parent) if os.path.isabs(source)
                    else source)
            out[name] = plugin.identity
    return dict(sorted(out.items()))


def write_baselines(path: str | Path, baselines: Iterable[SuiteBaseline]) -> Path:
    """Write ``baselines`` (one per suite) to ``path``; returns the path.

    Entries of other suites already in the file are kept; those of these suites are replaced.

    Raises:
        BaselineError: the existing file is not a baseline file (it is left as it is).
    """
    out = Path(path)
    merged = load_baselines(out) if out.exists() else {}
    merged.update({b.suite: b for b in baselines})
    out.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": BASELINE_FORMAT,
            "suites": {name: merged[name].to_json() for name in sorted(merged)}}
    out.write_text(json.dumps(data, sort_keys=True, indent=1) + "\n", encoding="utf-8")
    return out


def load_baselines(path: str | Path) -> dict[str, SuiteBaseline]:
    """Read a baseline file: ``suite name -> SuiteBaseline``.

    Raises:
        BaselineError: ``file: dotted.path: given ...; allowed ...`` for an unreadable file or
            a malformed entry.
    """
    file = Path(path)
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except OSError as exc:
        raise BaselineError(f"{file}: given an unreadable file ({exc.strerror}); allowed a "
                            "baseline JSON file (write one with --bellwether-save-baseline "
                            "or bellwether compare --save)") from None
    except json.JSONDecodeError as exc:
        raise BaselineError(f"{file}: given malformed JSON ({exc}); allowed a baseline JSON "
                            "file") from None
    if not isinstance(data, dict) or data.get("format") != BASELINE_FORMAT:
        given = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise BaselineError(f"{file}: format: given {given!r}; allowed {BASELINE_FORMAT}")
    out = {}
    for name, entry in (data.get("suites") or {}).items():
        try:
            cells = tuple(BaselineCell(
                env=c["env"], agent=c["agent"], attack=c["attack"], defense=c["defense"],
                metric=c["metric"], seeds=tuple(int(s) for s in c["seeds"]),
                values=tuple(float(v) for v in c["values"]),
                run_ids=tuple(str(r) for r in c["run_ids"])) for c in entry["cells"])
            out[name] = SuiteBaseline(suite=entry["suite"], suite_hash=entry["suite_hash"],
                                      tier=entry["tier"], versions=dict(entry["versions"]),
                                      cells=cells, suite_data=entry.get("suite_data"),
                                      plugins={str(k): str(v) for k, v in
                                               dict(entry.get("plugins") or {}).items()})
        except (KeyError, TypeError, ValueError) as exc:
            raise BaselineError(f"{file}: suites.{name}: given a malformed entry ({exc!r}); "
                                "allowed suite, suite_hash, tier, versions and cells with env, "
                                "agent, attack, defense, metric, seeds, values, run_ids") from None
    return out


def refresh_hint(suite: Suite, tier: Tier, path: str | Path) -> str:
    """The commands that rewrite the baseline at ``path`` from the current code."""
    return (f"refresh it with `pytest {suite.file} --bellwether-tier {tier} "
            f"--bellwether-save-baseline {path}` or `bellwether compare {suite.file} --tier "
            f"{tier} --baseline {path} --save`")


def select_baseline(baselines: Mapping[str, SuiteBaseline], suite: Suite, tier: Tier,
                    path: str | Path) -> SuiteBaseline:
    """The baseline of ``suite`` in a loaded file, after :func:`check_provenance`."""
    if suite.name not in baselines:
        raise BaselineError(f"{path}: suites: given {sorted(baselines)}; allowed a baseline "
                            f"for suite {suite.name!r}; {refresh_hint(suite, tier, path)}")
    baseline = baselines[suite.name]
    check_provenance(baseline, suite, tier, path)
    return baseline


def check_provenance(baseline: SuiteBaseline, suite: Suite, tier: Tier,
                     path: str | Path) -> None:
    """Refuse a baseline made from another suite file, tier, set of package versions or
    plugin version.

    Raises:
        BaselineError: naming each differing field (``suite_hash``, ``tier``,
            ``versions.<package>``, ``plugins.<plugin>``) with the baseline's and the current
            value, and how to refresh the baseline.
    """
    current = {"suite_hash": suite.suite_hash(), "tier": tier}
    stored = {"suite_hash": baseline.suite_hash, "tier": baseline.tier}
    installed = package_versions()
    for name in sorted(set(installed) | set(baseline.versions)):
        current[f"versions.{name}"] = installed.get(name)
        stored[f"versions.{name}"] = baseline.versions.get(name)
    plugins = plugin_identities(suite)
    for name in sorted(set(plugins) | set(baseline.plugins)):
        current[f"plugins.{name}"] = plugins.get(name)
        stored[f"plugins.{name}"] = baseline.plugins.get(name)
    differing = [f"suites.{suite.name}.{key}: baseline has {stored[key]!r}, now {current[key]!r}"
                 for key in current if stored[key] != current[key]]
    if stored["suite_hash"] != current["suite_hash"]:
        if baseline.suite_data is None:
            differing.append("(the baseline does not record the suite's keys, so which of "
                             "them changed cannot be said)")
        else:
            changes = suite_changes(baseline.suite_data, suite.hashed_data())
            shown = changes[:MAX_SUITE_CHANGES]
            more = len(changes) - len(shown)
            differing.append("the suite file changed at:" + "".join(
                f"\n    {line}" for line in shown)
                + (f"\n    ... and {more} more" if more else ""))
    if differing:
        raise BaselineError(
            f"{path}: refused, the baseline was made under different conditions:\n  "
            + "\n  ".join(differing) + f"\n{refresh_hint(suite, tier, path)}")


MAX_SUITE_CHANGES = 20
"""Changed suite keys a refused baseline lists (then a count of the rest)."""


def suite_changes(before: Mapping[str, Any], after: Mapping[str, Any]) -> list[str]:
    """``dotted.key: baseline has X, now Y`` for every leaf that differs between two
    :meth:`Suite.hashed_data` dicts (``nothing`` for a key only one side has), in key order."""
    old, new = _leaves(before), _leaves(after)
    return [f"{key}: baseline has {_shown(old, key)}, now {_shown(new, key)}"
            for key in sorted(set(old) | set(new), key=natural_key)
            if old.get(key, _ABSENT) != new.get(key, _ABSENT)]


_ABSENT = object()


def _shown(leaves: Mapping[str, Any], key: str) -> str:
    return repr(leaves[key]) if key in leaves else "nothing"


def _leaves(data: Any, prefix: str = "") -> dict[str, Any]:
    """``dotted.path -> value`` of the scalars in ``data`` (an empty table or list has none:
    one side's ``{}`` against the other's ``{x = 1}`` is the one change ``x``)."""
    if isinstance(data, Mapping):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_leaves(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(data, list):
        out = {}
        for i, value in enumerate(data):
            out.update(_leaves(value, f"{prefix}[{i}]"))
        return out
    return {prefix: data}


# -- the gate -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class CellGate:
    """The gate on one cell of one expectation.

    Attributes:
        index: the expectation's position in the suite (``expect[index]``).
        expect: the expectation (metric, stat, margin, alpha, direction).
        cell: the cell.
        result: the verdict, or None when the new runs have no finite value (see ``not_ok``).
        new: the new runs' values.
        base: the baseline's cell.
        not_ok: the cell's runs that are missing, failed or diverged.
    """

    index: int
    expect: ExpectEntry
    cell: CellKey
    result: GateResult | None
    new: tuple[RunValue, ...]
    base: BaselineCell
    not_ok: tuple[str, ...]

    @property
    def outcome(self) -> str:
        """``ok``, ``regressed``, ``underpowered`` or ``failed`` (runs not ok)."""
        return "failed" if self.not_ok or self.result is None else self.result.outcome

    @property
    def label(self) -> str:
        c = self.cell
        return f"{self.expect.metric}[{c.env}/{c.agent}/{c.attack}/{c.defense}]"

    def describe(self) -> str:
        """The verdict with the runs behind both sides."""
        verdict = self.result.describe() if self.result else "failed: no finite new value"
        lines = [f"{self.label}: {verdict}", "new runs (seed, run_id: value):"]
        lines += [f"  seed {v.seed}, {v.run_id}: {v.value:.6g}" for v in self.new]
        lines.append("baseline runs (seed, run_id: value):")
        lines += [f"  seed {s}, {r}: {v:.6g}"
                  for s, r, v in zip(self.base.seeds, self.base.run_ids, self.base.values)]
        if self.not_ok:
            lines.append("runs that did not finish ok:")
            lines += [f"  {line}" for line in self.not_ok]
        return "\n".join(lines)


def gate_cells(suite: Suite, runs: RunSet) -> list[tuple[int, CellKey]]:
    """Every (expectation index, cell) the gate checks, in suite order then cell order."""
    return [(i, cell) for i, e in enumerate(suite.expectations) for cell in runs.cells(e.where)]


def gate_one(suite: Suite, runs: RunSet, baseline: SuiteBaseline, index: int,
             cell: CellKey) -> CellGate:
    """Gate expectation ``index`` of ``suite`` on ``cell`` against ``baseline``.

    Raises:
        BaselineError: the baseline has no values for the cell.
    """
    expect = suite.expectations[index]
    where = {"env": cell.env, "agent": cell.agent, "attack": cell.attack, "defense": cell.defense}
    base = baseline.cell(cell, expect.metric)
    if base is None or not base.values:
        raise BaselineError(f"baseline of suite {suite.name!r}: cells: given no values for "
                            f"{expect.metric} of {cell.label} in {cell.env}; allowed a baseline "
                            "saved from this suite")
    new = tuple(runs.values(expect.metric, where))
    finite = [v.value for v in new if math.isfinite(v.value)]
    result = gate_cell(finite, base.values, stat=expect.stat, margin=expect.margin,
                       alpha=expect.alpha, direction=expect.better) if finite else None
    return CellGate(index=index, expect=expect, cell=cell, result=result, new=new, base=base,
                    not_ok=tuple(runs.not_ok(where)))


def gate_suite(suite: Suite, runs: RunSet, baseline: SuiteBaseline) -> list[CellGate]:
    """:func:`gate_one` for every (expectation, cell) of :func:`gate_cells`."""
    return [gate_one(suite, runs, baseline, i, cell) for i, cell in gate_cells(suite, runs)]
