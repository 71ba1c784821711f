"""The ``bellwether`` command: exit codes, located config errors, the store and leaderboard files.

Most tests call ``harness.cli.main`` in-process (so monkeypatches apply, with the serial
executor); a few go through a real subprocess of the console script.
"""

from __future__ import annotations

import importlib.util

import os
import re
import sqlite3
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest

from harness.agents import DQNAgent
from harness.cli import main
from harness.runner.progress import PROGRESS_INTERVAL_ENV
from harness.store import STORE_FILENAME
from harness.suite import expand, load_suite

ROOT = Path(__file__).resolve().parents[2]
LEADERBOARD_FILES = ("leaderboard.md", "leaderboard.csv", "index.html")


@pytest.fixture(autouse=True)
def _plain_console(monkeypatch: pytest.MonkeyPatch) -> None:
    # As in CI: no terminal width from the environment, so nothing may depend on one.
    monkeypatch.delenv("COLUMNS", raising=False)


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def store_rows(results: Path) -> list[tuple[str, str, str]]:
    con = sqlite3.connect(results / STORE_FILENAME)
    try:
        return con.execute(
            "select run_id, status, finished_at from runs order by run_id").fetchall()
    finally:
        con.close()


def one_line(text: str) -> str:
    return " ".join(text.split())


# -- validate ---------------------------------------------------------------------------------


def test_validate_ok_prints_the_run_count(tiny_suite: Path, capsys) -> None:  # noqa: ANN001
    code, out, err = run_cli(capsys, "validate", tiny_suite)
    assert code == 0, err
    assert "2 runs" in out
    assert str(tiny_suite) in one_line(out)
    assert "'tiny'" in out


BAD_INPUTS = [
    pytest.param('batch_size = 16', 'batch_sizee = 16', "agent[0].params.batch_sizee",
                 "unknown key 'batch_sizee'", id="unknown-key"),
    pytest.param("frames = 400", 'frames = "many"', "budget.frames", "'many' (str)",
                 id="wrong-type"),
    pytest.param('hidden = [16] }', 'hidden = [16] }\ncritic = { id = "mlpp" }', None, None,
                 id="duplicate-key-is-malformed"),
    pytest.param('critic = { id = "mlp", params = { hidden = [16] } }', 'critic = { id = "mlpp" }',
                 "agent[0].critic.id", "did you mean 'mlp'", id="unknown-critic"),
    pytest.param('[[env]]', '[[env]\n', None, "malformed TOML", id="malformed-toml"),
    pytest.param("batch_size = 16", "batch_size = 16, lr = nan", "agent[0].params.lr", "nan",
                 id="nan-param"),
    pytest.param('seeds = [0, 1]', 'seeds = [0, 0]', "suite.seeds", None, id="repeated-seed"),
    pytest.param('split = "iid"', 'split = "idd"', "env[0].split", "did you mean 'iid'",
                 id="unknown-split"),
    pytest.param('seeds = [0, 1]', 'seeds = 0', "suite.seeds",
                 "an integer from 1 to 1000, or a list of distinct non-negative integers",
                 id="zero-seeds"),
    pytest.param('frames = 400', 'frmes = 400', "budget.frmes", "did you mean 'frames'",
                 id="misspelled-required-key"),
    pytest.param("frames = 400", "frames = 400\neval_every = 0", "budget.eval_every",
                 "given 0", id="eval-every-zero"),
    pytest.param("frames = 400", "frames = 400\neval_every = -100", "budget.eval_every",
                 "given -100", id="eval-every-negative"),
    pytest.param("frames = 400", "frames = 400\neval_every = 401", "budget.eval_every",
                 "[1, frames = 400]", id="eval-every-above-frames"),
    pytest.param("frames = 400", "frames = 400\n[budget.tiers.smoke]\neval_every = 10",
                 "budget.tiers.smoke.eval_every", "with [budget] eval_every set",
                 id="tier-eval-every-without-budget-one"),
]


def _bad_suite(tiny_suite: Path, old: str, new: str) -> Path:
    text = tiny_suite.read_text()
    assert old in text
    bad = tiny_suite.with_name("bad.toml")
    bad.write_text(text.replace(old, new, 1))
    return bad


@pytest.mark.parametrize("old, new, path, detail", BAD_INPUTS)
@pytest.mark.parametrize("command", ["validate", "run"])
def test_bad_input_exits_2_naming_file_and_path_and_writes_nothing(
        command: str, old: str, new: str, path: str | None, detail: str | None,
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    bad = _bad_suite(tiny_suite, old, new)
    results = tmp_path / "results"
    extra = ["--results", results, "--executor", "serial"] if command == "run" else []
    code, out, err = run_cli(capsys, command, bad, *extra)
    assert code == 2
    message = one_line(err)
    assert message.startswith(f"error: {bad}: "), err
    if path is not None:
        assert f": {path}: given " in message
    if detail is not None:
        assert detail in message
    assert "allowed" in message
    assert not (results / STORE_FILENAME).exists()
    assert not results.exists()


@pytest.mark.parametrize("damage, detail", [
    (lambda text: text.replace(b'"tiny"', b'"tiny\xff"'), "not UTF-8"),
    (lambda text: text + b"\n[suite.x]\ny = " + b"[" * 2000 + b"]" * 2000 + b"\n",
     "nested at most"),
], ids=["not-utf8", "deep-nesting"])
def test_unreadable_text_exits_2_without_a_traceback_and_writes_nothing(
        damage, detail: str, tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    bad = tiny_suite.with_name("bad.toml")
    bad.write_bytes(damage(tiny_suite.read_bytes()))
    results = tmp_path / "results"
    code, _, err = run_cli(capsys, "run", bad, "--results", results, "--executor", "serial")
    assert code == 2
    assert one_line(err).startswith(f"error: {bad}: <top>: given ")
    assert detail in err and "Traceback" not in err
    assert not results.exists()


def test_a_suite_with_a_byte_order_mark_validates(tiny_suite: Path, capsys) -> None:  # noqa: ANN001
    bom = tiny_suite.with_name("bom.toml")
    bom.write_bytes(b"\xef\xbb\xbf" + tiny_suite.read_bytes())
    code, out, err = run_cli(capsys, "validate", bom)
    assert code == 0, err
    assert "2 runs" in out


def test_a_missing_suite_file_exits_2(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    code, _, err = run_cli(capsys, "run", tmp_path / "nope.toml", "--results", tmp_path / "r")
    assert code == 2
    assert "nope.toml" in err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("workers", ["0", "-3"])
def test_workers_below_one_exits_2(workers: str, tiny_suite: Path, tmp_path: Path,
                                   capsys) -> None:  # noqa: ANN001
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", tmp_path / "r",
                           "--workers", workers)
    assert code == 2
    assert "--workers" in err
    assert not (tmp_path / "r").exists()


def test_results_that_is_a_file_exits_2(tiny_suite: Path, tmp_path: Path,
                                        capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    results.write_text("not a folder")
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "serial")
    assert code == 2
    assert "--results" in err
    assert results.read_text() == "not a folder"


def test_a_store_from_a_newer_bellwether_exits_2(tiny_suite: Path, tmp_path: Path,
                                                 capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    results.mkdir()
    con = sqlite3.connect(results / STORE_FILENAME)
    con.execute("create table meta (key text primary key, value text not null)")
    con.execute("insert into meta values ('schema_version', '999')")
    con.commit()
    con.close()
    for argv in (["run", tiny_suite, "--results", results, "--executor", "serial"],
                 ["leaderboard", "--results", results]):
        code, _, err = run_cli(capsys, *argv)
        assert code == 2, argv
        assert "999" in err
    assert not (results / "leaderboard").exists()


def test_usage_errors_exit_2(capsys) -> None:  # noqa: ANN001
    assert run_cli(capsys, "frobnicate")[0] == 2
    assert run_cli(capsys)[0] == 2
    assert run_cli(capsys, "run", "x.toml", "--executor", "threads")[0] == 2


# -- run and leaderboard ----------------------------------------------------------------------


def test_run_writes_the_store_and_the_leaderboard_and_skips_on_rerun(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results,
                             "--executor", "serial", "--quiet")
    assert code == 0, err
    rows = store_rows(results)
    assert [status for _, status, _ in rows] == ["ok", "ok"]
    assert "2 ok" in out
    for name in LEADERBOARD_FILES:
        assert (results / "leaderboard" / name).is_file(), name
    assert "dqn" in (results / "leaderboard" / "leaderboard.md").read_text()

    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results,
                             "--executor", "serial", "--quiet")
    assert code == 0, err
    assert store_rows(results) == rows  # same runs, same finished_at: nothing re-ran
    assert "2 skipped" in out


def test_only_runs_the_matching_runs_under_the_suites_run_ids(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                             "serial", "--quiet", "--no-leaderboard", "--only", "seed=1",
                             "--only", "agent=dqn")
    assert code == 0, err
    assert "tiny: 1 runs: 1 ok" in out
    [(run_id, status, _)] = store_rows(results)
    seed_1 = [s for s in expand(load_suite(tiny_suite)) if s.seed == 1]
    assert status == "ok" and [s.run_id for s in seed_1] == [run_id]
    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                             "serial", "--quiet", "--no-leaderboard")
    assert code == 0 and "2 runs: 1 ok, 1 skipped (finished earlier)" in out, err


def test_rerun_before_runs_the_runs_finished_before_it_again_once(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    common = ("--results", results, "--executor", "serial", "--quiet", "--no-leaderboard")
    code, _, err = run_cli(capsys, "run", tiny_suite, *common)
    assert code == 0, err
    first = {run_id: finished for run_id, _, finished in store_rows(results)}
    seed_of = {s.run_id: s.seed for s in expand(load_suite(tiny_suite))}
    # finish times have whole seconds: the moment follows the first runs, and the reruns
    # start at or after it
    moment = max(datetime.fromisoformat(f) for f in first.values()) + timedelta(seconds=1)
    while datetime.now(timezone.utc) < moment:
        time.sleep(0.05)
    code, out, err = run_cli(capsys, "run", tiny_suite, *common, "--only", "seed=1",
                             "--rerun-before", moment.isoformat())
    assert code == 0, err
    assert "tiny: 1 runs: 1 ok, 1 rerun (had finished before the rerun time)" in out
    second = {run_id: finished for run_id, _, finished in store_rows(results)}
    for run_id, finished in second.items():
        if seed_of[run_id] == 1:
            assert datetime.fromisoformat(finished) >= moment
        else:
            assert finished == first[run_id]
    # a moment without an offset is UTC; the rerun of seed 1 is newer than it now
    naive = moment.replace(tzinfo=None).isoformat()
    code, out, err = run_cli(capsys, "run", tiny_suite, *common, "--rerun-before", naive)
    assert code == 0, err
    assert "2 runs: 1 ok, 1 rerun (had finished before the rerun time), 1 skipped" in out
    code, out, err = run_cli(capsys, "run", tiny_suite, *common, "--rerun-before", naive)
    assert code == 0 and "2 runs: 2 skipped (finished earlier)" in out, err
    assert all(datetime.fromisoformat(f) >= moment for _, _, f in store_rows(results))


def test_a_bad_rerun_time_exits_2_and_writes_nothing(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results,
                           "--rerun-before", "yesterday")
    assert code == 2
    assert ("--rerun-before: given 'yesterday'; allowed: an ISO 8601 date or date and time"
            in one_line(err))
    assert not results.exists()


@pytest.mark.parametrize(("only", "message"), [
    ("seed=7", "--only: given seed='7'; allowed: seed = one of 0, 1"),
    ("agent=dq", "--only: given agent='dq'; allowed: agent = one of dqn"),
    ("colour=red", "--only: given 'colour=red'; allowed: KEY=VALUE with KEY one of env, agent, "
                   "attack, defense, seed"),
    ("seed", "--only: given 'seed'; allowed: KEY=VALUE"),
])
def test_a_bad_only_filter_exits_2_and_writes_nothing(
        only: str, message: str, tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--only", only)
    assert code == 2
    assert message in one_line(err)
    assert not results.exists()


def test_no_leaderboard_flag_skips_the_files(tiny_suite: Path, tmp_path: Path,
                                             capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "serial", "--quiet", "--no-leaderboard")
    assert code == 0, err
    assert (results / STORE_FILENAME).is_file()
    assert not (results / "leaderboard").exists()


def test_leaderboard_rebuilds_into_out(tiny_suite: Path, tmp_path: Path,
                                       capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    assert run_cli(capsys, "run", tiny_suite, "--results", results, "--executor", "serial",
                   "--quiet")[0] == 0
    before = {n: (results / "leaderboard" / n).read_bytes() for n in LEADERBOARD_FILES}
    out_dir = tmp_path / "elsewhere" / "board"
    code, out, err = run_cli(capsys, "leaderboard", "--results", results, "--out", out_dir)
    assert code == 0, err
    for name in LEADERBOARD_FILES:
        # rebuilt from the store alone: byte-identical to what `run` wrote
        assert (out_dir / name).read_bytes() == before[name], name
    assert str(out_dir) in one_line(out)
    code, _, err = run_cli(capsys, "leaderboard", "--results", results)
    assert code == 0, err
    assert {n: (results / "leaderboard" / n).read_bytes() for n in LEADERBOARD_FILES} == before


def test_leaderboard_writes_the_findings_with_the_suites_run_counts(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    assert run_cli(capsys, "run", tiny_suite, "--results", results, "--executor", "serial",
                   "--quiet", "--no-leaderboard")[0] == 0
    findings = tmp_path / "docs" / "FINDINGS.md"
    code, out, err = run_cli(capsys, "leaderboard", "--results", results, "--findings",
                             findings, "--suites", tiny_suite.parent)
    assert code == 0, err
    assert str(findings) in one_line(out)
    text = findings.read_text()
    # the tiny suite file (suite name "tiny") expands to 2 runs; both are ok; its link is
    # relative to where the findings are written, so it opens from there
    assert "| [`suites/tiny.toml`](../tiny.toml) | 2 | 0 | 2 | 2 | complete |" in text
    assert (findings.parent / "../tiny.toml").resolve() == tiny_suite.resolve()
    assert "## Wall time and frames/s per run type" in text
    assert (results / "leaderboard" / "leaderboard.md").is_file()


def test_an_expected_suite_without_runs_is_listed_as_incomplete(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    assert run_cli(capsys, "run", tiny_suite, "--results", results, "--executor", "serial",
                   "--quiet", "--no-leaderboard")[0] == 0
    suites = tmp_path / "suites"
    suites.mkdir()
    (suites / "tiny.toml").write_text(tiny_suite.read_text())
    later = tiny_suite.read_text().replace('name = "tiny"', 'name = "later"')
    assert 'name = "later"' in later
    (suites / "later.toml").write_text(later)
    findings = tmp_path / "FINDINGS.md"
    code, _, err = run_cli(capsys, "leaderboard", "--results", results, "--findings",
                           findings, "--suites", suites, "--expect", "later",
                           "--expect", "tiny")
    assert code == 0, err
    text = findings.read_text()
    # no run of "later" is stored, yet it is counted: 0 of its 2 runs, and named provisional
    assert "| [`suites/later.toml`](suites/later.toml) | 0 | 0 | 2 | 0 | incomplete |" in text
    assert "| [`suites/tiny.toml`](suites/tiny.toml) | 2 | 0 | 2 | 2 | complete |" in text
    assert "**Provisional:** the store does not hold every run of later (0 of 2 runs ok)" in text
    # without --expect the suite the store has no run of is not mentioned
    code, _, err = run_cli(capsys, "leaderboard", "--results", results, "--findings",
                           findings, "--suites", suites)
    assert code == 0, err
    assert "later" not in findings.read_text()


def test_an_expected_suite_without_a_file_exits_2_and_writes_nothing(
        tiny_suite: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    assert run_cli(capsys, "run", tiny_suite, "--results", results, "--executor", "serial",
                   "--quiet", "--no-leaderboard")[0] == 0
    findings, board = tmp_path / "FINDINGS.md", tmp_path / "board"
    code, _, err = run_cli(capsys, "leaderboard", "--results", results, "--out", board,
                           "--findings", findings, "--suites", tiny_suite.parent,
                           "--expect", "nosuch")
    assert code == 2
    message = one_line(err)
    assert "--expect" in message and "'nosuch'" in message and "allowed" in message
    assert str(tiny_suite.parent / "nosuch.toml") in message
    assert not findings.exists() and not board.exists()


def test_a_bad_bench_file_exits_2_and_writes_nothing(tiny_suite: Path, tmp_path: Path,
                                                     capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    assert run_cli(capsys, "run", tiny_suite, "--results", results, "--executor", "serial",
                   "--quiet", "--no-leaderboard")[0] == 0
    bench = tmp_path / "bench.json"
    bench.write_text('{"frames": 1}')
    findings, board = tmp_path / "FINDINGS.md", tmp_path / "board"
    code, _, err = run_cli(capsys, "leaderboard", "--results", results, "--out", board,
                           "--findings", findings, "--bench", bench)
    assert code == 2
    assert "--bench" in err and str(bench) in one_line(err) and "allowed" in err
    assert not findings.exists() and not board.exists()


def test_leaderboard_without_a_store_exits_2(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = run_cli(capsys, "leaderboard", "--results", empty)
    assert code == 2
    assert "--results" in err and str(empty) in one_line(err)
    assert not (empty / STORE_FILENAME).exists()
    assert list(empty.iterdir()) == []


def test_a_failed_run_exits_1_and_is_stored(
        tiny_suite: Path, tmp_path: Path, capsys,  # noqa: ANN001
        monkeypatch: pytest.MonkeyPatch) -> None:
    original = DQNAgent.update
    calls = {"n": 0}

    def update(self: DQNAgent) -> float:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("boom from the test")
        return original(self)

    monkeypatch.setattr(DQNAgent, "update", update)
    results = tmp_path / "results"
    code, out, err = run_cli(capsys, "run", tiny_suite, "--results", results,
                             "--executor", "serial")
    assert code == 1
    assert sorted(status for _, status, _ in store_rows(results)) == ["failed", "ok"]
    assert "1 failed" in out
    assert "boom from the test" in err  # the progress display names the failure
    # the failed run is listed on the leaderboard, which is still written
    assert (results / "leaderboard" / "index.html").is_file()
    monkeypatch.undo()
    code, out, _ = run_cli(capsys, "run", tiny_suite, "--results", results, "--executor",
                           "serial", "--quiet")
    assert code == 0
    assert [status for _, status, _ in store_rows(results)] == ["ok", "ok"]


# -- list -------------------------------------------------------------------------------------


def test_list_prints_every_kind_and_the_builtins(capsys) -> None:  # noqa: ANN001
    code, out, err = run_cli(capsys, "list")
    assert code == 0, err
    for kind in ("env", "agent", "critic", "regularizer", "attack", "detector"):
        assert f"{kind}s (" in out, kind
    for name in ("dqn", "mlp", "gymnasium/cartpole-physics", "gymnasium/frozenlake-maps",
                 "fake/corridor"):
        assert f"  {name} " in out, name
    # each with its provider: the test families come from the tests' plugin
    assert any("  dqn " in line and "(bellwether " in line for line in out.splitlines())
    assert "n_step = 1" in out  # parameters with their defaults
    assert "env_id (required)" in out  # gymnasium/seeds and gymnasium/params have no default


# -- subprocess -------------------------------------------------------------------------------


def _command() -> list[str]:
    script = Path(sys.executable).with_name("bellwether")
    return [str(script)] if script.exists() else [sys.executable, "-m", "harness"]


def _subprocess(*argv: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    return subprocess.run([*_command(), *map(str, argv)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120, check=False)


def test_console_script_runs_a_suite(tiny_suite: Path, tmp_path: Path) -> None:
    done = _subprocess("run", tiny_suite, "--executor", "serial", "--quiet", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    # the default results folder is ./results
    assert [s for _, s, _ in store_rows(tmp_path / "results")] == ["ok", "ok"]
    assert (tmp_path / "results" / "leaderboard" / "index.html").is_file()
    assert "2 ok" in done.stdout


PROGRESS_LINE = re.compile(r"^progress: ([\d,]+)/([\d,]+) frames \(\d+%\), (-|[\d,]+) frames/s, "
                           r"runs (\d+)/(\d+) done, ETA (-|\d+:\d\d:\d\d)$")


def test_run_with_stderr_in_a_pipe_prints_progress_lines_while_it_runs(
        tiny_suite: Path, tmp_path: Path) -> None:
    suite = tiny_suite.read_text().replace("frames = 400", "frames = 2000")
    tiny_suite.write_text(suite)
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    env[PROGRESS_INTERVAL_ENV] = "0.1"
    with (tmp_path / "stdout.txt").open("w") as stdout:
        process = subprocess.Popen(
            [*_command(), "run", str(tiny_suite), "--executor", "serial", "--no-leaderboard"],
            cwd=tmp_path, env=env, stdout=stdout, stderr=subprocess.PIPE, text=True)
        try:
            seen = []  # (the line, whether the process was still running once it was read)
            assert process.stderr is not None
            for line in process.stderr:
                seen.append((line.rstrip("\n"), process.poll() is None))
            assert process.wait(timeout=120) == 0, "\n".join(text for text, _ in seen)
        finally:
            process.kill()
            process.wait()
    progress = [(PROGRESS_LINE.match(text), running) for text, running in seen]
    assert progress and all(match for match, _ in progress), seen
    frames = [int(m.group(1).replace(",", "")) for m, _ in progress]
    assert frames == sorted(frames) and frames[-1] == 4000
    assert {m.group(2) for m, _ in progress} == {"4,000"}
    # read from the pipe before the run ended: more than one count short of the total
    during = {f for f, (_, running) in zip(frames, progress) if running and 0 < f < 4000}
    assert len(during) >= 2, seen
    assert progress[-1][0].group(0).endswith("runs 2/2 done, ETA 0:00:00")


def test_quiet_prints_no_progress(tiny_suite: Path, tmp_path: Path) -> None:
    done = _subprocess("run", tiny_suite, "--executor", "serial", "--quiet", "--no-leaderboard",
                       cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "progress:" not in done.stderr and "frames" not in done.stderr


def test_a_bad_progress_interval_exits_2_and_writes_nothing(
        tiny_suite: Path, tmp_path: Path, capsys, monkeypatch) -> None:  # noqa: ANN001
    monkeypatch.setenv(PROGRESS_INTERVAL_ENV, "soon")
    code, _, err = run_cli(capsys, "run", tiny_suite, "--results", tmp_path / "r")
    assert code == 2
    assert one_line(err) == (f"error: environment variable {PROGRESS_INTERVAL_ENV}: given "
                             "'soon'; allowed: a number of seconds > 0, e.g. 30")
    assert not (tmp_path / "r").exists()


def test_python_dash_m_harness_reports_a_config_error(tiny_suite: Path, tmp_path: Path) -> None:
    bad = _bad_suite(tiny_suite, 'split = "iid"', 'split = "idd"')
    done = subprocess.run([sys.executable, "-m", "harness", "validate", str(bad)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 2
    assert f"{bad}: env[0].split: given 'idd'" in one_line(done.stderr)
    assert done.stdout == ""


# -- the smoke suite --------------------------------------------------------------------------


def test_the_smoke_suite_runs_end_to_end(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    results = tmp_path / "results"
    code, out, err = run_cli(capsys, "run", ROOT / "suites" / "smoke.toml", "--results",
                             results, "--executor", "serial", "--quiet")
    con = sqlite3.connect(results / STORE_FILENAME)
    rows = con.execute("select env, agent, status, error from runs").fetchall()
    con.close()
    assert [r for r in rows if r[2] != "ok"] == []
    assert code == 0, err
    # 3 envs x 2 agents x (none + 8 attack families) x 1 seed, plus one clean dqn run on each
    # of highway-env and Meta-World when their extras are installed (skipped otherwise)
    extras = [env for env, module in (("highway/highway", "highway_env"),
                                      ("metaworld/ml1-goals", "metaworld"))
              if importlib.util.find_spec(module) is not None]
    assert len(rows) == 3 * 2 * 9 + len(extras)
    assert {r[0] for r in rows} == {"gymnasium/cartpole-physics", "gymnasium/frozenlake-maps",
                                    "fake/corridor", *extras}
    assert {(r[0], r[1]) for r in rows if r[0] in extras} == {(env, "dqn") for env in extras}
    for name in LEADERBOARD_FILES:
        assert (results / "leaderboard" / name).is_file()
