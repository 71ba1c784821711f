"""Aggregates across a suite's envs, as rliable draws them, from Bellwether's own statistics.

For every suite with at least two agents on clean cells (no attack, no defense), over the envs
(the tasks) of those cells:

- the IQM with a stratified-bootstrap CI of each agent's normalized test return
  Ĵ = (J − J_rand) / (J_best − J_rand) over its [seeds, envs] runs
  (:func:`harness.stats.summarize`, envs as strata); J_rand is the IQM of the random policy's
  ``return/random/test`` on the env, J_best the highest cell IQM of ``return/test`` on it
  among the suite's clean cells, so 1 is the suite's best agent on that env and 0 chance;
- the performance profile: the share of an agent's runs with Ĵ > τ, for τ from 0 to the
  highest Ĵ;
- the probability of improvement P(X > Y) of every ordered pair of agents on the raw
  ``return/test`` (:func:`harness.stats.probability_of_improvement`: per env, averaged over
  the envs both ran), which needs no normalization.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from harness.leaderboard.tables import (
    BOOTSTRAP_REPS, BOOTSTRAP_SEED, CI_LEVEL, cell_key, natural_order,
)
from harness.stats import Summary, iqm, probability_of_improvement, summarize

METRIC = "return/test"
RANDOM_METRIC = "return/random/test"
PROFILE_POINTS = 41
"""Thresholds τ of a performance profile, evenly spaced from 0 to the highest Ĵ."""


@dataclass(frozen=True)
class AgentAggregate:
    """One agent across a suite's envs.

    Attributes:
        agent: the agent label.
        envs: envs (tasks) the agent has ok runs on.
        runs: ok runs with a finite Ĵ.
        score: IQM of Ĵ over the [seeds, envs] runs, stratified-bootstrap CI.
        profile: share of the runs with Ĵ > τ, one per :attr:`SuiteAggregate.taus`.
    """

    agent: str
    envs: int
    runs: int
    score: Summary
    profile: tuple[float, ...]


@dataclass(frozen=True)
class SuiteAggregate:
    """The aggregates of one suite (see the module docstring).

    Attributes:
        suite: the suite.
        envs: the envs aggregated over, in natural order.
        taus: the thresholds of the profiles.
        agents: one per agent, in natural order.
        improvement: ``(x, y, P(X > Y))`` for every ordered pair of different agents.
    """

    suite: str
    envs: tuple[str, ...]
    taus: tuple[float, ...]
    agents: tuple[AgentAggregate, ...]
    improvement: tuple[tuple[str, str, float], ...]

    def probability(self, x: str, y: str) -> float:
        """P(X > Y); NaN for ``x == y`` or an unknown pair."""
        return next((p for a, b, p in self.improvement if (a, b) == (x, y)), float("nan"))


def _matrix(per_env: Mapping[str, Sequence[float]], envs: Sequence[str]) -> np.ndarray:
    """``[max runs, envs]`` values, NaN-padded (the statistics drop NaN per env)."""
    rows = max((len(per_env.get(env, ())) for env in envs), default=0)
    out = np.full((max(rows, 1), len(envs)), np.nan)
    for column, env in enumerate(envs):
        values = per_env.get(env, ())
        out[:len(values), column] = values
    return out


def suite_aggregates(runs: Sequence[Mapping[str, Any]],
                     metrics: Mapping[str, Mapping[str, float]]) -> tuple[SuiteAggregate, ...]:
    """The aggregates of every suite with at least two agents on clean cells, by suite.

    Args:
        runs: rows of the ``runs`` table (``Store.runs()``).
        metrics: ``run_id -> {name: value}`` (``Store.metrics()``).
    """
    # suite -> agent -> env -> [(seed, run_id)] of the clean ok runs
    grouped: dict[str, dict[str, dict[str, list[tuple[int, str]]]]] = {}
    for run in runs:
        key = cell_key(run)
        if run["status"] != "ok" or key.attack != "none" or key.defense != "none":
            continue
        grouped.setdefault(key.suite, {}).setdefault(key.agent, {}).setdefault(
            key.env, []).append((int(run["seed"]), str(run["run_id"])))
    out = []
    for suite in sorted(grouped, key=natural_order):
        agents = grouped[suite]
        if len(agents) < 2:
            continue
        raw = {agent: {env: [metrics.get(i, {}).get(METRIC, np.nan) for _, i in sorted(ids)]
                       for env, ids in by_env.items()} for agent, by_env in agents.items()}
        envs = tuple(sorted({env for by_env in agents.values() for env in by_env},
                            key=natural_order))
        normalized: dict[str, dict[str, list[float]]] = {agent: {} for agent in agents}
        for env in envs:
            chance = iqm([metrics.get(i, {}).get(RANDOM_METRIC, np.nan)
                          for by_env in agents.values() for _, i in by_env.get(env, ())])
            best = max((iqm(raw[a][env]) for a in agents if env in raw[a]), default=np.nan)
            if not (np.isfinite(chance) and np.isfinite(best) and best > chance):
                continue
            for agent in agents:
                if env in raw[agent]:
                    normalized[agent][env] = [(v - chance) / (best - chance)
                                              for v in raw[agent][env]]
        scores = {agent: _matrix(normalized[agent], envs) for agent in agents}
        top = max((float(np.nanmax(m)) for m in scores.values() if np.isfinite(m).any()),
                  default=1.0)
        taus = tuple(float(t) for t in np.linspace(0.0, max(top, 1.0), PROFILE_POINTS))
        built = []
        for agent in sorted(agents, key=natural_order):
            matrix = scores[agent]
            finite = matrix[np.isfinite(matrix)]
            built.append(AgentAggregate(
                agent=agent, envs=len(agents[agent]), runs=int(finite.size),
                score=summarize(matrix, stat="iqm", reps=BOOTSTRAP_REPS,
                                alpha=1.0 - CI_LEVEL, seed=BOOTSTRAP_SEED),
                profile=tuple(float(np.mean(finite > t)) if finite.size else float("nan")
                              for t in taus)))
        order = [a.agent for a in built]
        improvement = tuple(
            (x, y, probability_of_improvement(_matrix(raw[x], envs), _matrix(raw[y], envs)))
            for x in order for y in order if x != y)
        out.append(SuiteAggregate(suite=suite, envs=envs, taus=taus, agents=tuple(built),
                                  improvement=improvement))
    return tuple(out)
