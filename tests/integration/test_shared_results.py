"""Several ``bellwether run``s on one results folder (run claims), ``run --shard`` and
``bellwether merge``, end to end."""

from __future__ import annotations

import json
import os
import re
import socket
import sqlite3
import subprocess
import sys
import threading
from datetime import datetime, timezone
from pathlib import Path

import pytest

from harness.cli import main
from harness.record import RunRecord
from harness.runner import run_suite
from harness.store import STORE_FILENAME, Claim, Store
from harness.suite import expand, load_suite

from conftest import TINY_SUITE

# the conftest's tiny suite with four seeds, so that two processes have runs to share
SHARED = TINY_SUITE.replace('name = "tiny"', 'name = "shared"').replace(
    "seeds = [0, 1]", "seeds = [0, 1, 2, 3]")
assert 'name = "shared"' in SHARED and "seeds = [0, 1, 2, 3]" in SHARED

ATTACK = """
[[attack]]
id = "reward_flip"
params = { rate = 0.1 }
"""


def _command() -> list[str]:
    script = Path(sys.executable).with_name("bellwether")
    return [str(script)] if script.exists() else [sys.executable, "-m", "harness"]


def _rows(results: Path) -> list[tuple[str, str, str]]:
    con = sqlite3.connect(results / STORE_FILENAME)
    try:
        return con.execute("select run_id, status, started_at from runs order by run_id"
                           ).fetchall()
    finally:
        con.close()


def _ok_count(summary: str) -> int:
    match = re.search(r"(\d+) ok", summary)
    return int(match[1]) if match else 0


@pytest.mark.timeout(300)
def test_two_processes_on_one_results_folder_train_every_run_once(write_suite) -> None:  # noqa: ANN001
    suite = write_suite(SHARED, "shared.toml")
    results = suite.parent / "results"
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    argv = [*_command(), "run", str(suite), "--results", str(results), "--executor", "serial",
            "--quiet", "--checkpoint-every", "100"]
    processes = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=env) for _ in range(2)]
    outputs = [p.communicate(timeout=280) for p in processes]
    for process, (out, err) in zip(processes, outputs):
        assert process.returncode == 0, err
        assert "failed" not in out, out
    # each process counts as ok only the runs it trained: together, each run once
    assert sum(_ok_count(out) for out, _ in outputs) == 4, outputs
    assert [status for _, status, _ in _rows(results)] == ["ok"] * 4
    assert not [p for p in (results / "checkpoints").iterdir()]  # no checkpoint, no temporary
    assert not list(results.rglob("*.partial"))
    with Store.in_results(results) as store:
        assert store.claims() == []


def _held_elsewhere(store: Store, run_id: str) -> None:
    """A claim on ``run_id`` by a live process of this host (this one) and another owner."""
    now = datetime.now(timezone.utc).isoformat()
    assert store.take_claim(Claim(run_id, socket.gethostname(), os.getpid(), "elsewhere",
                                  now, now), lambda _: False)[0]


def test_a_run_claimed_by_a_live_process_is_left_to_it_and_counted(write_suite) -> None:  # noqa: ANN001
    specs = expand(load_suite(write_suite(SHARED.replace("[0, 1, 2, 3]", "[0, 1]"))))
    with Store(write_suite("", "x").parent / "results" / STORE_FILENAME) as store:
        _held_elsewhere(store, specs[0].run_id)
        outcome = run_suite(specs, store, executor="serial")
        assert outcome.summary() == ("2 runs: 1 ok, 1 running elsewhere (claimed by another "
                                     "process)")
        assert outcome.running_elsewhere == [specs[0].run_id]
        assert set(store.status_of(s.run_id for s in specs)) == {specs[1].run_id}
        assert [c.owner for c in store.claims()] == ["elsewhere"]  # not this run's to drop


def test_with_wait_a_run_held_elsewhere_is_run_once_its_claim_is_released(
        write_suite) -> None:  # noqa: ANN001
    specs = expand(load_suite(write_suite(SHARED.replace("[0, 1, 2, 3]", "[0]"))))
    with Store(write_suite("", "x").parent / "results" / STORE_FILENAME) as store:
        _held_elsewhere(store, specs[0].run_id)
        # the other process gives up without storing the run (a Ctrl-C)
        def give_up_elsewhere() -> None:
            with Store(store.path) as theirs:
                theirs.release_claims("elsewhere")

        release = threading.Timer(1.0, give_up_elsewhere)
        release.start()
        try:
            outcome = run_suite(specs, store, executor="serial", wait_for_others=True)
        finally:
            release.join()
        assert outcome.summary() == "1 runs: 1 ok"
        assert store.status_of([specs[0].run_id]) == {specs[0].run_id: "ok"}


def test_with_wait_a_run_stored_by_the_other_process_is_counted_done_elsewhere(
        write_suite, tmp_path: Path) -> None:  # noqa: ANN001
    specs = expand(load_suite(write_suite(SHARED.replace("[0, 1, 2, 3]", "[0]"))))
    with Store.in_results(tmp_path / "other") as other:
        run_suite(specs, other, executor="serial")
        [stored] = _records(other)
    with Store(tmp_path / "results" / STORE_FILENAME) as store:
        _held_elsewhere(store, specs[0].run_id)

        def finish_elsewhere() -> None:
            with Store(store.path) as theirs:
                theirs.write_record(stored)
                theirs.release_claims("elsewhere")

        finisher = threading.Timer(1.0, finish_elsewhere)
        finisher.start()
        try:
            outcome = run_suite(specs, store, executor="serial", wait_for_others=True)
        finally:
            finisher.join()
        assert outcome.summary() == "1 runs: 1 done elsewhere (by another process)"
        assert outcome.records == []


def _records(store: Store) -> list[RunRecord]:
    """The store's runs as records (for writing into another store as another process would)."""
    metrics, curves, arrays = store.metrics(), store.curves(), store.arrays()
    return [RunRecord(
        run_id=r["run_id"], suite=r["suite"], env=r["env"], agent=r["agent"],
        attack=r["attack"], defense=r["defense"], seed=r["seed"], spec_json=r["spec_json"],
        status=r["status"], error=r["error"], started_at=r["started_at"],
        finished_at=r["finished_at"], provenance=json.loads(r["provenance_json"]),
        metrics=metrics.get(r["run_id"], {}), curves=curves.get(r["run_id"], []),
        arrays={k: v.tolist() for k, v in arrays.get(r["run_id"], {}).items()})
        for r in store.runs()]


def _without_costs(csv_text: str) -> list[str]:
    """The leaderboard CSV's lines but those of cost/* metrics (its metric column)."""
    return [line for line in csv_text.splitlines()
            if not line.split(",")[5].startswith("cost/")]


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.timeout(300)
def test_two_shards_merged_give_the_leaderboard_of_one_full_run(
        write_suite, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = write_suite(SHARED.replace("[0, 1, 2, 3]", "[0, 1]") + ATTACK, "sharded.toml")
    common = ("--executor", "serial", "--quiet")
    code, out, err = run_cli(capsys, "run", suite, "--results", tmp_path / "full", *common)
    assert code == 0 and "4 runs: 4 ok" in out, err
    counts = []
    for shard in ("1/2", "2/2"):
        code, out, err = run_cli(capsys, "run", suite, "--results", tmp_path / shard[0],
                                 "--shard", shard, "--no-leaderboard", *common)
        assert code == 0, err
        counts.append(_ok_count(out))
    assert counts == [2, 2]  # each seed's clean and attacked runs stay together
    code, out, err = run_cli(capsys, "merge", tmp_path / "merged", tmp_path / "1",
                             tmp_path / "2")
    assert code == 0, err
    assert "4 runs added, 0 held already" in out
    code, _, err = run_cli(capsys, "leaderboard", "--results", tmp_path / "merged")
    assert code == 0, err
    merged = (tmp_path / "merged" / "leaderboard" / "leaderboard.csv").read_bytes()
    # byte for byte what one store holding the shards' runs gives, written run by run as a
    # single process writes them
    with Store.in_results(tmp_path / "one") as one:
        for shard in ("1", "2"):
            with Store.in_results(tmp_path / shard) as store:
                for stored in _records(store):
                    one.write_record(stored)
    code, _, err = run_cli(capsys, "leaderboard", "--results", tmp_path / "one")
    assert code == 0, err
    assert (tmp_path / "one" / "leaderboard" / "leaderboard.csv").read_bytes() == merged
    # and what the full run gives, but for the cost/* rows (wall-clock timings, which differ
    # between any two runs of a suite); the attack/* cross-run metrics are there in both
    full = (tmp_path / "full" / "leaderboard" / "leaderboard.csv").read_text()
    assert ",attack/" in full
    assert _without_costs(merged.decode()) == _without_costs(full)

    # the full run's store and a shard hold the same run ids with other records (other
    # start times): refused, naming both stores, and nothing written
    before = (tmp_path / "merged" / STORE_FILENAME).read_bytes()
    code, out, err = run_cli(capsys, "merge", tmp_path / "merged", tmp_path / "full")
    assert code == 2 and out == ""
    assert str(tmp_path / "merged" / STORE_FILENAME) in err
    assert str(tmp_path / "full" / STORE_FILENAME) in err
    assert (tmp_path / "merged" / STORE_FILENAME).read_bytes() == before


@pytest.mark.parametrize("shard", ["0/2", "3/2", "2", "one/two"])
def test_a_bad_shard_exits_2_naming_the_option_and_writes_nothing(
        shard: str, write_suite, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    suite = write_suite(SHARED, "shared.toml")
    code, out, err = run_cli(capsys, "run", suite, "--results", tmp_path / "results",
                             "--shard", shard, "--executor", "serial", "--quiet")
    assert code == 2 and out == ""
    assert f"error: --shard: given {shard!r}" in err
    assert "allowed: I/N with integers 1 <= I <= N" in err
    assert not (tmp_path / "results").exists()


def test_merge_without_a_source_store_exits_2_and_writes_nothing(
        tmp_path: Path, capsys) -> None:  # noqa: ANN001
    code, _, err = run_cli(capsys, "merge", tmp_path / "dest", tmp_path / "nowhere")
    assert code == 2
    assert f"{tmp_path / 'nowhere' / STORE_FILENAME}: no results store here" in err
    assert not (tmp_path / "dest").exists()
