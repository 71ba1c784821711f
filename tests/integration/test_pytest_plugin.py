"""The pytest plugin (``harness.pytest_plugin``) and ``bellwether compare``, end to end.

Inner sessions run through ``pytester`` in-process with the serial executor. They share one
results folder, so the tiny suite trains once and later sessions reuse its runs from the store
(run ids are content hashes), which is itself what the plugin promises.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import harness.baseline  # noqa: F401 - see _components_imported
import harness.runner  # noqa: F401
from harness.agents import DQNAgent
from harness.cli import main
from harness.registry import load_builtin_components
from harness.suite import expand, load_suite

pytest_plugins = ["pytester"]


@pytest.fixture(autouse=True, scope="module")
def _components_imported() -> None:
    # pytester drops the modules an in-process session imported when it ends; components
    # imported there would register a second time in the next session. Import them here first.
    load_builtin_components()

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "suites" / "smoke.toml"
SMOKE_BASELINE = ROOT / "results" / "baselines" / "smoke.json"

PLUGIN_SUITE = """
[suite]
name = "plugin"
seeds = [0, 1, 2, 3]

[budget]
frames = 400
eval_episodes = 1

[budget.tiers.smoke]
frames = 300

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
params = { learning_starts = 100, batch_size = 16, num_envs = 4 }
critic = { id = "mlp", params = { hidden = [16] } }

[[expect]]
metric = "return/test"
stat = "mean"
where = { agent = "dqn" }
min = {bound}
margin = 1.0
"""


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("plugin-results")


@pytest.fixture
def suite_file(pytester: pytest.Pytester):
    def write(bound: float = 0.0, name: str = "plugin.toml") -> Path:
        path = pytester.path / name
        path.write_text(PLUGIN_SUITE.replace("{bound}", repr(float(bound))))
        return path

    return write


def run(pytester: pytest.Pytester, results: Path, *args: str | Path) -> pytest.RunResult:
    return pytester.runpytest("-p", "no:cacheprovider", "--bellwether-executor", "serial",
                              "--bellwether-results", str(results), *map(str, args))


def save_baseline(pytester: pytest.Pytester, results: Path, suite: Path, tier: str = "smoke"
                  ) -> Path:
    path = pytester.path / "baseline.json"
    outcome = run(pytester, results, suite, "--bellwether-tier", tier,
                  "--bellwether-save-baseline", path)
    outcome.assert_outcomes(passed=1)
    assert path.is_file()
    return path


def test_a_passing_suite_runs_once_and_is_reused(pytester: pytest.Pytester, results: Path,
                                                 suite_file) -> None:  # noqa: ANN001
    suite = suite_file()
    first = run(pytester, results, suite, "--bellwether-tier", "smoke", "-v")
    first.assert_outcomes(passed=1)
    first.stdout.fnmatch_lines(["*plugin.toml::plugin::return/test[[]agent=dqn[]] PASSED*",
                                "*plugin (tier smoke): 4 runs:*"])
    second = run(pytester, results, suite, "--bellwether-tier", "smoke")
    second.assert_outcomes(passed=1)
    second.stdout.fnmatch_lines(["*4 runs: 4 skipped (finished earlier)*"])


def test_shards_run_their_runs_and_skip_the_items_until_merged(
        pytester: pytest.Pytester, tmp_path: Path, suite_file, capsys) -> None:  # noqa: ANN001
    suite = suite_file()
    for i in (1, 2):
        shard = run(pytester, tmp_path / f"shard-{i}", suite, "--bellwether-tier", "smoke",
                    "--bellwether-shard", f"{i}/2", "-rs")
        shard.assert_outcomes(skipped=1)
        shard.stdout.fnmatch_lines([f"*shard {i}/2: 2 runs: 2 ok; decided over all of the "
                                    "suite's runs*"])
    assert main(["merge", str(tmp_path / "merged"), str(tmp_path / "shard-1"),
                 str(tmp_path / "shard-2")]) == 0
    assert "4 runs added" in capsys.readouterr().out
    merged = run(pytester, tmp_path / "merged", suite, "--bellwether-tier", "smoke")
    merged.assert_outcomes(passed=1)
    merged.stdout.fnmatch_lines(["*4 runs: 4 skipped (finished earlier)*"])


def test_a_shard_whose_run_failed_fails_its_items(
        pytester: pytest.Pytester, tmp_path: Path, suite_file,  # noqa: ANN001
        monkeypatch: pytest.MonkeyPatch) -> None:
    def update(self: DQNAgent) -> float:
        raise RuntimeError("boom from the test")

    monkeypatch.setattr(DQNAgent, "update", update)
    shard = run(pytester, tmp_path / "results", suite_file(), "--bellwether-tier", "smoke",
                "--bellwether-shard", "2/2")
    shard.assert_outcomes(failed=1)
    shard.stdout.fnmatch_lines(["*shard 2/2: 2 runs: 2 failed*", "*boom from the test*"])


@pytest.mark.parametrize(("args", "message"), [
    (("--bellwether-shard", "3/2"), "*--bellwether-shard: given '3/2' (shard 3 of 2); allowed: "
                                    "I/N with integers 1 <= I <= N*"),
    (("--bellwether-shard", "1/2", "--bellwether-save-baseline", "b.json"),
     "*--bellwether-save-baseline: given with --bellwether-shard; allowed: without it*"),
])
def test_a_bad_shard_is_a_usage_error(args: tuple[str, ...], message: str,
                                      pytester: pytest.Pytester, tmp_path: Path,
                                      suite_file) -> None:  # noqa: ANN001
    outcome = run(pytester, tmp_path / "results", suite_file(), *args)
    assert outcome.ret == pytest.ExitCode.USAGE_ERROR
    outcome.stderr.fnmatch_lines([message])
    assert not (tmp_path / "results").exists()


def test_a_failing_expectation_reports_statistic_ci_bound_and_runs(
        pytester: pytest.Pytester, results: Path, suite_file) -> None:  # noqa: ANN001
    suite = suite_file(bound=2.0)
    outcome = run(pytester, results, suite, "--bellwether-tier", "smoke")
    outcome.assert_outcomes(failed=1)
    text = outcome.stdout.str()
    assert "return/test[agent=dqn]: mean = " in text
    assert "95% CI [" in text and "4 runs" in text
    assert "expected min = 2: FAILED" in text
    specs = expand(load_suite(suite), "smoke")
    for spec in specs:
        assert f"seed {spec.seed}, {spec.run_id}: " in text
    assert "Traceback" not in text


def _edit_baseline(path: Path, edit) -> None:  # noqa: ANN001
    data = json.loads(path.read_text())
    edit(data["suites"]["plugin"])
    path.write_text(json.dumps(data))


def test_a_regression_against_a_baseline_from_better_runs_fails(
        pytester: pytest.Pytester, results: Path, suite_file) -> None:  # noqa: ANN001
    suite = suite_file()
    baseline = save_baseline(pytester, results, suite)

    def better(entry: dict) -> None:
        for cell in entry["cells"]:
            cell["values"] = [v + 5.0 for v in cell["values"]]

    _edit_baseline(baseline, better)
    outcome = run(pytester, results, suite, "--bellwether-tier", "smoke",
                  "--bellwether-baseline", baseline)
    outcome.assert_outcomes(passed=1, failed=1)
    text = outcome.stdout.str()
    outcome.stdout.fnmatch_lines(["*return/test[[]fake/corridor/dqn/none/none[]]: regressed:*"])
    assert "p = 0.01429" in text                       # 1 / C(8, 4): the most extreme split
    assert "baseline runs (seed, run_id: value):" in text
    assert "gate: 1 regressed" in text


def test_the_same_runs_compared_with_themselves_do_not_alarm(
        pytester: pytest.Pytester, results: Path, suite_file) -> None:  # noqa: ANN001
    suite = suite_file()
    baseline = save_baseline(pytester, results, suite)
    outcome = run(pytester, results, suite, "--bellwether-tier", "smoke",
                  "--bellwether-baseline", baseline, "--bellwether-underpowered", "fail")
    outcome.assert_outcomes(passed=2)
    outcome.stdout.fnmatch_lines(["*gate: 1 ok*"])


@pytest.mark.parametrize("field, edit", [
    ("versions.torch", lambda e: e["versions"].update(torch="0.0.1")),
    ("suite_hash", lambda e: e.update(suite_hash="0123456789abcdef")),
    ("tier", lambda e: e.update(tier="sanity")),
])
def test_a_baseline_with_other_provenance_is_refused(
        field: str, edit, pytester: pytest.Pytester, results: Path,  # noqa: ANN001
        suite_file) -> None:  # noqa: ANN001
    suite = suite_file()
    baseline = save_baseline(pytester, results, suite)
    _edit_baseline(baseline, edit)
    outcome = run(pytester, results, suite, "--bellwether-tier", "smoke",
                  "--bellwether-baseline", baseline)
    assert outcome.ret != 0
    outcome.assert_outcomes(errors=1)
    text = " ".join(outcome.stdout.str().split())
    assert f"suites.plugin.{field}: baseline has" in text
    assert "refused" in text and "--bellwether-save-baseline" in text


def test_plain_pytest_never_collects_suite_files(pytester: pytest.Pytester, results: Path,
                                                 suite_file) -> None:  # noqa: ANN001
    suite_file()
    pytester.makepyfile(test_plain="def test_one():\n    assert True\n")
    outcome = run(pytester, results)
    outcome.assert_outcomes(passed=1)
    assert "plugin.toml" not in outcome.stdout.str()
    globbed = run(pytester, results, "--bellwether-suites", "*.toml", "--bellwether-tier",
                  "smoke")
    globbed.assert_outcomes(passed=2)


def test_full_tier_items_are_benchmarks(pytester: pytest.Pytester, results: Path,
                                        suite_file) -> None:  # noqa: ANN001
    outcome = run(pytester, results, suite_file(), "-m", "not benchmark")
    outcome.assert_outcomes(deselected=1)


def test_fixtures_run_a_suite_into_the_session_store(pytester: pytest.Pytester, results: Path,
                                                     suite_file) -> None:  # noqa: ANN001
    suite = suite_file()
    pytester.makepyfile(test_fixtures=f"""
        from harness.suite import expand, load_suite

        def test_run(bellwether_run, bellwether_store):
            runs = bellwether_run({str(suite)!r})
            assert sorted(runs.status.values()) == ["ok"] * 4
            assert len(runs.values("return/test", {{"agent": "dqn"}})) == 4
            spec = expand(load_suite({str(suite)!r}), "smoke")[0]
            assert spec.budget.frames == 300
            one = bellwether_run(spec)
            assert list(one.status) == [spec.run_id]
            assert bellwether_store.status_of([spec.run_id]) == {{spec.run_id: "ok"}}
    """)
    outcome = run(pytester, results, "--bellwether-tier", "smoke")
    outcome.assert_outcomes(passed=1)


def test_budget_tiers_override_frames_and_keep_the_rest(suite_file) -> None:  # noqa: ANN001
    suite = load_suite(suite_file())
    assert {s.budget.frames for s in expand(suite)} == {400}
    assert {s.budget.frames for s in expand(suite, "smoke")} == {300}
    assert {s.budget.eval_episodes for s in expand(suite, "smoke")} == {1}
    assert {s.budget.frames for s in expand(suite, "sanity")} == {400}      # not declared


def test_compare_cli_saves_gates_and_refuses(results: Path, suite_file, tmp_path: Path,
                                             capsys) -> None:  # noqa: ANN001
    suite = suite_file()
    baseline = tmp_path / "baselines" / "plugin.json"
    common = ["--baseline", str(baseline), "--results", str(results), "--tier", "smoke",
              "--executor", "serial"]
    assert main(["compare", str(suite), *common, "--save"]) == 0
    assert json.loads(baseline.read_text())["suites"]["plugin"]["tier"] == "smoke"
    assert main(["compare", str(suite), *common]) == 0
    assert "gate: 1 ok, 0 regressed" in capsys.readouterr().out
    data = json.loads(baseline.read_text())
    for cell in data["suites"]["plugin"]["cells"]:
        cell["values"] = [v + 5.0 for v in cell["values"]]
    baseline.write_text(json.dumps(data))
    assert main(["compare", str(suite), *common]) == 1
    assert "regressed:" in capsys.readouterr().out
    data["suites"]["plugin"]["versions"]["torch"] = "0.0.1"
    baseline.write_text(json.dumps(data))
    assert main(["compare", str(suite), *common]) == 2
    assert "suites.plugin.versions.torch: baseline has '0.0.1'" in capsys.readouterr().err


def test_the_smoke_tier_against_the_committed_baseline(pytester: pytest.Pytester,
                                                       tmp_path: Path) -> None:
    """CI's gate: suites/smoke.toml at tier smoke against results/baselines/smoke.json."""
    outcome = run(pytester, tmp_path / "results", SMOKE, "--bellwether-tier", "smoke",
                  "--bellwether-baseline", SMOKE_BASELINE)
    expectations = len(load_suite(SMOKE).expectations)
    outcome.assert_outcomes(passed=expectations, skipped=5)
    text = outcome.stdout.str()
    # one seed per cell: the gate says it cannot decide instead of passing silently
    assert text.count("underpowered: ") >= 5
    assert "gate: 5 underpowered" in text


def test_the_gate_suite_is_decided_against_the_committed_baseline(pytester: pytest.Pytester,
                                                                  tmp_path: Path) -> None:
    """CI's decisive gate: suites/gate.toml has enough seeds that each cell gets a verdict."""
    gate = SMOKE.parent / "gate.toml"
    outcome = run(pytester, tmp_path / "results", gate, "--bellwether-tier", "smoke",
                  "--bellwether-baseline", SMOKE_BASELINE)
    cells = len(load_suite(gate).expectations)  # one cell per expectation
    outcome.assert_outcomes(passed=2 * cells)
    assert "gate: 2 ok" in outcome.stdout.str() and "underpowered" not in outcome.stdout.str()


@pytest.mark.parametrize("old, new, path", [
    ("margin = 1.0", "margin = -1.0", "expect[0].margin"),
    ("margin = 1.0", 'margin = 1.0\ndirection = "up"', "expect[0].direction"),
    ("margin = 1.0", "margin = 1.0\nalpha = 0.9", "expect[0].alpha"),
    ("[budget.tiers.smoke]", "[budget.tiers.huge]", "budget.tiers.huge"),
    ("frames = 300", "frames = 300\nseeds = 2", "budget.tiers.smoke.seeds"),
])
def test_gate_and_tier_fields_are_validated(old: str, new: str, path: str,
                                            suite_file) -> None:  # noqa: ANN001
    from harness.errors import ConfigError

    file = suite_file()
    file.write_text(file.read_text().replace(old, new, 1))
    with pytest.raises(ConfigError, match=re.escape(f": {path}: given ")):
        load_suite(file)


def test_direction_defaults_from_the_bound(suite_file) -> None:  # noqa: ANN001
    file = suite_file()
    assert load_suite(file).expectations[0].better == "higher"                # min only
    file.write_text(file.read_text().replace("min = 0.0", "max = 3.0"))
    assert load_suite(file).expectations[0].better == "lower"                 # max only
    file.write_text(file.read_text().replace("max = 3.0", 'max = 3.0\ndirection = "higher"'))
    expect = load_suite(file).expectations[0]
    assert (expect.better, expect.alpha, expect.margin) == ("higher", 0.05, 1.0)


def test_saving_keeps_other_suites_and_bad_files_are_named(tmp_path: Path) -> None:
    from harness.baseline import (
        BaselineCell, BaselineError, SuiteBaseline, load_baselines, write_baselines,
    )

    def entry(name: str, value: float) -> SuiteBaseline:
        cell = BaselineCell(env="e", agent="a", attack="none", defense="none", metric="gap",
                            seeds=(0,), values=(value,), run_ids=("r",))
        return SuiteBaseline(suite=name, suite_hash="h", tier="smoke", versions={"torch": "1"},
                             cells=(cell,))

    path = tmp_path / "b.json"
    write_baselines(path, [entry("one", 1.0), entry("two", 2.0)])
    first = path.read_bytes()
    write_baselines(path, [entry("one", 1.0)])
    assert path.read_bytes() == first                    # same runs, same bytes
    write_baselines(path, [entry("one", 5.0)])
    loaded = load_baselines(path)
    assert (loaded["one"].cells[0].values, loaded["two"].cells[0].values) == ((5.0,), (2.0,))
    path.write_text('{"format": 7}')
    with pytest.raises(BaselineError, match=re.escape(f"{path}: format: given 7; allowed 1")):
        load_baselines(path)
    path.write_text("{not json")
    with pytest.raises(BaselineError, match="malformed JSON"):
        write_baselines(path, [entry("one", 1.0)])
    assert path.read_text() == "{not json"


@pytest.mark.parametrize("policy, outcomes", [("skip", {"passed": 1, "skipped": 1}),
                                              ("fail", {"passed": 1, "failed": 1})])
def test_an_underpowered_cell_is_never_a_silent_pass(
        policy: str, outcomes: dict, pytester: pytest.Pytester, results: Path,
        suite_file) -> None:  # noqa: ANN001
    suite = suite_file()
    suite.write_text(suite.read_text().replace("margin = 1.0", "margin = 0.1"))  # mde ~0.9
    baseline = save_baseline(pytester, results, suite)
    outcome = run(pytester, results, suite, "--bellwether-tier", "smoke", "-ra",
                  "--bellwether-baseline", baseline, "--bellwether-underpowered", policy)
    outcome.assert_outcomes(**outcomes)
    outcome.stdout.fnmatch_lines(["*underpowered: mean new * > margin: 4 new and 4 baseline "
                                  "seeds cannot detect*"])
