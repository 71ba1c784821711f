"""Store rows -> per-cell summaries: the data every leaderboard format renders.

A *cell* is one (suite, env, agent, attack, defense) combination; its seeds are the samples.
Everything here is sorted explicitly, so the same store always gives the same tables.
"""

from __future__ import annotations

import json
import re

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from itertools import groupby
from typing import TYPE_CHECKING, Any

import numpy as np

from harness.stats import Summary, summarize

if TYPE_CHECKING:  # generalization.py, detection.py, aggregates.py build on this module's keys
    from harness.leaderboard.aggregates import SuiteAggregate
    from harness.leaderboard.detection import DetectionRow, Floor, RocCurve
    from harness.leaderboard.generalization import AttentionMap, LevelSweep

LEARNING_CURVE = "train/episode_return"
"""The curve drawn as the learning curve (step = environment frames)."""
EVAL_RETURN_CURVES = ("eval/return/train", "eval/return/test")
"""The periodic greedy evaluation's curves drawn beside the learning curve (budget
``eval_every``; harness/runner/evaluate.py)."""

HEADLINE_METRICS = (
    "return/train", "return/test", "gap", "gap/normalized", "return/test/cvar10",
    "success/train", "success/test", "q/overestimation", "cost/frames_per_s",
)
"""Metrics shown as columns of the main table, in this order, when a section has them."""

SECURITY_METRICS = (
    "attack/impact", "attack/brr", "attack/asr", "attack/asr_corrected",
    "attack/budget_written", "attack/budget_consumed", "attack/reward_delta_mean",
)
"""Metrics of the security table (attacked cells), in this order, when a section has them."""

BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0
CI_LEVEL = 0.95

# Plotting thousands of per-episode points per run adds bytes, not information.
MAX_CURVE_POINTS = 200


@dataclass(frozen=True, order=True)
class CellKey:
    """What identifies a leaderboard cell; ordering is the row order."""

    suite: str
    env: str
    agent: str
    attack: str
    defense: str

    @property
    def order(self) -> tuple[tuple[tuple[str | int, ...], str], ...]:
        """Row order: the fields in natural order, so ``[train_levels=4]`` comes before
        ``[train_levels=16]``."""
        return tuple(natural_order(field) for field in
                     (self.suite, self.env, self.agent, self.attack, self.defense))

    @property
    def label(self) -> str:
        """``agent / attack / defense``, the same order as the table columns."""
        return f"{self.agent} / {self.attack} / {self.defense}"


def natural_key(text: str) -> tuple[str | int, ...]:
    """``"a[n=16]"`` → ``("a[n=", 16, "]")``: digit runs compare as numbers (strings and
    numbers alternate, so two keys never compare a string with a number)."""
    return tuple(int(part) if i % 2 else part for i, part in enumerate(re.split(r"(\d+)", text)))


def natural_order(text: str) -> tuple[tuple[str | int, ...], str]:
    """A sort key of ``text`` in natural order that only equal texts share: the text itself
    breaks ties of :func:`natural_key` (``"0.01"`` and ``"0.1"`` have the same digit runs, and
    rows grouped after sorting must not interleave them)."""
    return natural_key(text), text


@dataclass(frozen=True, order=True)
class FailedRun:
    """A run of a cell that did not finish ``ok``; ``error`` is the first line of its error."""

    seed: int
    status: str
    error: str


@dataclass(frozen=True)
class CurveBand:
    """A learning curve across seeds: mean with a min-max band, all arrays ``[n_points]``."""

    steps: tuple[float, ...]
    mean: tuple[float, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]


@dataclass(frozen=True)
class Cell:
    """One row of the leaderboard.

    Attributes:
        key: suite, env, agent, attack, defense.
        runs_ok: runs with status ``ok`` (the samples of every summary).
        runs_total: all runs of the cell in the store.
        metrics: ``(name, summary)`` pairs sorted by name, for every metric of any run.
        failed: runs with status ``failed`` or ``diverged``, sorted by seed.
        curve: the learning curve of the ok runs, or None when they logged none.
        eval_curves: ``(name, band)`` of each of :data:`EVAL_RETURN_CURVES` the ok runs
            logged (runs with ``eval_every``), in that order.
    """

    key: CellKey
    runs_ok: int
    runs_total: int
    metrics: tuple[tuple[str, Summary], ...]
    failed: tuple[FailedRun, ...]
    curve: CurveBand | None
    eval_curves: tuple[tuple[str, CurveBand], ...] = ()

    def metric(self, name: str) -> Summary | None:
        """The summary of ``name``, or None when no run of the cell has it."""
        return dict(self.metrics).get(name)


@dataclass(frozen=True)
class Section:
    """The cells of one (suite, env), in row order."""

    suite: str
    env: str
    cells: tuple[Cell, ...]

    @property
    def metric_names(self) -> tuple[str, ...]:
        """Every metric of any cell in the section, sorted."""
        return tuple(sorted({name for cell in self.cells for name, _ in cell.metrics}))

    @property
    def headline_names(self) -> tuple[str, ...]:
        """The headline metrics that some cell of the section has, in headline order."""
        present = set(self.metric_names)
        return tuple(name for name in HEADLINE_METRICS if name in present)

    @property
    def security_names(self) -> tuple[str, ...]:
        """The security-table metrics that some cell of the section has, in table order."""
        present = set(self.metric_names)
        return tuple(name for name in SECURITY_METRICS if name in present)

    @property
    def attacked_cells(self) -> tuple[Cell, ...]:
        """The cells with an attack, in row order."""
        return tuple(cell for cell in self.cells if cell.key.attack != "none")


@dataclass(frozen=True)
class Leaderboard:
    """All cells of a store, grouped into (suite, env) sections in sorted order.

    ``attention`` holds the cells' mean attention maps and ``level_sweeps`` the metrics
    versus ``train_levels`` (``harness.leaderboard.generalization``); ``detection``, ``roc``
    and ``floors`` the detector tables (``harness.leaderboard.detection``); ``aggregates``
    the across-env aggregates of each suite (``harness.leaderboard.aggregates``); all empty
    by default.
    """

    sections: tuple[Section, ...]
    attention: tuple[AttentionMap, ...] = ()
    level_sweeps: tuple[LevelSweep, ...] = ()
    detection: tuple[DetectionRow, ...] = ()
    roc: tuple[RocCurve, ...] = ()
    floors: tuple[Floor, ...] = ()
    aggregates: tuple[SuiteAggregate, ...] = ()

    def attention_of(self, section: Section) -> tuple[AttentionMap, ...]:
        """The attention maps of ``section``'s cells, in row order."""
        return tuple(m for m in self.attention
                     if (m.key.suite, m.key.env) == (section.suite, section.env))

    @property
    def cells(self) -> tuple[Cell, ...]:
        """Every cell, in row order."""
        return tuple(cell for section in self.sections for cell in section.cells)

    @property
    def runs_total(self) -> int:
        """Number of runs in the store."""
        return sum(cell.runs_total for cell in self.cells)

    @property
    def runs_ok(self) -> int:
        """Number of runs with status ``ok``."""
        return sum(cell.runs_ok for cell in self.cells)


def cell_key(run: Mapping[str, Any]) -> CellKey:
    """The cell of a ``runs`` row; a missing attack or defense is ``none``."""
    return CellKey(
        suite=str(run["suite"]), env=str(run["env"]), agent=str(run["agent"]),
        attack=str(run.get("attack") or "none"), defense=str(run.get("defense") or "none"))


def json_column(run: Mapping[str, Any], column: str) -> dict[str, Any]:
    """The ``runs`` row's JSON ``column`` as a dict; ``{}`` when it is not a JSON object."""
    try:
        value = json.loads(run.get(column) or "{}")
    except json.JSONDecodeError:
        return {}
    return value if isinstance(value, dict) else {}


def spec_of(run: Mapping[str, Any]) -> dict[str, Any]:
    """The ``runs`` row's spec as a dict; ``{}`` when ``spec_json`` is not a JSON object."""
    return json_column(run, "spec_json")


def agent_of(run: Mapping[str, Any]) -> tuple[str, str, tuple[str, ...]]:
    """(agent id, critic id, regularizer ids) of a ``runs`` row's spec; empty when absent."""
    agent = spec_of(run).get("agent")
    if not isinstance(agent, dict):
        return "", "", ()
    critic = agent.get("critic")
    critic_id = str(critic.get("id", "")) if isinstance(critic, dict) else ""
    regularizers = tuple(str(r.get("id", "")) for r in agent.get("regularizers") or ()
                         if isinstance(r, dict))
    return str(agent.get("id", "")), critic_id, regularizers


def first_line(text: str | None) -> str:
    """The first non-empty line of an error text, stripped; empty when there is none."""
    for line in (text or "").splitlines():
        if line.strip():
            return line.strip()
    return ""


def summarize_metrics(
    runs: Sequence[Mapping[str, Any]], metrics: Mapping[str, Mapping[str, float]],
) -> tuple[tuple[str, Summary], ...]:
    """Summaries over the ``ok`` runs of every metric that any of ``runs`` has.

    A metric that only failed runs report still gets a row (with n = 0), so it stays visible.
    """
    names = sorted({name for run in runs for name in metrics.get(run["run_id"], {})})
    ok_ids = [run["run_id"] for run in runs if run["status"] == "ok"]
    return tuple(
        (name, summarize([metrics.get(run_id, {}).get(name, np.nan) for run_id in ok_ids],
                         stat="iqm", reps=BOOTSTRAP_REPS, alpha=1.0 - CI_LEVEL,
                         seed=BOOTSTRAP_SEED))
        for name in names)


def failed_runs(runs: Iterable[Mapping[str, Any]]) -> tuple[FailedRun, ...]:
    """The runs that did not finish ``ok``, sorted by (seed, status, error)."""
    return tuple(sorted(
        FailedRun(seed=int(run["seed"]), status=str(run["status"]),
                  error=first_line(run.get("error")))
        for run in runs if run["status"] != "ok"))


def curve_band(
    per_seed: Sequence[Sequence[tuple[int, float]]], max_points: int = MAX_CURVE_POINTS,
) -> CurveBand | None:
    """Mean and min-max band of learning curves across seeds.

    Seeds often log at different frames (episode ends), so each seed is linearly interpolated
    onto a common grid inside its own logged range and never extrapolated; when all seeds log
    the same steps this is exactly the mean at each step.

    Args:
        per_seed: for each seed, ``(step, value)`` points sorted by step.
        max_points: the grid is the union of logged steps, or this many evenly spaced steps
            when the union is larger.

    Returns:
        The band, or None when no seed has a finite point.
    """
    curves = []
    for points in per_seed:
        steps = np.array([s for s, v in points if np.isfinite(v)], dtype=float)
        values = np.array([v for s, v in points if np.isfinite(v)], dtype=float)
        if steps.size:
            curves.append((steps, values))
    if not curves:
        return None
    grid = np.unique(np.concatenate([steps for steps, _ in curves]))
    if grid.size > max_points:
        grid = np.linspace(grid[0], grid[-1], max_points)
    stacked = np.full((len(curves), grid.size), np.nan)            # [n_seeds, n_points]
    for row, (steps, values) in enumerate(curves):
        inside = (grid >= steps[0]) & (grid <= steps[-1])
        stacked[row, inside] = np.interp(grid[inside], steps, values)
    return CurveBand(
        steps=tuple(float(s) for s in grid),
        mean=tuple(float(v) for v in np.nanmean(stacked, axis=0)),
        low=tuple(float(v) for v in np.nanmin(stacked, axis=0)),
        high=tuple(float(v) for v in np.nanmax(stacked, axis=0)))


def _learning_curve(
    runs: Sequence[Mapping[str, Any]], curves: Mapping[str, Sequence[tuple[int, str, float]]],
    curve: str = LEARNING_CURVE,
) -> CurveBand | None:
    per_seed = [
        [(step, value) for step, name, value in curves.get(run["run_id"], ())
         if name == curve]
        for run in runs if run["status"] == "ok"]
    return curve_band([sorted(points) for points in per_seed])


def build_cells(
    runs: Sequence[Mapping[str, Any]],
    metrics: Mapping[str, Mapping[str, float]],
    curves: Mapping[str, Sequence[tuple[int, str, float]]],
) -> tuple[Cell, ...]:
    """Group ``runs`` rows into cells, sorted by cell key.

    Args:
        runs: rows of the ``runs`` table (``Store.runs()``).
        metrics: ``run_id -> {name: value}`` (``Store.metrics()``).
        curves: ``run_id -> [(step, name, value)]`` (``Store.curves()``).
    """
    ordered = sorted(runs, key=lambda run: (cell_key(run).order, int(run["seed"]),
                                            str(run["run_id"])))
    cells = []
    for key, group in groupby(ordered, key=cell_key):
        members = list(group)
        cells.append(Cell(
            key=key,
            runs_ok=sum(run["status"] == "ok" for run in members),
            runs_total=len(members),
            metrics=summarize_metrics(members, metrics),
            failed=failed_runs(members),
            curve=_learning_curve(members, curves),
            eval_curves=tuple((name, band) for name in EVAL_RETURN_CURVES
                              if (band := _learning_curve(members, curves, name)) is not None)))
    return tuple(cells)


def attack_family(label: str) -> str:
    """The family part of an attack label: ``reward_flip[rate=0.1]`` → ``reward_flip``."""
    return label.split("[", 1)[0]


def rate_bands(section: Section, metric: str = "return/test") -> tuple[tuple[str, CurveBand], ...]:
    """``metric`` versus poisoning rate, one line per (agent, defense, attack family).

    A line's points are its cells sorted by the IQM of ``attack/budget_written`` (the measured
    poisoned share of writes), each with the IQM and CI of ``metric``; the matching clean
    cell (attack ``none``) is the point at rate 0. Cells without both metrics are left out.

    Returns:
        ``(label "agent / family" (+ " / defense" when defended), band)`` sorted by label.
    """
    clean = {(c.key.agent, c.key.defense): c.metric(metric) for c in section.cells
             if c.key.attack == "none"}
    lines: dict[tuple[str, str, str], list[tuple[float, Summary]]] = {}
    for cell in section.attacked_cells:
        rate, value = cell.metric("attack/budget_written"), cell.metric(metric)
        if rate is None or value is None or not np.isfinite(rate.value):
            continue
        key = (cell.key.agent, cell.key.defense, attack_family(cell.key.attack))
        lines.setdefault(key, []).append((rate.value, value))
    out = []
    for (agent, defense, family), points in sorted(lines.items()):
        base = clean.get((agent, defense))
        if base is not None:
            points = [(0.0, base), *points]
        points.sort(key=lambda p: p[0])
        label = f"{agent} / {family}" + (f" / {defense}" if defense != "none" else "")
        out.append((label, CurveBand(
            steps=tuple(float(r) for r, _ in points),
            mean=tuple(float(s.value) for _, s in points),
            low=tuple(float(s.ci_low if np.isfinite(s.ci_low) else s.value) for _, s in points),
            high=tuple(float(s.ci_high if np.isfinite(s.ci_high) else s.value)
                       for _, s in points))))
    return tuple(out)


def group_sections(cells: Iterable[Cell]) -> tuple[Section, ...]:
    """Group cells sorted by key into one section per (suite, env)."""
    return tuple(
        Section(suite=suite, env=env, cells=tuple(group))
        for (suite, env), group in groupby(
            sorted(cells, key=lambda cell: cell.key.order),
            key=lambda cell: (cell.key.suite, cell.key.env)))
