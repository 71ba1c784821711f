"""leaderboard.csv: text cells safe from spreadsheet formulas, cells whose runs all failed."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from harness.leaderboard import build_leaderboard
from harness.leaderboard.render import csv_text, render_csv
from harness.record import RunRecord
from harness.store import Store


def record(agent: str, seed: int, metrics: dict[str, float], status: str = "ok",
           attack: str = "none") -> RunRecord:
    return RunRecord(
        run_id=f"{agent}-{attack}-{seed}", suite="demo", env="fake/corridor", agent=agent,
        attack=attack, defense="none", seed=seed, spec_json="{}", status=status,
        error=None if status == "ok" else "RuntimeError: boom",
        started_at="2024-01-01T00:00:00", finished_at="2024-01-01T00:01:00", provenance={},
        metrics=metrics)


def csv_rows(tmp_path: Path, records: list[RunRecord]) -> list[dict[str, str]]:
    with Store.in_results(tmp_path / "results") as store:
        for rec in records:
            store.write_record(rec)
        text = render_csv(build_leaderboard(store))
    return list(csv.DictReader(io.StringIO(text)))


@pytest.mark.parametrize("text, safe", [
    ("=HYPERLINK(\"x\")", "'=HYPERLINK(\"x\")"), ("+1", "'+1"), ("-2", "'-2"), ("@SUM", "'@SUM"),
    ("\tx", "'\tx"), ("dqn", "dqn"), ("a=b", "a=b"), ("", ""),
])
def test_csv_text_neutralises_formula_starts_only(text: str, safe: str) -> None:
    assert csv_text(text) == safe


def test_labels_that_start_a_formula_are_text_and_numbers_stay_numbers(tmp_path: Path) -> None:
    rows = csv_rows(tmp_path, [record("=cmd", seed, {"return/test": -1.5 - seed, "gap": 0.0})
                               for seed in range(3)]
                    + [record("@dqn", 0, {"return/test": 2.0}, attack="-flip")])
    assert {r["agent"] for r in rows} == {"'=cmd", "'@dqn"}
    assert {r["attack"] for r in rows} == {"none", "'-flip"}
    row = next(r for r in rows if r["agent"] == "'=cmd" and r["metric"] == "return/test")
    assert (row["iqm"], row["mean"], row["median"], row["n"]) == ("-2.5", "-2.5", "-2.5", "3")
    assert not any(value.startswith(("=", "+", "@")) for r in rows for value in r.values())
    assert all(float(r[k]) <= 2 for r in rows for k in ("iqm", "ci_low", "ci_high"))


def test_a_cell_whose_runs_all_failed_keeps_its_rows_and_counts(tmp_path: Path) -> None:
    rows = csv_rows(tmp_path, [record("ok-agent", 0, {"return/test": 1.0, "gap": 0.5})]
                    + [record("broken", seed, {}, status="failed") for seed in range(2)]
                    + [record("broken", 2, {}, status="diverged")])
    broken = [r for r in rows if r["agent"] == "broken"]
    assert [r["metric"] for r in broken] == ["gap", "return/test"]
    assert {r["status"] for r in rows if r["agent"] == "ok-agent"} == {"ok"}
    for row in broken:
        assert (row["n"], row["runs_ok"], row["runs_total"], row["status"]) == (
            "0", "0", "3", "failed")
        assert row["iqm"] == row["ci_low"] == row["mean"] == "nan"


def test_a_section_without_any_metric_keeps_one_row_per_cell(tmp_path: Path) -> None:
    rows = csv_rows(tmp_path, [record("broken", 0, {}, status="failed")])
    assert len(rows) == 1
    assert (rows[0]["agent"], rows[0]["metric"], rows[0]["n"], rows[0]["runs_ok"],
            rows[0]["runs_total"], rows[0]["status"]) == ("broken", "", "0", "0", "1", "failed")


def test_a_cell_with_some_failed_runs_is_partial(tmp_path: Path) -> None:
    rows = csv_rows(tmp_path, [record("dqn", 0, {"return/test": 1.0}),
                               record("dqn", 1, {}, status="failed")])
    assert [(r["metric"], r["n"], r["runs_ok"], r["runs_total"], r["status"]) for r in rows] == [
        ("return/test", "1", "1", "2", "partial")]
