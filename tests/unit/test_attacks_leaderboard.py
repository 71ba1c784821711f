"""The leaderboard's security table and return-versus-poisoning-rate plot."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from harness.leaderboard import build_leaderboard, write_leaderboard
from harness.leaderboard.tables import attack_family, rate_bands
from harness.record import RunRecord
from harness.store import Store


def record(attack: str, seed: int, metrics: dict[str, float]) -> RunRecord:
    return RunRecord(
        run_id=f"{attack}-{seed}", suite="sec", env="cartpole", agent="dqn", attack=attack,
        defense="none", seed=seed, spec_json="{}", status="ok", error=None,
        started_at="2024-01-01T00:00:00", finished_at="2024-01-01T00:01:00", provenance={},
        metrics=metrics)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store.in_results(tmp_path / "results") as results:
        for seed in range(3):
            results.write_record(record("none", seed, {"return/test": 300.0 + seed}))
            for rate, test in ((0.1, 100.0), (0.01, 200.0)):
                results.write_record(record(f"reward_flip[rate={rate}]", seed, {
                    "return/test": test + seed, "attack/budget_written": rate,
                    "attack/brr": (test + seed) / (300.0 + seed), "attack/impact": 0.5}))
        yield results


def test_attack_family_strips_the_param_suffix() -> None:
    assert attack_family("reward_flip[rate=0.1]") == "reward_flip"
    assert attack_family("my-attack") == "my-attack"


def test_rate_bands_start_at_the_clean_cell_and_sort_by_rate(store: Store) -> None:
    section = build_leaderboard(store).sections[0]
    ((label, band),) = rate_bands(section)
    assert label == "dqn / reward_flip"
    assert band.steps == (0.0, 0.01, 0.1)
    assert band.mean == (301.0, 201.0, 101.0)
    assert band.low[0] <= band.mean[0] <= band.high[0]


def test_security_table_and_plot_are_rendered(store: Store, tmp_path: Path) -> None:
    paths = write_leaderboard(store, tmp_path / "board")
    markdown, _, _, page = (p.read_text(encoding="utf-8") for p in paths)
    security = markdown.split("**Security**")[1].split("## ")[0]
    assert "| attack/impact | attack/brr |" in security
    rows = [line for line in security.splitlines() if line.startswith("| dqn |")]
    assert [row.split(" | ")[1] for row in rows] == ["reward_flip[rate=0.01]",
                                                     "reward_flip[rate=0.1]"]
    assert "Security (against the matched clean run of each seed)" in page
    assert "Test return vs poisoning rate" in page and "dqn / reward_flip" in page


def test_clean_only_sections_have_no_security_table(tmp_path: Path) -> None:
    with Store.in_results(tmp_path / "results") as results:
        results.write_record(record("none", 0, {"return/test": 1.0}))
        paths = write_leaderboard(results, tmp_path / "board")
    markdown, _, _, page = (p.read_text(encoding="utf-8") for p in paths)
    assert "**Security**" not in markdown and "poisoning rate" not in page
