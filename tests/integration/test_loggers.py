"""``--logger`` (``bellwether run``/``compare``) and ``--bellwether-logger``, end to end:
each stored run is streamed to TorchRL's loggers, and the store stays the source of truth."""

from __future__ import annotations

import csv
import logging
import sys
from pathlib import Path

import pytest
from torchrl.record.loggers import CSVLogger

import harness.baseline  # noqa: F401 - imported before pytester sessions (see test_pytest_plugin)
import harness.runner  # noqa: F401
from harness.cli import main
from harness.registry import load_builtin_components
from harness.store import Store

pytest_plugins = ["pytester"]


@pytest.fixture(autouse=True, scope="module")
def _components_imported() -> None:
    load_builtin_components()


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def stored(results: Path) -> tuple[list[dict], dict, dict]:
    with Store.in_results(results, create=False) as store:
        return store.runs(), store.metrics(), store.curves()


def experiment_dir(root: Path, run_id: str) -> Path:
    found = [d for d in root.iterdir() if d.name.startswith(f"{run_id}-")]
    assert len(found) == 1, sorted(p.name for p in root.iterdir())
    return found[0]


def csv_points(path: Path) -> list[tuple[int, str]]:
    """The (step, value) rows of one scalar file, values as text (NaN compares equal)."""
    with path.open(newline="") as handle:
        return [(int(step), repr(float(value))) for step, value in csv.reader(handle)]


def as_text(points: list[tuple[int, float]]) -> list[tuple[int, str]]:
    return [(step, repr(float(value))) for step, value in points]


def assert_csv_matches_store(logs: Path, results: Path) -> None:
    runs, metrics, curves = stored(results)
    assert len(list(logs.iterdir())) == len(runs)
    for run in runs:
        folder = experiment_dir(logs, run["run_id"])
        assert f"_seed{run['seed']}" in folder.name and run["suite"] in folder.name
        scalars = folder / "scalars"
        assert metrics[run["run_id"]], "the run stored no metrics"
        for name, value in metrics[run["run_id"]].items():
            assert csv_points(scalars / f"{name}.csv") == as_text([(0, value)]), name
        by_name: dict[str, list[tuple[int, float]]] = {}
        for step, name, value in curves[run["run_id"]]:
            by_name.setdefault(name, []).append((step, value))
        assert by_name, "the run stored no curves"
        for name, points in by_name.items():
            assert csv_points(scalars / f"{name}.csv") == as_text(sorted(points)), name
        hparams = (folder / "texts" / "hparams0.txt").read_text()
        assert f"run_id: {run['run_id']}" in hparams and "status: ok" in hparams


def test_csv_gets_every_run_with_the_store_values(tiny_suite: Path, tmp_path: Path,
                                                  capsys) -> None:  # noqa: ANN001
    results, logs = tmp_path / "results", tmp_path / "csv"
    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                             "serial", "--no-leaderboard", "--quiet", "--logger", f"csv:{logs}")
    assert code == 0, err
    assert "2 runs: 2 ok" in out
    assert_csv_matches_store(logs, results)


def test_csv_from_worker_processes_and_two_loggers(tiny_suite: Path, tmp_path: Path,
                                                   capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "process", "--workers", "2", "--no-leaderboard", "--quiet",
                           "--logger", f"csv:{tmp_path / 'a'}", "--logger",
                           f"csv:{tmp_path / 'b'}")
    assert code == 0, err
    assert_csv_matches_store(tmp_path / "a", results)
    assert_csv_matches_store(tmp_path / "b", results)


@pytest.mark.slow  # Ray's start and its workers' imports
@pytest.mark.timeout(300)
def test_csv_from_ray_tasks(tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    pytest.importorskip("ray", reason="the 'ray' extra is not installed")
    results = tmp_path / "results"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "ray", "--workers", "2", "--no-leaderboard", "--quiet",
                           "--logger", f"csv:{tmp_path / 'csv'}")
    assert code == 0, err
    assert_csv_matches_store(tmp_path / "csv", results)


def test_skipped_runs_are_not_streamed_and_a_rerun_replaces_the_copy(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results, logs = tmp_path / "results", tmp_path / "csv"
    argv = ["run", tiny_suite, "--results", results, "--executor", "serial",
            "--no-leaderboard", "--quiet"]
    assert run_cli(capsys, *argv, "--logger", f"csv:{logs}")[0] == 0
    code, out, _ = run_cli(capsys, *argv, "--logger", f"csv:{tmp_path / 'later'}")
    assert code == 0 and "2 skipped (finished earlier)" in out
    assert not (tmp_path / "later").exists()
    marker = next(logs.iterdir()) / "left-from-the-first-run"
    marker.write_text("x")
    code, out, err = run_cli(capsys, *argv, "--logger", f"csv:{logs}", "--rerun-before",
                             "2999-01-01")
    assert code == 0, err
    assert "2 rerun (had finished before the rerun time)" in out
    assert not marker.exists()
    assert_csv_matches_store(logs, results)  # one point per metric, not two


def test_tensorboard_event_files_hold_the_store_values(tiny_suite: Path, tmp_path: Path,
                                                       capsys) -> None:  # noqa: ANN001
    pytest.importorskip("tensorboard", reason="the 'tensorboard' extra is not installed")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    results, logs = tmp_path / "results", tmp_path / "tb"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "serial", "--no-leaderboard", "--quiet", "--logger",
                           f"tensorboard:{logs}")
    assert code == 0, err
    runs, metrics, curves = stored(results)
    for run in runs:
        events = EventAccumulator(str(experiment_dir(logs, run["run_id"])))
        events.Reload()
        tags = set(events.Tags()["scalars"])
        for name, value in metrics[run["run_id"]].items():
            assert name in tags, name
            assert [e.value for e in events.Scalars(name)] == [pytest.approx(value, rel=1e-6, nan_ok=True)]
        for step, name, value in curves[run["run_id"]]:
            at_step = [e.value for e in events.Scalars(name) if e.step == step]
            assert at_step == [pytest.approx(value, rel=1e-6, abs=1e-6, nan_ok=True)], (name, step)


@pytest.mark.parametrize(("module", "value", "message"), [
    ("wandb", "wandb:bellwether-test",
     "error: --logger wandb:PROJECT: needs the 'wandb' package; install it with pip install "
     "\"bellwether[wandb]\""),
    ("mlflow", "mlflow:sqlite:///mlflow.db",
     "error: --logger mlflow:URI: needs the 'mlflow'"),  # and 'omegaconf' where it is missing
    ("tensorboard", "tensorboard:tb",
     "error: --logger tensorboard:DIR: needs the 'tensorboard' package; install it with pip "
     "install \"bellwether[tensorboard]\""),
])
def test_a_missing_package_exits_2_before_any_run(module: str, value: str, message: str,
                                                  tiny_suite: Path, tmp_path: Path, capsys,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    monkeypatch.setitem(sys.modules, module, None)  # as if not installed
    monkeypatch.chdir(tmp_path)
    results = tmp_path / "results"
    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--logger",
                             "csv:csv", "--logger", value)
    assert code == 2
    assert " ".join(err.split()).startswith(message), err
    assert err.rstrip().endswith(f'pip install "bellwether[{module}]"'), err
    assert not results.exists() and not (tmp_path / "csv").exists()
    assert out == ""


@pytest.mark.parametrize(("command", "value", "message"), [
    ("run", "tensorboard", "error: --logger: given 'tensorboard'; allowed: BACKEND:TARGET, "
                           "one of csv:DIR, tensorboard:DIR, wandb:PROJECT, mlflow:URI"),
    ("run", "tb:runs", "error: --logger: given 'tb:runs': unknown backend 'tb'"),
    ("run", "csv:", "error: --logger: given 'csv:': no DIR; allowed: csv:DIR"),
    ("compare", "neptune:x", "error: --logger: given 'neptune:x': unknown backend 'neptune'"),
])
def test_a_bad_value_exits_2_with_a_located_message(command: str, value: str, message: str,
                                                    tiny_suite: Path, tmp_path: Path,
                                                    capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    extra = ["--baseline", tmp_path / "none.json"] if command == "compare" else []
    code, _, err = run_cli(capsys, command, tiny_suite, "--results", results, *extra,
                           "--logger", value)
    assert code == 2
    assert " ".join(err.split()).startswith(message), err
    assert not results.exists()


@pytest.mark.parametrize("method", ["log_scalar", "_create_experiment"])
def test_a_logger_that_raises_does_not_fail_or_lose_the_run(
        method: str, tiny_suite: Path, tmp_path: Path, capsys,  # noqa: ANN001
        caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(self: CSVLogger, *args: object, **kwargs: object) -> None:
        raise OSError("disk full (from the test)")

    monkeypatch.setattr(CSVLogger, method, fail)  # when logging, or already when opening
    results = tmp_path / "results"
    with caplog.at_level(logging.WARNING, logger="harness.runner.loggers"):
        code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results,
                                 "--executor", "serial", "--no-leaderboard", "--quiet",
                                 "--logger", f"csv:{tmp_path / 'csv'}")
    assert code == 0, err
    assert "2 runs: 2 ok" in out
    runs, metrics, _ = stored(results)
    assert [r["status"] for r in runs] == ["ok", "ok"]
    assert all(metrics[r["run_id"]] for r in runs)
    warnings = [r.getMessage() for r in caplog.records if "not streamed" in r.getMessage()]
    assert len(warnings) == 2
    assert "not streamed (OSError: disk full (from the test)); the store has it" in warnings[0]


PLUGIN_SUITE = """
[suite]
name = "logged"
seeds = [0]

[budget]
frames = 300
eval_episodes = 1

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
min = -1000.0
margin = 1.0
"""


def test_the_pytest_plugin_streams_to_a_relative_dir(pytester: pytest.Pytester) -> None:
    suite = pytester.path / "logged.toml"
    suite.write_text(PLUGIN_SUITE)
    outcome = pytester.runpytest("-p", "no:cacheprovider", "--bellwether-executor", "serial",
                                 "--bellwether-results", "results", "--bellwether-logger",
                                 "csv:logs", suite)
    outcome.assert_outcomes(passed=1)
    assert_csv_matches_store(pytester.path / "logs", pytester.path / "results")


def test_a_bad_plugin_logger_is_a_usage_error(pytester: pytest.Pytester) -> None:
    suite = pytester.path / "logged.toml"
    suite.write_text(PLUGIN_SUITE)
    outcome = pytester.runpytest("-p", "no:cacheprovider", "--bellwether-results", "results",
                                 "--bellwether-logger", "csvv:logs", suite)
    assert outcome.ret == pytest.ExitCode.USAGE_ERROR
    outcome.stderr.fnmatch_lines(["*--bellwether-logger: given 'csvv:logs': unknown backend "
                                  "'csvv' (did you mean 'csv'?)*"])
    assert not (pytester.path / "results").exists()
