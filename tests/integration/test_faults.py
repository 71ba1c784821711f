"""Faults and bad input: runs that raise, hang, crash their worker or diverge; Ctrl-C; option,
store and results-folder errors; user strings in the leaderboard.

The faults come from the ``fake/faulty`` family (``harness/envs/fake_faulty.py``); a crash
kills the worker process with SIGKILL, so those runs use the ``process`` executor.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness.agents import DQNAgent
from harness.cli import main
from harness.leaderboard import write_leaderboard
from harness.record import RunRecord
from harness.runner import run_suite
from harness.runner.executors import TIMEOUT_PREFIX, SuiteInterrupted
from harness.store import STORE_FILENAME, Store
from harness.suite import expand, load_suite

RUN_TIMEOUT_S = 8.0  # far above a healthy run of FAULTS (about a second), on a loaded machine
# A hang outlives every timeout but ends on its own, so a broken timeout fails the test (the
# run finishes ok) instead of blocking it.

FAULTS = """
[suite]
name = "faults"
seeds = [0]

[budget]
frames = 200
eval_episodes = 1

[[agent]]
name = "dqn"
id = "dqn"
params = {{ learning_starts = 50, batch_size = 16, num_envs = 2 }}
critic = {{ id = "mlp", params = {{ hidden = [16] }} }}

[[env]]
id = "fake/corridor"
name = "healthy"
split = "iid"
train_levels = 2
test_levels = 2

[[env]]
id = "fake/faulty"
name = "raises"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ fault = "raise", fault_at_step = 5 }}

[[env]]
id = "fake/faulty"
name = "hangs"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ fault = "hang", fault_at_step = 5, hang_s = 120.0 }}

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
name = "diverges"
split = "iid"
train_levels = 2
test_levels = 2
params = {{ fault = "nan_reward" }}
"""


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_line(text: str) -> str:
    return " ".join(text.split())


def rows_by_env(results: Path) -> dict[str, tuple[str, str | None]]:
    con = sqlite3.connect(results / STORE_FILENAME)
    try:
        return {env: (status, error) for env, status, error in
                con.execute("select env, status, error from runs")}
    finally:
        con.close()


# -- the fault family -------------------------------------------------------------------------


@pytest.mark.parametrize("params, path, allowed", [
    pytest.param('{ fault = "crsh" }', "env[0].params.fault", "'hang', 'crash'", id="fault"),
    pytest.param('{ fault = "crash", max_faults = 1 }', "env[0].params",
                 "set tally_dir too", id="max-faults-without-tally"),
    pytest.param('{ hang_s = -1.0 }', "env[0].params.hang_s", "greater than 0", id="hang-s"),
    # no suite makes a run write outside its results folder
    pytest.param('{ tally_dir = "/tmp/elsewhere" }', "env[0].params.tally_dir",
                 "a relative path inside the results folder", id="tally-absolute"),
    pytest.param('{ tally_dir = "tally/../../up" }', "env[0].params.tally_dir",
                 "without '..'", id="tally-up"),
])
def test_fault_params_are_validated(params: str, path: str, allowed: str, tiny_suite: Path,
                                    capsys) -> None:  # noqa: ANN001
    bad = tiny_suite.with_name("faulty.toml")
    bad.write_text(tiny_suite.read_text().replace(
        'id = "fake/corridor"', f'id = "fake/faulty"\nparams = {params}'))
    code, _, err = run_cli(capsys, "validate", bad)
    assert code == 2
    assert f"{bad}: {path}: given " in one_line(err) and allowed in one_line(err)


# -- faulty runs under the process executor ---------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_each_fault_is_recorded_with_its_status_and_the_other_runs_finish(
        write_suite, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = write_suite(FAULTS.format(), "faults.toml")
    results = tmp_path / "results"
    tally = results / "tally"  # tally_dir is inside the results folder
    code, out, err = run_cli(capsys, "run", suite, "--results", results, "--workers", "2",
                             "--run-timeout-s", RUN_TIMEOUT_S, "--retries", "1")
    assert code == 1, err
    rows = rows_by_env(results)
    assert set(rows) == {"healthy", "raises", "hangs", "crashes", "crashes-once", "diverges"}
    assert rows["healthy"] == ("ok", None)
    assert rows["crashes-once"] == ("ok", None)  # its worker died once; the retry finished
    status, error = rows["raises"]
    assert status == "failed" and "RuntimeError: fake/faulty: injected fault at step 5" in error
    status, error = rows["hangs"]
    assert status == "failed" and error.startswith(TIMEOUT_PREFIX)
    assert "worker process was killed" in error
    status, error = rows["crashes"]
    assert status == "failed"
    assert "killed by SIGKILL" in error and "2 attempts" in error and "retries = 1" in error
    assert rows["diverges"][0] == "diverged"
    # one attempt plus exactly the one retry asked for
    assert sorted(p.name for p in (tally / "always").iterdir()) == ["fault-0", "fault-1"]
    assert sorted(p.name for p in (tally / "once").iterdir()) == ["fault-0"]
    assert "6 runs: 1 diverged, 3 failed (1 timed out), 2 ok" in out
    page = "\n".join(p.read_text(encoding="utf-8")
                      for p in (results / "leaderboard" / "suites").glob("*.html"))
    assert TIMEOUT_PREFIX in page and "injected fault" in page


# -- Ctrl-C -----------------------------------------------------------------------------------


INTERRUPTIBLE = """
[suite]
name = "long"
seeds = 24

[budget]
frames = 3000
eval_episodes = 1

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 1
test_levels = 1

[[agent]]
name = "dqn"
id = "dqn"
params = { learning_starts = 100, batch_size = 16, num_envs = 2 }
critic = { id = "mlp", params = { hidden = [16] } }
"""


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def _gone(pid: int) -> bool:
    """Exited (a zombie left to its new parent counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return True
    return state in ("Z", "X")


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_sigint_mid_suite_keeps_the_finished_runs_and_exits_130(write_suite,
                                                                 tmp_path: Path) -> None:
    suite = write_suite(INTERRUPTIBLE, "long.toml")
    results = tmp_path / "results"
    script = Path(sys.executable).with_name("bellwether")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "harness"]
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    # SIGINT at its default in the driver, as a command in a terminal has it: a pytest started
    # as a background job of a non-interactive shell ignores SIGINT, and a child would inherit
    # that (Python then installs no KeyboardInterrupt handler). The shim resets it and execs
    # the command in the same process.
    shim = [sys.executable, "-c", "import os, signal, sys; signal.signal(signal.SIGINT, "
            "signal.SIG_DFL); os.execv(sys.argv[1], sys.argv[1:])"]
    driver = subprocess.Popen(
        [*shim, *command, "run", str(suite), "--results", str(results), "--workers", "2",
         "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while _stored(results) == 0:
            assert driver.poll() is None, driver.communicate()
            assert time.monotonic() < deadline, "no run finished in 120 s"
            time.sleep(0.1)
        workers = _children(driver.pid)
        driver.send_signal(signal.SIGINT)
        out, err = driver.communicate(timeout=60)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == 130, err
    con = sqlite3.connect(results / STORE_FILENAME)
    statuses = [s for (s,) in con.execute("select status from runs")]
    assert con.execute("pragma integrity_check").fetchone() == ("ok",)
    con.close()
    assert 1 <= len(statuses) < 24 and set(statuses) == {"ok"}
    [summary] = out.strip().splitlines()
    assert summary.startswith("long: interrupted: 24 runs: ")
    assert f"{len(statuses)} ok, {24 - len(statuses)} not run (interrupted)" in summary
    assert "Traceback" not in err
    assert not (results / "leaderboard").exists()
    deadline = time.monotonic() + 10  # the resource tracker exits after the driver
    while any(not _gone(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert all(_gone(pid) for pid in workers), workers  # no worker outlives the driver


def _stored(results: Path) -> int:
    if not (results / STORE_FILENAME).exists():
        return 0
    try:
        con = sqlite3.connect(results / STORE_FILENAME)
        try:
            return con.execute("select count(*) from runs").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0  # the driver is creating the schema


def test_ctrl_c_in_a_serial_run_stores_what_finished_and_exits_130(
        corridor_suite, tmp_path: Path, capsys,  # noqa: ANN001
        monkeypatch: pytest.MonkeyPatch) -> None:
    suite = corridor_suite("ctrl-c", seeds=[0, 1, 2])
    original = DQNAgent.train
    calls = {"n": 0}

    def train(self: DQNAgent, *args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(DQNAgent, "train", train)
    results = tmp_path / "results"
    code, out, err = run_cli(capsys, "run", suite, "--results", results, "--executor",
                             "serial", "--quiet")
    assert code == 130, err
    assert out.strip() == (f"ctrl-c: interrupted: 3 runs: 1 ok, 2 not run (interrupted); store: "
                           f"{results / STORE_FILENAME} (the same command runs the rest)")
    assert list(rows_by_env(results).values()) == [("ok", None)]
    assert not (results / "leaderboard").exists()

    # the API says the same: the exception carries the partial outcome
    calls["n"] = 0
    specs = expand(load_suite(suite))
    with Store.in_results(tmp_path / "api") as store, \
            pytest.raises(SuiteInterrupted) as info:
        run_suite(specs, store, executor="serial")
    assert [r.status for r in info.value.outcome.records] == ["ok"]
    assert info.value.outcome.interrupted == [s.run_id for s in specs[1:]]


# -- options ----------------------------------------------------------------------------------


BAD_OPTIONS = [
    pytest.param(["--run-timeout-s", "0"], "--run-timeout-s: given 0", id="timeout-zero"),
    pytest.param(["--run-timeout-s", "-5"], "--run-timeout-s: given -5", id="timeout-negative"),
    pytest.param(["--run-timeout-s", "nan"], "--run-timeout-s: given nan", id="timeout-nan"),
    pytest.param(["--run-timeout-s", "inf"], "--run-timeout-s: given inf", id="timeout-inf"),
    pytest.param(["--run-timeout-s", "5", "--executor", "serial"],
                 "--run-timeout-s: given with --executor serial", id="timeout-serial"),
    pytest.param(["--retries", "-1"], "--retries: given -1", id="retries-negative"),
    pytest.param(["--retries", "2", "--executor", "serial"], "--retries: given with --executor "
                 "serial", id="retries-serial"),
    pytest.param(["--cpus-per-run", "0.5"], "--cpus-per-run: given with --executor process",
                 id="cpus-without-ray"),
    pytest.param(["--executor", "ray", "--cpus-per-run", "0"], "--cpus-per-run: given 0",
                 id="cpus-zero"),
    pytest.param(["--address", "127.0.0.1:6379"], "--address: given with --executor process",
                 id="address-without-ray"),
    pytest.param(["--executor", "ray", "--address", "127.0.0.1:6379", "--workers", "2"],
                 "--workers: given with --address", id="workers-with-address"),
    pytest.param(["--workers", "0"], "--workers: given 0", id="workers-zero"),
    pytest.param(["--checkpoint-every", "-1"], "--checkpoint-every: given -1",
                 id="checkpoint-negative"),
]


@pytest.mark.parametrize("command", ["run", "compare"])
@pytest.mark.parametrize("argv, message", BAD_OPTIONS)
def test_a_bad_execution_option_exits_2_and_writes_nothing(
        command: str, argv: list[str], message: str, tiny_suite: Path, tmp_path: Path,
        capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    extra = ["--baseline", tmp_path / "baseline.json"] if command == "compare" else []
    code, _, err = run_cli(capsys, command, tiny_suite, "--results", results, *extra, *argv)
    assert code == 2
    assert one_line(err).startswith(f"error: {message}"), err
    assert "allowed" in err
    assert not results.exists()


def test_run_suite_refuses_a_timeout_it_cannot_enforce(tiny_suite: Path, tmp_path: Path) -> None:
    specs = expand(load_suite(tiny_suite))
    with Store.in_results(tmp_path) as store:
        for kwargs, match in (({"executor": "serial", "run_timeout_s": 5.0}, "cannot be stopped"),
                              ({"run_timeout_s": 0.0}, "seconds > 0"),
                              ({"retries": -1}, "integer >= 0"),
                              ({"cpus_per_run": 2.0}, "executor 'ray'")):
            with pytest.raises(ValueError, match=match):
                run_suite(specs, store, **kwargs)
        assert store.runs() == []


def test_the_ray_executor_without_ray_names_the_extra(tiny_suite: Path, tmp_path: Path,
                                                      capsys,  # noqa: ANN001
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    results = tmp_path / "results"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor", "ray")
    assert code == 2
    assert "--executor ray: the ray executor needs the 'ray' extra: " \
           "pip install 'bellwether[ray]'" in one_line(err)
    assert not results.exists()


# -- the store and the results folder ---------------------------------------------------------


def test_a_corrupt_store_exits_2_naming_the_file_and_is_left_as_it_was(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    results.mkdir()
    store = results / STORE_FILENAME
    garbage = b"definitely not SQLite\x00" * 100
    store.write_bytes(garbage)
    for argv in (["run", tiny_suite, "--results", results, "--executor", "serial"],
                 ["leaderboard", "--results", results]):
        code, _, err = run_cli(capsys, *argv)
        assert code == 2, argv
        message = one_line(err)
        assert f"{store}: not a Bellwether results store" in message
        assert "not a readable SQLite database" in message
    assert store.read_bytes() == garbage
    assert sorted(p.name for p in results.iterdir()) == [STORE_FILENAME]


def test_another_programs_database_is_refused(tiny_suite: Path, tmp_path: Path,
                                              capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    results.mkdir()
    con = sqlite3.connect(results / STORE_FILENAME)
    con.execute("create table runs (id integer primary key, name text)")
    con.commit()
    con.close()
    before = (results / STORE_FILENAME).read_bytes()
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "serial")
    assert code == 2
    assert "not a Bellwether results store: it has tables runs but no schema_version" in \
        one_line(err)
    assert (results / STORE_FILENAME).read_bytes() == before


def test_a_results_path_under_a_file_exits_2(tiny_suite: Path, tmp_path: Path,
                                             capsys) -> None:  # noqa: ANN001
    # Works as root too, where permission bits do not stop writes.
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    results = blocker / "results"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "serial")
    assert code == 2
    assert f"error: --results: {results / STORE_FILENAME}: cannot create or open" in \
        one_line(err)
    assert blocker.read_text() == "x"


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root writes through permission bits")
def test_a_read_only_results_folder_exits_2(tiny_suite: Path, tmp_path: Path,
                                            capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    results.mkdir()
    results.chmod(0o500)
    try:
        code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                               "serial")
    finally:
        results.chmod(0o700)
    assert code == 2
    assert str(results / STORE_FILENAME) in one_line(err)
    assert list(results.iterdir()) == []


def test_an_unwritable_leaderboard_folder_is_a_clear_error(tiny_suite: Path, tmp_path: Path,
                                                           capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    results.mkdir()
    (results / "leaderboard").write_text("in the way")
    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                             "serial", "--quiet")
    assert code == 1  # the runs are stored; only the leaderboard failed
    assert "2 ok" in out
    assert f"error: {results / 'leaderboard'}: cannot write the leaderboard" in one_line(err)
    code, _, err = run_cli(capsys, "leaderboard", "--results", results)
    assert code == 2
    assert "cannot write the leaderboard" in err
    assert (results / "leaderboard").read_text() == "in the way"


# -- user strings in the leaderboard ----------------------------------------------------------


EVIL = '<script>alert("x")</script>'


def test_strings_from_a_suite_are_escaped_in_every_part_of_the_html(tmp_path: Path) -> None:
    # The suite validator refuses "<" in names; a store is still input (it may be edited or
    # come from elsewhere), so the leaderboard escapes whatever it holds.
    with Store.in_results(tmp_path / "results") as store:
        for seed, status in ((0, "ok"), (1, "ok"), (2, "failed")):
            store.write_record(RunRecord(
                run_id=f"r{seed}", suite=f"suite {EVIL}", env=f"env {EVIL}", agent=f"a {EVIL}",
                attack=f"atk {EVIL}", defense=f"def {EVIL}", seed=seed,
                spec_json=json.dumps({"env": {"params": {"label": EVIL}}}),
                status=status, error=None if status == "ok" else f"RuntimeError: {EVIL}",
                started_at="2024-01-01T00:00:00", finished_at="2024-01-01T00:01:00",
                provenance={}, metrics={} if status != "ok" else {
                    "return/train": 1.0 + seed, "return/test": 0.5, f"custom/{EVIL}": 1.0},
                curves=[(100, "train/episode_return", 0.5), (200, "train/episode_return", 1.0)]))
        paths = write_leaderboard(store, tmp_path / "board")
    files = {p.name: p.read_text(encoding="utf-8") for p in paths}
    assert [p.parent.name for p in paths[3:]] == ["suites"]       # one page for the one suite
    assert files["index.html"].lower().count("<script") == 1      # the page's sorting script
    page = paths[3].read_text(encoding="utf-8")
    assert page.lower().count("<script") == 1
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in page
    assert page.count("&lt;script&gt;") >= 6  # suite, env, agent, attack, defense, error, ...
    assert "<script" not in files["leaderboard.md"].lower()
