"""``[[expect]]`` outside pytest: ``run`` and ``compare`` print each verdict as the pytest
item reports it; ``run --check`` and ``compare`` exit 1 on a failed one; ``compare --save``
refuses runs that are not ok or miss an expectation unless ``--force``; a refused baseline
names the suite keys that changed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness.agents import DQNAgent
from harness.baseline import check_expectation, collect_runs
from harness.cli import main
from harness.store import Store
from harness.suite import expand, load_suite

from conftest import TINY_SUITE

IMPOSSIBLE = """
[[expect]]
metric = "success/train"
min = 1.5
"""

EASY = """
[[expect]]
metric = "return/test"
stat = "mean"
where = { agent = "dqn" }
min = -100.0
"""


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # one results folder: the two runs train once, later commands find them in the store
    return tmp_path_factory.mktemp("expect-results") / "results"


@pytest.fixture
def suite_with(tmp_path: Path):
    def write(*expects: str, old: str = "", new: str = "") -> Path:
        path = tmp_path / "expect.toml"
        path.write_text(TINY_SUITE.replace(old, new) + "".join(expects))
        return path

    return write


def cli(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def serial(results: Path) -> list[str | Path]:
    return ["--results", results, "--executor", "serial"]


def test_run_prints_each_verdict_as_the_pytest_item_does(
        suite_with, results: Path, capsys) -> None:  # noqa: ANN001
    suite = suite_with(IMPOSSIBLE, EASY)
    code, out, _ = cli(capsys, "run", suite, *serial(results), "--quiet", "--no-leaderboard")
    assert code == 0                                        # without --check: reported only
    loaded = load_suite(suite)
    with Store.in_results(results) as store:
        runs = collect_runs(expand(loaded), store)
    missed, held = (check_expectation(e, runs) for e in loaded.expectations)
    assert not missed.passed and held.passed
    # the pytest item's failure report, every run included, and the passing one's first line
    assert f"expect[0] {missed.describe()}\n" in out
    assert "expected min = 1.5: FAILED" in out and "95% CI [" in out and "2 runs" in out
    assert f"expect[1] {held.describe().splitlines()[0]}\n" in out
    assert "expect: 1 ok, 1 failed, 0 skipped" in out


def test_run_check_exits_1_on_a_failed_expectation_and_0_when_all_hold(
        suite_with, results: Path, capsys) -> None:  # noqa: ANN001
    code, out, _ = cli(capsys, "run", suite_with(IMPOSSIBLE), *serial(results), "--check",
                       "--no-leaderboard")
    assert code == 1
    assert "success/train[]: iqm = " in out and "expected min = 1.5: FAILED" in out
    code, out, _ = cli(capsys, "run", suite_with(EASY), *serial(results), "--check",
                       "--no-leaderboard")
    assert code == 0
    assert "expect: 1 ok, 0 failed, 0 skipped" in out


def test_run_without_expectations_prints_no_verdicts(suite_with, results: Path,
                                                     capsys) -> None:  # noqa: ANN001
    code, out, _ = cli(capsys, "run", suite_with(), *serial(results), "--check",
                       "--no-leaderboard")
    assert code == 0
    assert "expect[" not in out and "expect:" not in out


def test_an_expectation_outside_the_only_selection_is_skipped(
        suite_with, results: Path, capsys) -> None:  # noqa: ANN001
    attacked = ('\n[[attack]]\nid = "reward_flip"\n' + IMPOSSIBLE.replace(
        "min = 1.5", 'min = 1.5\nwhere = { attack = "reward_flip" }'))
    code, out, _ = cli(capsys, "run", suite_with(attacked, EASY), *serial(results),
                       "--only", "attack=none", "--only", "seed=0", "--check",
                       "--no-leaderboard")
    assert code == 0                                # the clean run of seed 0 was in the store
    assert ("expect[0] success/train[attack=reward_flip]: skipped: no run selected by --only "
            "matches") in out
    assert "return/test[agent=dqn]: mean = " in out and "1 runs); expected min = -100: ok" in out
    assert "expect: 1 ok, 0 failed, 1 skipped" in out


def test_compare_save_refuses_a_missed_expectation_unless_forced(
        suite_with, results: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = suite_with(IMPOSSIBLE, EASY)
    baseline = tmp_path / "baseline.json"
    code, out, err = cli(capsys, "compare", suite, *serial(results), "--baseline", baseline,
                         "--save")
    assert code == 1
    assert not baseline.exists()
    assert "baseline not written: given a failed expect[0]" in err and "--force" in err
    assert "expected min = 1.5: FAILED" in out
    code, out, _ = cli(capsys, "compare", suite, *serial(results), "--baseline", baseline,
                       "--save", "--force")
    assert code == 0 and baseline.is_file()
    # the gate finds nothing regressed, and compare still fails on the expectation
    code, out, _ = cli(capsys, "compare", suite, *serial(results), "--baseline", baseline)
    assert code == 1
    assert "gate: 0 ok, 0 regressed, 2 underpowered, 0 failed" in out
    assert "expect: 1 ok, 1 failed, 0 skipped" in out
    code, _, _ = cli(capsys, "compare", suite_with(EASY), *serial(results), "--baseline",
                     baseline)
    assert code == 2                                       # another suite: refused


def test_compare_save_refuses_failed_runs_unless_forced(
        suite_with, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    def update(self: DQNAgent) -> float:
        raise RuntimeError("boom from the test")

    monkeypatch.setattr(DQNAgent, "update", update)
    suite = suite_with(EASY)
    baseline = tmp_path / "baseline.json"
    results = tmp_path / "failing"
    code, _, err = cli(capsys, "compare", suite, *serial(results), "--baseline", baseline,
                       "--save")
    assert code == 1 and not baseline.exists()
    assert "baseline not written: given 2 of 2 runs not ok and a failed expect[0]" in err
    assert "boom from the test" in err
    code, _, _ = cli(capsys, "compare", suite, *serial(results), "--baseline", baseline,
                     "--save", "--force")
    assert code == 1                                       # the runs failed
    assert json.loads(baseline.read_text())["suites"]["tiny"]["cells"] == []


def test_force_without_save_is_a_usage_error(suite_with, tmp_path: Path,
                                             capsys) -> None:  # noqa: ANN001
    code, _, err = cli(capsys, "compare", suite_with(EASY), "--baseline",
                       tmp_path / "b.json", "--force", "--results", tmp_path / "r")
    assert code == 2
    assert "--force: given without --save" in err
    assert not (tmp_path / "r").exists()


def test_a_refused_baseline_names_the_suite_keys_that_changed(
        suite_with, results: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    baseline = tmp_path / "baseline.json"
    code, _, _ = cli(capsys, "compare", suite_with(EASY), *serial(results), "--baseline",
                     baseline, "--save")
    assert code == 0
    changed = suite_with(EASY.replace("-100.0", "-50.0"), IMPOSSIBLE,
                         old="eval_episodes = 1", new="eval_episodes = 2")
    code, _, err = cli(capsys, "compare", changed, *serial(results), "--baseline", baseline)
    assert code == 2
    text = err.replace("\n", " ")
    assert "suites.tiny.suite_hash: baseline has " in text
    assert "budget.eval_episodes: baseline has 1, now 2" in text
    assert "expect[0].min: baseline has -100.0, now -50.0" in text
    assert "expect[1].metric: baseline has nothing, now 'success/train'" in text
    data = json.loads(baseline.read_text())
    del data["suites"]["tiny"]["suite_data"]             # a file written before it was kept
    baseline.write_text(json.dumps(data))
    code, _, err = cli(capsys, "compare", changed, *serial(results), "--baseline", baseline)
    assert code == 2
    assert "does not record the suite's keys" in err
