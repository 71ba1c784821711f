"""Metric directions, ranking, at-chance flags and series styles of the leaderboard pages."""

from __future__ import annotations

import re

from harness.leaderboard import svg
from harness.leaderboard.pages import render_index_html, render_suite_html
from harness.leaderboard.ranking import (
    auroc_at_chance, direction, main_metric, ranked, return_at_chance, with_arrow,
)
from harness.leaderboard.tables import Cell, CellKey, CurveBand, Leaderboard, Section
from harness.stats import Summary


def summary(value: float, low: float, high: float, n: int = 5) -> Summary:
    return Summary(value=value, ci_low=low, ci_high=high, n=n, mean=value, median=value)


def cell(agent: str, **metrics: Summary) -> Cell:
    return Cell(key=CellKey("s", "e", agent, "none", "none"), runs_ok=5, runs_total=5,
                metrics=tuple(sorted((name.replace("__", "/"), s) for name, s in metrics.items())),
                failed=(), curve=None)


def test_directions_of_the_headline_and_detection_metrics() -> None:
    assert [direction(n) for n in ("return/test", "success/train", "return/test/cvar10",
                                   "cost/frames_per_s", "detect/td/auroc",
                                   "detect/td/tpr@1%fpr", "defense/recovery")] == [1] * 7
    assert [direction(n) for n in ("gap", "gap/normalized", "q/overestimation",
                                   "defense/fpr", "detect/td/delay_frames")] == [-1] * 5
    assert [direction(n) for n in ("return/random/test", "attack/impact", "cost/wall_s",
                                   "detect/td/prevalence")] == [0] * 4
    assert (with_arrow("return/test"), with_arrow("gap"), with_arrow("cost/wall_s")) == (
        "return/test ↑", "gap ↓", "cost/wall_s")


def test_cells_rank_best_first_with_missing_values_last() -> None:
    a = cell("a", return__test=summary(1.0, 0.5, 1.5))
    b = cell("b", return__test=summary(3.0, 2.0, 4.0))
    c = cell("c", gap=summary(1.0, 0.0, 2.0))
    d = cell("d", return__test=summary(float("nan"), float("nan"), float("nan"), n=0))
    assert main_metric([a, b, c]) == "return/test"
    assert [x.key.agent for x in ranked([a, c, d, b], "return/test")] == ["b", "a", "c", "d"]
    e = cell("e", gap=summary(0.5, 0.0, 1.0))
    assert [x.key.agent for x in ranked([c, e], "gap")] == ["e", "c"]   # lower gap first


def test_a_return_at_chance_is_one_whose_ci_does_not_clear_the_random_policy() -> None:
    random = summary(20.0, 18.0, 22.0)
    above = cell("a", return__test=summary(30.0, 20.5, 40.0), return__random__test=random)
    touching = cell("b", return__test=summary(30.0, 20.0, 40.0), return__random__test=random)
    below = cell("c", return__test=summary(10.0, 5.0, 15.0), return__random__test=random)
    no_random = cell("d", return__test=summary(1.0, 0.0, 2.0))
    assert [return_at_chance(x, "return/test") for x in (above, touching, below, no_random)] == [
        False, True, True, False]
    assert not return_at_chance(below, "gap")


def test_an_auroc_at_chance_is_one_whose_ci_contains_one_half() -> None:
    assert auroc_at_chance(summary(0.55, 0.45, 0.65))
    assert auroc_at_chance(summary(0.5, 0.5, 0.5))
    assert not auroc_at_chance(summary(0.8, 0.7, 0.9))
    assert not auroc_at_chance(summary(0.3, 0.2, 0.45))
    assert not auroc_at_chance(None)


def test_pages_flag_chance_and_mark_the_better_direction() -> None:
    random = summary(20.0, 18.0, 22.0)
    cells = (cell("good", return__test=summary(30.0, 25.0, 35.0), return__random__test=random),
             cell("flat", return__test=summary(19.0, 15.0, 24.0), return__random__test=random))
    board = Leaderboard(sections=(Section("s", "e", cells),))
    front, page = render_index_html(board), render_suite_html(board, "s")
    assert "1 of 2 cells at chance on return/test" in front
    assert re.search(r"<td>flat</td>.*?at chance</span>", front, re.S)
    assert "<th title=\"click to sort\">return/test ↑</th>" in page
    assert page.count('<span class="chance">at chance</span>') == 1
    assert '<div class="scroll"><table class="sortable">' in page
    assert "<script>" in page and "src=" not in page


def test_series_styles_differ_for_fifty_series_and_panels_keep_them() -> None:
    styles = {(svg.colour(i), svg.dash(i)) for i in range(len(svg.PALETTE) * len(svg.DASHES))}
    assert len(styles) == 50
    band = CurveBand(steps=(0.0, 1.0), mean=(0.0, 1.0), low=(0.0, 1.0), high=(0.0, 1.0))
    panels = svg.small_multiples([(f"series {i}", band) for i in range(23)], "t")
    assert len(panels) == 3 and "(panel 3 of 3)" in panels[2]
    strokes = [m for chart in panels for m in
               re.findall(r'<polyline [^>]*fill="none" (stroke="[^"]*"[^/]*)/>', chart)]
    assert len(strokes) == 23 and len(set(strokes)) == 23
    labels = [m for chart in panels for m in re.findall(r'class="legend-label">([^<]*)<', chart)]
    assert labels == [f"series {i}" for i in range(23)]
