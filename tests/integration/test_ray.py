"""The ``ray`` executor on a local Ray instance (one per module, 2 CPUs): the same metrics as
the process executor, retries of a lost worker exactly as asked, timeouts, and a clean
shutdown of the instance it starts itself."""

from __future__ import annotations

import math
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from harness.cli import main  # noqa: E402
from harness.registry import load_builtin_components  # noqa: E402
from harness.runner import run_suite  # noqa: E402
from harness.runner.executors import TIMEOUT_PREFIX, ray_session  # noqa: E402
from harness.runner.security import MODELS_DIRNAME  # noqa: E402
from harness.store import STORE_FILENAME, Store  # noqa: E402
from harness.suite import expand, load_suite  # noqa: E402

# Ray's start (about 4 s) and its workers' imports put every test here above a few seconds.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
pytest_plugins = ["pytester"]

RUN_TIMEOUT_S = 10.0  # far above a healthy 200-frame run, on a loaded machine


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """One local Ray instance for the module; the executor reuses an initialized Ray, and
    ``ray_session`` shuts down the instance it started."""
    with ray_session(num_cpus=2):
        assert ray.is_initialized()
        yield
    assert not ray.is_initialized()


def without_cost(metrics: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    return {run: {k: v for k, v in values.items() if not k.startswith("cost/")}
            for run, values in metrics.items()}


def test_ray_runs_give_the_metrics_of_the_process_executor(
        local_ray, corridor_suite, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = corridor_suite("ray-vs-process")
    stores = {}
    for executor in ("process", "ray"):
        results = tmp_path / executor
        code = main(["run", str(suite), "--results", str(results), "--executor", executor,
                     "--workers", "2", "--quiet", "--no-leaderboard"])
        assert code == 0, capsys.readouterr().err
        stores[executor] = results
    assert "2 ok" in capsys.readouterr().out
    assert ray.is_initialized()  # the module's instance was used, and left running
    with Store.in_results(stores["process"]) as process, Store.in_results(stores["ray"]) as on_ray:
        assert [r["status"] for r in on_ray.runs()] == ["ok", "ok"]
        assert [r["run_id"] for r in on_ray.runs()] == [r["run_id"] for r in process.runs()]
        metrics = without_cost(on_ray.metrics())
        assert metrics == without_cost(process.metrics())
        assert all(math.isfinite(v["return/test"]) for v in metrics.values())
        assert on_ray.curves() == process.curves()
        run_ids = [r["run_id"] for r in on_ray.runs()]
    # the workers saved the models into the driver's results folder
    assert sorted(p.stem for p in (stores["ray"] / MODELS_DIRNAME).glob("*.pt")) == \
        sorted(run_ids)


FAULTS = """
[[env]]
id = "fake/faulty"
name = "crashes"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ fault = "crash", fault_at_step = 5, tally_dir = "tally/always" }}

[[env]]
id = "fake/faulty"
name = "crashes-once"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ fault = "crash", fault_at_step = 5, tally_dir = "tally/once", max_faults = 1 }}

[[env]]
id = "fake/faulty"
name = "hangs"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ fault = "hang", fault_at_step = 5, hang_s = 120.0 }}
"""


def test_lost_workers_are_retried_as_asked_and_hung_runs_time_out(
        local_ray, corridor_suite, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = corridor_suite("ray-faults", FAULTS.format(), seeds=[0])
    results = tmp_path / "results"
    tally = results / "tally"  # tally_dir is inside the results folder
    code = main(["run", str(suite), "--results", str(results), "--executor", "ray",
                 "--retries", "2", "--run-timeout-s", str(RUN_TIMEOUT_S), "--quiet",
                 "--no-leaderboard"])
    out, err = capsys.readouterr()
    assert code == 1, err
    con = sqlite3.connect(results / STORE_FILENAME)
    rows = {env: (status, error) for env, status, error in
            con.execute("select env, status, error from runs")}
    con.close()
    assert rows["fake/corridor"] == ("ok", None)
    assert rows["crashes-once"] == ("ok", None)
    status, error = rows["crashes"]
    assert status == "failed" and "WorkerCrashedError" in error
    assert "3 attempts (retries = 2)" in error
    status, error = rows["hangs"]
    assert status == "failed" and error.startswith(TIMEOUT_PREFIX)
    # one attempt plus exactly the two retries asked for; the crash-once run crashed once
    assert sorted(p.name for p in (tally / "always").iterdir()) == \
        ["fault-0", "fault-1", "fault-2"]
    assert sorted(p.name for p in (tally / "once").iterdir()) == ["fault-0"]
    assert "4 runs: 2 failed (1 timed out), 2 ok" in out


def test_zero_retries_gives_up_after_one_attempt(local_ray, corridor_suite,
                                                 tmp_path: Path) -> None:  # noqa: ANN001
    tally = tmp_path / "results" / "tally"
    specs = [s for s in expand(load_suite(corridor_suite(
        "ray-no-retry", FAULTS.format(), seeds=[0]))) if s.env.label == "crashes"]
    with Store.in_results(tmp_path / "results") as store:
        outcome = run_suite(specs, store, executor="ray", retries=0)
    [record] = outcome.records
    assert record.status == "failed" and "1 attempts (retries = 0)" in record.error
    assert [p.name for p in (tally / "always").iterdir()] == ["fault-0"]



EXPECT_ANY_RETURN = """
[[expect]]
metric = "return/test"
stat = "mean"
where = { agent = "dqn" }
min = -1000.0
margin = 1.0
"""


def test_the_pytest_plugin_runs_its_suites_on_ray(local_ray, pytester: pytest.Pytester,  # noqa: ANN001
                                                  corridor_suite, tmp_path: Path) -> None:
    # pytester drops the modules its in-process session imported; components imported there
    # would register twice in the next session, so they are imported here first
    load_builtin_components()
    suite = corridor_suite("plugin-on-ray", extra=EXPECT_ANY_RETURN)
    results = tmp_path / "results"
    outcome = pytester.runpytest("-p", "no:cacheprovider", "--bellwether-executor", "ray",
                                 "--bellwether-tier", "smoke", "--bellwether-results",
                                 str(results), str(suite))
    outcome.assert_outcomes(passed=1)
    outcome.stdout.fnmatch_lines(["*plugin-on-ray (tier smoke): 2 runs: 2 ok*"])
    assert ray.is_initialized()  # the module's instance ran them, and is left running
    with Store.in_results(results) as store:
        assert [r["status"] for r in store.runs()] == ["ok", "ok"]
