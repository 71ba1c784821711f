"""Verdicts of ``[[expect]]`` (shared by the pytest items and the CLI) and the suite changes
a refused baseline names."""

from __future__ import annotations

import json
from pathlib import Path

from harness.baseline import (
    RunSet, SuiteBaseline, build_baseline, expectation_verdict, load_baselines, suite_changes,
    unavailable_reason, write_baselines,
)
from harness.suite import ExpectEntry, expand, load_suite

QUICKSTART = Path(__file__).resolve().parents[2] / "suites" / "quickstart.toml"


def _specs():  # noqa: ANN202
    return tuple(expand(load_suite(QUICKSTART)))


def _runs(specs, value: float) -> RunSet:  # noqa: ANN001
    return RunSet(specs=specs, status={s.run_id: "ok" for s in specs}, errors={},
                  metrics={s.run_id: {"success/train": value} for s in specs})


def test_a_verdict_passes_fails_and_describes_as_the_result_does() -> None:
    specs = _specs()
    runs = _runs(specs, 0.5)
    held = expectation_verdict(0, ExpectEntry(metric="success/train", min=0.25), specs, runs)
    missed = expectation_verdict(1, ExpectEntry(metric="success/train", min=0.75), specs, runs)
    assert (held.outcome, missed.outcome) == ("ok", "failed")
    assert held.result is not None and missed.result is not None
    assert held.describe() == held.result.describe().splitlines()[0]
    assert missed.describe() == missed.result.describe()
    assert f"{len(specs)} runs" in missed.describe() and "FAILED" in missed.describe()


def test_runs_not_run_for_a_missing_extra_skip_the_verdict() -> None:
    specs = _specs()
    where = {"agent": specs[0].agent.label}
    matching = [s.run_id for s in specs if s.agent.label == where["agent"]]
    others = [s for s in specs if s.run_id not in matching]
    runs = _runs(tuple(others), 0.5)
    unavailable = {"needs the 'x' extra": matching}
    assert unavailable_reason(specs, runs, unavailable, where) == (
        "not run: needs the 'x' extra")
    assert unavailable_reason(specs, runs, {}, where) is None
    assert unavailable_reason(specs, _runs(specs, 0.5), unavailable, where) is None
    verdict = expectation_verdict(0, ExpectEntry(metric="success/train", min=0.0, where=where),
                                  specs, runs, unavailable)
    assert verdict.outcome == "skipped" and verdict.result is None
    assert verdict.describe().endswith("skipped: not run: needs the 'x' extra")


def test_suite_changes_name_each_differing_key_with_both_values() -> None:
    before = {"budget": {"frames": 3000}, "env": [{"id": "a", "params": {}}], "expect": []}
    after = {"budget": {"frames": 400, "eval_episodes": 1},
             "env": [{"id": "a", "params": {"x": 1}}, {"id": "b"}],
             "expect": [{"metric": "m"}]}
    assert suite_changes(before, after) == [
        "budget.eval_episodes: baseline has nothing, now 1",
        "budget.frames: baseline has 3000, now 400",
        "env[0].params.x: baseline has nothing, now 1",
        "env[1].id: baseline has nothing, now 'b'",
        "expect[0].metric: baseline has nothing, now 'm'",
    ]
    assert suite_changes(after, after) == []


def test_a_baseline_keeps_the_suite_data_and_a_forced_one_the_ok_runs(tmp_path: Path) -> None:
    suite = load_suite(QUICKSTART)
    specs = _specs()
    runs = RunSet(specs=specs, status={specs[0].run_id: "ok", specs[1].run_id: "failed"},
                  errors={}, metrics={specs[0].run_id: {"return/train": 0.5}})
    forced = build_baseline(suite, "smoke", runs, force=True)
    assert forced.suite_data == suite.hashed_data()
    assert [c.run_ids for c in forced.cells if c.metric == "return/train"] == [
        (specs[0].run_id,)]
    path = write_baselines(tmp_path / "b.json", [forced])
    assert load_baselines(path)[suite.name] == forced
    old = SuiteBaseline(suite="old", suite_hash="h", tier="smoke", versions={}, cells=())
    write_baselines(path, [old])
    assert "suite_data" not in json.loads(path.read_text())["suites"]["old"]
    assert load_baselines(path)["old"].suite_data is None
