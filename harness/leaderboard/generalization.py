"""Store rows -> the generalization views: attention heatmaps and metrics versus train_levels.

Two pure builders, both sorted explicitly so the same store gives the same leaderboard:

- :func:`attention_maps`: per cell, the ``attention/mean`` arrays ([heads, rows]) of its ok
  runs averaged over seeds.
- :func:`level_sweeps`: when env specs of a suite differ only in ``train_levels``, the IQM and
  CI of ``gap`` and ``return/test`` at each ``train_levels``, one line per agent × attack ×
  defense. Runs are grouped by their ``spec_json`` (env id, split, fixed env fields), never by
  parsing env labels.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import groupby
from typing import Any

import numpy as np

from harness.envs.frozenlake import CHANNELS as FROZENLAKE_CHANNELS
from harness.leaderboard.tables import (
    BOOTSTRAP_REPS, BOOTSTRAP_SEED, CI_LEVEL, CellKey, agent_of, cell_key, spec_of,
)
from harness.record import ATTENTION_MEAN
from harness.stats import Summary, summarize

SWEEP_METRICS = ("gap", "return/test")
"""Metrics plotted against ``train_levels``, in this order."""

ENTITY_ROW_CRITICS = frozenset({"ego_attention"})
"""Critics whose attention rows are entities with the ego first; other critics attend over
feature tokens."""

TOKEN_NAMES = {"gymnasium/cartpole-physics": ("cart position", "cart velocity", "pole angle",
                                              "pole angular velocity")}
"""Env family -> the name of each feature of its flat observation (Gymnasium's CartPole
order), so a ``token_attention`` heatmap says which feature a token is."""
GRID_PLANES = {"gymnasium/frozenlake-maps": FROZENLAKE_CHANNELS}
"""Env family -> the planes of its one-hot grid observation (plane-major, cells row by row),
so a ``token_attention`` heatmap says which plane and which grid cell a token is."""
NEAREST_FIRST_FAMILIES = ("highway/",)
"""Env family prefixes whose entity rows are the ego, then the other vehicles nearest first
(highway-env's ``Kinematics`` with ``order = "sorted"``)."""


@dataclass(frozen=True)
class AttentionMap:
    """The mean attention of one cell.

    Attributes:
        key: the cell.
        name: the array name (``attention/mean``).
        values: ``[heads][rows]`` mean over the cell's ok runs that have the array.
        row_labels: one label per row (``row 0 (ego)``, ``row 1``, … or ``token 0``, …).
        runs: number of runs averaged.
    """

    key: CellKey
    name: str
    values: tuple[tuple[float, ...], ...]
    row_labels: tuple[str, ...]
    runs: int


@dataclass(frozen=True)
class SweepLine:
    """One agent × attack × defense across ``train_levels``: ``(train_levels, summary)``
    points sorted by ``train_levels``, only those with a finite IQM."""

    agent: str
    attack: str
    defense: str
    points: tuple[tuple[int, Summary], ...]

    @property
    def label(self) -> str:
        """``agent / attack``, plus ``/ defense`` for defended runs."""
        return f"{self.agent} / {self.attack}" + (
            f" / {self.defense}" if self.defense != "none" else "")


@dataclass(frozen=True)
class LevelSweep:
    """``metric`` versus ``train_levels`` for env specs that differ only in ``train_levels``.

    Attributes:
        suite: the suite.
        env_id: the level family.
        split: the split name.
        fixed: the other env fields shared by the group (``test_levels``, ``level_seed``,
            ``params``) as sorted compact JSON.
        metric: the plotted metric.
        train_levels: every swept value, ascending (at least two).
        lines: one per agent × attack × defense, sorted by (agent, attack, defense).
    """

    suite: str
    env_id: str
    split: str
    fixed: str
    metric: str
    train_levels: tuple[int, ...]
    lines: tuple[SweepLine, ...]

    @property
    def title(self) -> str:
        """``suite / env id / split``."""
        return f"{self.suite} / {self.env_id} / {self.split}"


def row_labels(critic_id: str, rows: int, env_id: str = "") -> tuple[str, ...]:
    """Labels of the attended rows: entities (ego first) for :data:`ENTITY_ROW_CRITICS`,
    feature tokens otherwise; named after what they are where the env family ``env_id`` is
    known (:data:`TOKEN_NAMES`, :data:`NEAREST_FIRST_FAMILIES`)."""
    if critic_id in ENTITY_ROW_CRITICS:
        if env_id.startswith(NEAREST_FIRST_FAMILIES):
            return tuple("row 0 (ego vehicle)" if i == 0 else
                         f"row {i} (vehicle, {_ordinal(i)} nearest)" for i in range(rows))
        return tuple(f"row {i} (ego)" if i == 0 else f"row {i}" for i in range(rows))
    names = TOKEN_NAMES.get(env_id, ()) or _grid_token_names(GRID_PLANES.get(env_id, ()), rows)
    return tuple(f"token {i} ({names[i]})" if len(names) == rows else f"token {i}"
                 for i in range(rows))


def _grid_token_names(planes: Sequence[str], rows: int) -> tuple[str, ...]:
    """``<plane> r,c`` of each token of a plane-major one-hot grid of a square map; empty when
    ``rows`` is not planes × a square number of cells."""
    if not planes or rows % len(planes):
        return ()
    cells = rows // len(planes)
    side = int(round(cells ** 0.5))
    if side * side != cells:
        return ()
    return tuple(f"{planes[i // cells]} {i % cells // side},{i % cells % side}"
                 for i in range(rows))


def _ordinal(k: int) -> str:
    """``1st``, ``2nd``, ``3rd``, ``4th``, …, ``11th``, ``12th``, ``13th``, ``21st``."""
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def _env_id(run: Mapping[str, Any]) -> str:
    """The env family id of a ``runs`` row's spec; empty when absent."""
    env = spec_of(run).get("env")
    return str(env.get("id", "")) if isinstance(env, dict) else ""


def attention_maps(
    runs: Sequence[Mapping[str, Any]], arrays: Mapping[str, Mapping[str, np.ndarray]],
    name: str = ATTENTION_MEAN,
) -> tuple[AttentionMap, ...]:
    """The seed-mean of array ``name`` per cell, for the cells whose ok runs stored it.

    Args:
        runs: rows of the ``runs`` table (``Store.runs()``).
        arrays: ``run_id -> {name: array}`` (``Store.arrays()``); arrays are ``[heads, rows]``.
        name: the array to average.

    Returns:
        Maps sorted by cell key. Within a cell, runs are taken in (seed, run_id) order and
        only those with the first run's shape are averaged.
    """
    ordered = sorted(runs, key=lambda run: (cell_key(run), int(run["seed"]), str(run["run_id"])))
    out = []
    for key, group in groupby(ordered, key=cell_key):
        members = [run for run in group if run["status"] == "ok"
                   and np.ndim(arrays.get(run["run_id"], {}).get(name)) == 2]
        if not members:
            continue
        shape = arrays[members[0]["run_id"]][name].shape
        stack = np.stack([arrays[run["run_id"]][name] for run in members
                          if arrays[run["run_id"]][name].shape == shape])   # [seeds, heads, rows]
        mean = stack.mean(axis=0)
        out.append(AttentionMap(
            key=key, name=name,
            values=tuple(tuple(float(v) for v in head) for head in mean),
            row_labels=row_labels(agent_of(members[0])[1], shape[1], _env_id(members[0])),
            runs=int(stack.shape[0])))
    return tuple(out)


def sweep_group(run: Mapping[str, Any]) -> tuple[tuple[str, str, str, str], int] | None:
    """``((suite, env id, split, fixed-fields JSON), train_levels)`` from ``spec_json``, or
    None when the spec has no resolved env."""
    env = spec_of(run).get("env")
    if not isinstance(env, dict) or not {"id", "split", "train_levels"} <= env.keys():
        return None
    fixed = {k: v for k, v in env.items() if k not in {"id", "label", "split", "train_levels"}}
    return ((str(run["suite"]), str(env["id"]), str(env["split"]),
             json.dumps(fixed, sort_keys=True, separators=(",", ":"))),
            int(env["train_levels"]))


def level_sweeps(
    runs: Sequence[Mapping[str, Any]], metrics: Mapping[str, Mapping[str, float]],
    names: Sequence[str] = SWEEP_METRICS,
) -> tuple[LevelSweep, ...]:
    """Each of ``names`` versus ``train_levels``, for every group of env specs that differ
    only in ``train_levels`` (at least two values).

    Args:
        runs: rows of the ``runs`` table; a run's group and ``train_levels`` come from its
            ``spec_json``, runs without an env spec are left out.
        metrics: ``run_id -> {name: value}`` (``Store.metrics()``).
        names: the metrics, one sweep per group and metric (when some run has it).

    Returns:
        Sweeps sorted by (suite, env id, split, fixed fields), then in ``names`` order. Each
        point is the IQM over the ok runs of one (agent, attack, defense, train_levels) with
        the leaderboard's bootstrap CI; points without a finite IQM are left out.
    """
    # group -> (agent, attack, defense, train_levels) -> [(seed, run_id)] of the ok runs
    samples: dict[tuple[str, str, str, str],
                  dict[tuple[str, str, str, int], list[tuple[int, str]]]] = {}
    for run in runs:
        found = sweep_group(run)
        if found is None:
            continue
        group, train_levels = found
        key = cell_key(run)
        ids = samples.setdefault(group, {}).setdefault(
            (key.agent, key.attack, key.defense, train_levels), [])
        if run["status"] == "ok":
            ids.append((int(run["seed"]), str(run["run_id"])))
    out = []
    for group, lines in sorted(samples.items()):
        levels = tuple(sorted({k for *_, k in lines}))
        if len(levels) < 2:
            continue
        for name in names:
            built = []
            for line in sorted({(a, b, c) for a, b, c, _ in lines}):
                points = []
                for k in levels:
                    # seed order, as in the cell tables, so the CIs agree with them
                    ids = [i for _, i in sorted(lines.get((*line, k), []))]
                    if not any(name in metrics.get(i, {}) for i in ids):
                        continue
                    summary = summarize([metrics.get(i, {}).get(name, np.nan) for i in ids],
                                        stat="iqm", reps=BOOTSTRAP_REPS,
                                        alpha=1.0 - CI_LEVEL, seed=BOOTSTRAP_SEED)
                    if np.isfinite(summary.value):
                        points.append((k, summary))
                if points:
                    built.append(SweepLine(*line, points=tuple(points)))
            if built:
                out.append(LevelSweep(suite=group[0], env_id=group[1], split=group[2],
                                      fixed=group[3], metric=name, train_levels=levels,
                                      lines=tuple(built)))
    return tuple(out)
