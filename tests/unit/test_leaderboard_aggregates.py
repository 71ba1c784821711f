"""Across-env aggregates: normalized IQM, performance profiles, probability of improvement."""

from __future__ import annotations

import math

import pytest

from harness.leaderboard.aggregates import suite_aggregates
from harness.leaderboard.pages import render_suite_html
from harness.leaderboard.tables import Leaderboard


def run(suite: str, env: str, agent: str, seed: int, attack: str = "none") -> dict:
    return {"run_id": f"{suite}-{env}-{agent}-{seed}-{attack}", "suite": suite, "env": env,
            "agent": agent, "attack": attack, "defense": "none", "seed": seed, "status": "ok"}


def store_rows() -> tuple[list[dict], dict[str, dict[str, float]]]:
    """Two envs on different scales; agent "b" beats "a" on every run of both."""
    runs, metrics = [], {}
    for env, scale in (("small", 1.0), ("large", 100.0)):
        for seed in range(4):
            for agent, test in (("a", 2.0 + seed), ("b", 10.0 + seed)):
                row = run("s", env, agent, seed)
                runs.append(row)
                metrics[row["run_id"]] = {"return/test": scale * test,
                                          "return/random/test": scale * 1.0}
    attacked = run("s", "small", "a", 0, attack="reward_flip")   # not a clean cell
    runs.append(attacked)
    metrics[attacked["run_id"]] = {"return/test": 1e6, "return/random/test": 1.0}
    single = run("one-agent", "small", "a", 0)                    # no pair: no aggregate
    runs.append(single)
    metrics[single["run_id"]] = {"return/test": 1.0, "return/random/test": 0.0}
    return runs, metrics


def test_scores_are_normalized_per_env_and_pairs_compare_runs() -> None:
    (found,) = suite_aggregates(*store_rows())
    assert found.suite == "s" and found.envs == ("large", "small")
    a, b = found.agents
    # J_best = IQM of b = 11.5 (×scale), J_rand = 1 (×scale): the scale cancels
    assert b.score.value == pytest.approx(1.0) and a.runs == b.runs == 8
    assert a.score.value == pytest.approx((3.5 - 1.0) / (11.5 - 1.0))
    assert a.score.ci_low <= a.score.value <= a.score.ci_high
    assert found.probability("b", "a") == 1.0 and found.probability("a", "b") == 0.0
    assert math.isnan(found.probability("a", "a"))
    assert found.taus[0] == 0.0 and b.profile[0] == 1.0 and a.profile[-1] == 0.0
    assert all(x >= y for x, y in zip(a.profile, a.profile[1:]))   # non-increasing


def test_the_suite_page_shows_the_aggregates() -> None:
    board = Leaderboard(sections=(), aggregates=suite_aggregates(*store_rows()))
    page = render_suite_html(board, "s")
    assert '<section id="aggregates">' in page and "Performance profile" in page
    assert "P(row &gt; column)" in page and '<td class="num">1.00</td>' in page
