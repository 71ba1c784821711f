"""The SQLite results store: the schema of docs/design.md "Store schema", round trips,
replacement, atomic writes."""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from harness.record import RunRecord
from harness.store import SCHEMA_VERSION, STORE_FILENAME, Store, StoreError

# docs/design.md "Store schema": these columns, in this order.
RUNS_COLUMNS = ["run_id", "suite", "env", "agent", "attack", "defense", "seed", "spec_json",
                "status", "error", "started_at", "finished_at", "provenance_json"]
METRICS_COLUMNS = ["run_id", "name", "value"]
CURVES_COLUMNS = ["run_id", "step", "name", "value"]
META_COLUMNS = ["key", "value"]


def record(run_id: str = "r1", *, seed: int = 0, status: str = "ok", error: str | None = None,
           metrics: dict[str, float] | None = None,
           curves: list[tuple[int, str, float]] | None = None,
           attack: str = "none") -> RunRecord:
    return RunRecord(
        run_id=run_id, suite="s", env="fake/corridor", agent="dqn", attack=attack,
        defense="none", seed=seed, spec_json='{"seed": %d}' % seed, status=status, error=error,
        started_at="2024-01-01T00:00:00+00:00", finished_at="2024-01-01T00:01:00+00:00",
        provenance={"versions": {"torch": "x"}, "python": "3.11"},
        metrics={"return/train": 1.0, "return/test": 0.5} if metrics is None else metrics,
        curves=[(0, "train/loss", 2.0), (100, "train/loss", 1.0),
                (100, "train/episode_return", 0.25)] if curves is None else curves)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store(tmp_path / "results" / STORE_FILENAME) as opened:
        yield opened


def raw(store: Store) -> sqlite3.Connection:
    """A second connection to the same file, to read what was really committed."""
    return sqlite3.connect(store.path)


def columns(con: sqlite3.Connection, table: str) -> list[str]:
    return [row[1] for row in con.execute(f"pragma table_info({table})")]


def test_schema_has_the_design_tables_and_columns(store: Store) -> None:
    con = raw(store)
    tables = {row[0] for row in con.execute("select name from sqlite_master where type='table'")}
    assert {"runs", "metrics", "curves", "meta"} <= tables
    assert columns(con, "runs") == RUNS_COLUMNS
    assert columns(con, "metrics") == METRICS_COLUMNS
    assert columns(con, "curves") == CURVES_COLUMNS
    assert columns(con, "meta") == META_COLUMNS
    pk = [row[1] for row in con.execute("pragma table_info(runs)") if row[5]]
    assert pk == ["run_id"]
    con.close()


def test_meta_holds_the_schema_version_and_the_journal_is_wal(store: Store) -> None:
    con = raw(store)
    assert con.execute("select value from meta where key='schema_version'").fetchone() == \
        (str(SCHEMA_VERSION),)
    assert con.execute("pragma journal_mode").fetchone()[0].lower() == "wal"
    con.close()


def test_in_results_puts_the_file_in_the_results_folder(tmp_path: Path) -> None:
    with Store.in_results(tmp_path / "new" / "folder") as opened:
        assert opened.path == tmp_path / "new" / "folder" / "bellwether.sqlite"
    assert opened.path.is_file()


def test_status_must_be_one_of_the_three(store: Store) -> None:
    con = raw(store)
    with pytest.raises(sqlite3.IntegrityError):
        con.execute("insert into runs values ('x','s','e','a','none','none',0,'{}','running',"
                    "null,null,null,'{}')")
    con.close()


def test_write_record_then_read_back(store: Store) -> None:
    rec = record(status="failed", error="RuntimeError: boom", attack="reward_flip")
    store.write_record(rec)
    [run] = store.runs()
    assert run == {
        "run_id": "r1", "suite": "s", "env": "fake/corridor", "agent": "dqn",
        "attack": "reward_flip", "defense": "none", "seed": 0, "spec_json": '{"seed": 0}',
        "status": "failed", "error": "RuntimeError: boom",
        "started_at": "2024-01-01T00:00:00+00:00", "finished_at": "2024-01-01T00:01:00+00:00",
        "provenance_json": run["provenance_json"]}
    assert json.loads(run["provenance_json"]) == rec.provenance
    assert store.metrics() == {"r1": {"return/train": 1.0, "return/test": 0.5}}
    # sorted by name, then step
    assert store.curves() == {"r1": [(100, "train/episode_return", 0.25),
                                     (0, "train/loss", 2.0), (100, "train/loss", 1.0)]}


def test_records_are_committed_for_other_connections(store: Store) -> None:
    store.write_record(record())
    con = raw(store)
    assert con.execute("select count(*) from runs").fetchone() == (1,)
    assert con.execute("select count(*) from metrics").fetchone() == (2,)
    assert con.execute("select count(*) from curves").fetchone() == (3,)
    con.close()


def test_runs_are_sorted_by_their_labels_and_seed(store: Store) -> None:
    for run_id, seed in (("b", 2), ("a", 0), ("c", 1)):
        store.write_record(record(run_id, seed=seed))
    assert [r["seed"] for r in store.runs()] == [0, 1, 2]


def test_rewriting_a_run_replaces_its_metrics_and_curves(store: Store) -> None:
    store.write_record(record(status="failed", error="boom", metrics={"a": 1.0, "b": 2.0}))
    store.write_record(record(status="ok", metrics={"a": 5.0}, curves=[(7, "train/loss", 0.5)]))
    con = raw(store)
    assert con.execute("select count(*) from runs").fetchone() == (1,)
    assert con.execute("select count(*) from metrics").fetchone() == (1,)
    assert con.execute("select count(*) from curves").fetchone() == (1,)
    con.close()
    assert store.runs()[0]["status"] == "ok"
    assert store.runs()[0]["error"] is None
    assert store.metrics() == {"r1": {"a": 5.0}}
    assert store.curves() == {"r1": [(7, "train/loss", 0.5)]}


def test_rewriting_one_run_keeps_the_others(store: Store) -> None:
    store.write_record(record("r1"))
    store.write_record(record("r2", seed=1, metrics={"x": 3.0}))
    store.write_record(record("r1", metrics={"x": 4.0}, curves=[]))
    assert store.metrics() == {"r1": {"x": 4.0}, "r2": {"x": 3.0}}
    assert set(store.curves()) == {"r2"}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_values_are_null_and_read_as_nan(store: Store, bad: float) -> None:
    store.write_record(record(metrics={"gap/normalized": bad, "return/test": 1.0},
                              curves=[(5, "train/loss", bad)]))
    con = raw(store)
    assert con.execute("select value from metrics where name='gap/normalized'").fetchone() == \
        (None,)
    assert con.execute("select value from curves").fetchone() == (None,)
    con.close()
    assert math.isnan(store.metrics()["r1"]["gap/normalized"])
    assert store.metrics()["r1"]["return/test"] == 1.0
    [(step, name, value)] = store.curves()["r1"]
    assert (step, name) == (5, "train/loss") and math.isnan(value)


def test_write_metrics_adds_and_replaces_derived_metrics(store: Store) -> None:
    store.write_record(record(metrics={"return/test": 1.0, "attack/impact": 0.0}))
    store.write_metrics("r1", {"attack/impact": 0.25, "attack/brr": float("nan")})
    metrics = store.metrics()["r1"]
    assert metrics["return/test"] == 1.0
    assert metrics["attack/impact"] == 0.25
    assert math.isnan(metrics["attack/brr"])


def test_newer_schema_version_raises_naming_the_version(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILENAME
    Store(path).close()
    con = sqlite3.connect(path)
    con.execute("update meta set value = ? where key = 'schema_version'",
                (str(SCHEMA_VERSION + 41),))
    con.commit()
    con.close()
    with pytest.raises(StoreError) as info:
        Store(path)
    assert str(SCHEMA_VERSION + 41) in str(info.value)
    assert str(path) in str(info.value)


def test_reopening_keeps_the_runs_and_the_version(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILENAME
    with Store(path) as first:
        first.write_record(record())
    with Store(path, create=False) as again:
        assert [r["run_id"] for r in again.runs()] == ["r1"]
        con = raw(again)
        assert con.execute("select count(*) from meta where key='schema_version'").fetchone() \
            == (1,)
        con.close()


def test_create_false_on_a_missing_file_raises_and_creates_nothing(tmp_path: Path) -> None:
    path = tmp_path / "nowhere" / STORE_FILENAME
    with pytest.raises(StoreError) as info:
        Store(path, create=False)
    assert str(path) in str(info.value)
    assert not path.exists()
    assert not path.parent.exists()


def test_a_file_that_is_not_a_database_is_a_store_error(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILENAME
    path.write_bytes(b"this is not sqlite, just some bytes " * 50)
    with pytest.raises(StoreError):
        Store(path)


def test_a_write_that_fails_midway_leaves_no_partial_run(store: Store) -> None:
    store.write_record(record("keep"))
    # The runs row and the metrics go in first; the curve step is too large for SQLite's
    # 64-bit integer, so the last statement of the transaction raises.
    broken = record("broken", curves=[(0, "train/loss", 1.0), (2**70, "train/loss", 2.0)])
    with pytest.raises((OverflowError, sqlite3.Error, StoreError)):
        store.write_record(broken)
    con = raw(store)
    assert con.execute("select count(*) from runs where run_id='broken'").fetchone() == (0,)
    assert con.execute("select count(*) from metrics where run_id='broken'").fetchone() == (0,)
    assert con.execute("select count(*) from curves where run_id='broken'").fetchone() == (0,)
    con.close()
    assert "broken" not in store.status_of(["broken"])
    # the store is still usable and the earlier run is untouched
    store.write_record(record("after"))
    assert [r["run_id"] for r in store.runs()] == ["after", "keep"]
    assert store.metrics()["keep"] == {"return/train": 1.0, "return/test": 0.5}


def test_a_failed_rewrite_keeps_the_previous_version_of_the_run(store: Store) -> None:
    store.write_record(record("r1", metrics={"x": 1.0}))
    with pytest.raises((OverflowError, sqlite3.Error, StoreError)):
        store.write_record(record("r1", metrics={"x": 2.0}, curves=[(2**70, "c", 0.0)]))
    assert store.metrics() == {"r1": {"x": 1.0}}
    assert len(store.curves()["r1"]) == 3


def test_status_of_reports_only_stored_runs(store: Store) -> None:
    store.write_record(record("a", status="ok"))
    store.write_record(record("b", status="failed", error="x"))
    store.write_record(record("c", status="diverged", error="nan"))
    assert store.status_of(["a", "b", "c", "missing"]) == {"a": "ok", "b": "failed",
                                                         "c": "diverged"}
    assert store.status_of([]) == {}
    assert store.status_of(iter(["b"])) == {"b": "failed"}


def test_status_of_handles_more_ids_than_one_sql_statement_binds(store: Store) -> None:
    store.write_record(record("r-700"))
    ids = [f"r-{i}" for i in range(1200)]
    assert store.status_of(ids) == {"r-700": "ok"}
