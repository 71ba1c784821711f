"""SQLite results store (WAL), schema-versioned; see docs/design.md "Store schema".

Within one suite run only the driver process writes. A run's rows are written in one
transaction, so a killed suite never leaves half a run. Several ``bellwether run``s may share
one store: each claims a run in the ``claims`` table before it starts it
(``harness.runner.claims``), and writers wait up to :data:`BUSY_TIMEOUT_S` for each other.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.record import RunRecord

SCHEMA_VERSION = 1
STORE_FILENAME = "bellwether.sqlite"
BUSY_TIMEOUT_S = 60.0
"""How long a write waits for another process's write transaction before it fails."""

_SCHEMA = """
create table if not exists meta (key text primary key, value text not null);
create table if not exists runs (
    run_id text primary key, suite text not null, env text not null, agent text not null,
    attack text not null default 'none', defense text not null default 'none',
    seed integer not null, spec_json text not null,
    status text not null check (status in ('ok', 'failed', 'diverged')),
    error text, started_at text, finished_at text, provenance_json text not null
);
create table if not exists metrics (
    run_id text not null references runs(run_id) on delete cascade,
    name text not null, value real, primary key (run_id, name)
);
create table if not exists curves (
    run_id text not null references runs(run_id) on delete cascade,
    step integer not null, name text not null, value real
);
create index if not exists curves_run on curves(run_id, name, step);
create table if not exists arrays (
    run_id text not null references runs(run_id) on delete cascade,
    name text not null, shape_json text not null, values_json text not null,
    primary key (run_id, name)
);
"""
# ``arrays`` is optional within schema version 1: it is created when missing, so stores
# without it open unchanged and readers that do not know it ignore it.

_CLAIMS_SCHEMA = """
create table if not exists claims (
    run_id text primary key, host text not null, pid integer not null, owner text not null,
    started_at text not null, heartbeat_at text not null
)
"""
# ``claims`` is schema version 1 too, and created by the first claim rather than on open, so
# that opening a store to read it (``bellwether leaderboard``) leaves the file as it was.

RUN_TABLES = {"metrics": 1, "curves": 2, "arrays": 1}
"""The tables that hold a run's rows besides ``runs`` → how many columns after ``run_id``
name a row (``name``; ``step, name``; ``name``)."""


@dataclass(frozen=True)
class Claim:
    """A process's hold on a run it is running (a row of ``claims``).

    Attributes:
        run_id: the run.
        host: the claiming machine's host name.
        pid: the claiming process on ``host``.
        owner: a token unique to one suite run of that process.
        started_at: when the run was claimed (ISO 8601, UTC).
        heartbeat_at: when the owner last said it is alive (ISO 8601, UTC).
    """

    run_id: str
    host: str
    pid: int
    owner: str
    started_at: str
    heartbeat_at: str


@dataclass(frozen=True)
class StoredRun:
    """One run's rows exactly as the store holds them, for copying between stores.

    ``run`` is the ``runs`` row in column order; ``rows`` maps each of :data:`RUN_TABLES`
    to its rows of the run, sorted.
    """

    run: tuple[Any, ...]
    rows: dict[str, list[tuple[Any, ...]]]

    @property
    def run_id(self) -> str:
        return str(self.run[0])

    def describe(self) -> str:
        """``suite: env / agent / attack / defense, seed N``."""
        suite, env, agent, attack, defense, seed = (
            self.run[_RUN_COLUMN[name]]
            for name in ("suite", "env", "agent", "attack", "defense", "seed"))
        return f"{suite}: {env} / {agent} / {attack} / {defense}, seed {seed}"

    def difference(self, other: StoredRun) -> str | None:
        """The first thing that differs from ``other``, in words; None when both are equal."""
        for name, column in _RUN_COLUMN.items():
            if self.run[column] != other.run[column]:
                return f"{name} {_short(self.run[column])} vs {_short(other.run[column])}"
        for table, key_columns in RUN_TABLES.items():
            mine, theirs = self.rows[table], other.rows[table]
            if mine != theirs:
                first = min(set(mine) ^ set(theirs), key=repr, default=None)
                key = () if first is None else first[1:1 + key_columns]
                where = f" at {', '.join(map(str, key))}" if key else ""
                return f"{table}{where} ({len(mine)} vs {len(theirs)} rows)"
        return None


_RUN_COLUMN = {name: i for i, name in enumerate(
    ("run_id", "suite", "env", "agent", "attack", "defense", "seed", "spec_json", "status",
     "error", "started_at", "finished_at", "provenance_json"))}


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class StoreError(RuntimeError):
    """The store cannot be opened or written (a newer schema version, a file that is not a
    store, an unwritable folder); the message names the file."""


class Store:
    """The results database at ``<results>/bellwether.sqlite``.

    Opening checks, before anything is written, that the file is an SQLite database holding a
    Bellwether store of a schema version this code reads (or an empty/new file).

    Args:
        path: the database file. Its folder is created when ``create`` is true.
        create: create the file and schema when missing; otherwise a missing file raises.
        readonly: open an existing store for reading only (nothing is written to it, not
            even its schema; ``create`` is ignored).

    Raises:
        StoreError: the file is missing (``create=False``), not an SQLite database, another
            program's database, from a newer Bellwether, or cannot be created or written.
    """

    def __init__(self, path: str | Path, *, create: bool = True, readonly: bool = False) -> None:
        self.path = Path(path)
        create = create and not readonly
        if not self.path.is_file() and not create:
            raise StoreError(f"{self.path}: no results store here (run a suite first)")
        try:
            if create:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            target = f"{self.path.absolute().as_uri()}?mode=ro" if readonly else self.path
            self._con = sqlite3.connect(target, isolation_level=None, timeout=BUSY_TIMEOUT_S,
                                        uri=readonly)
        except (OSError, sqlite3.Error) as exc:
            raise StoreError(f"{self.path}: cannot create or open the results store ({exc}); "
                             "check that its folder is a writable directory") from None
        try:
            self._check_existing()  # reads only: a refused file is left byte for byte as it was
            if readonly:
                if not self._tables():
                    raise StoreError(f"{self.path}: not a Bellwether results store: it holds "
                                     "no tables")
                return
            self._con.execute("pragma foreign_keys = on")
            self._con.execute("pragma journal_mode = wal")
            self._init_schema()
        except sqlite3.OperationalError as exc:
            self._con.close()
            raise StoreError(f"{self.path}: cannot write the results store ({exc})") from None
        except sqlite3.DatabaseError as exc:
            self._con.close()
            raise StoreError(f"{self.path}: not a Bellwether results store: the file is not a "
                             f"readable SQLite database ({exc}); move it away or use another "
                             "--results folder") from None
        except StoreError:
            self._con.close()
            raise

    @classmethod
    def in_results(cls, results_dir: str | Path, *, create: bool = True,
                   readonly: bool = False) -> Store:
        return cls(Path(results_dir) / STORE_FILENAME, create=create, readonly=readonly)

    def _tables(self) -> set[str]:
        return {row[0] for row in self._con.execute(
            "select name from sqlite_master where type = 'table'")}

    @property
    def schema_version(self) -> int:
        """The ``schema_version`` of ``meta``."""
        return int(self._con.execute(
            "select value from meta where key = 'schema_version'").fetchone()[0])

    def _check_existing(self) -> None:
        """Refuse a database that is not a store of a schema version this code reads."""
        tables = self._tables()
        if not tables:
            return  # a new (or empty) file
        row = None
        if "meta" in tables:
            row = self._con.execute("select value from meta where key='schema_version'").fetchone()
        if row is None:
            raise StoreError(
                f"{self.path}: not a Bellwether results store: it has tables "
                f"{', '.join(sorted(tables))} but no schema_version in a meta table; move it "
                "away or use another --results folder")
        try:
            version = int(row[0])
        except ValueError:
            raise StoreError(f"{self.path}: not a Bellwether results store: schema_version "
                             f"is {row[0]!r}, not an integer") from None
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: store schema version {version} is newer than this Bellwether "
                f"supports ({SCHEMA_VERSION}); upgrade Bellwether or use another --results folder")

    def _init_schema(self) -> None:
        with self._transaction():
            for statement in _SCHEMA.split(";"):
                if statement.strip():
                    self._con.execute(statement)
            self._con.execute("insert or ignore into meta(key, value) values ('schema_version', ?)",
                              (str(SCHEMA_VERSION),))

    def _transaction(self) -> _Transaction:
        return _Transaction(self._con)

    def close(self) -> None:
        self._con.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writing -------------------------------------------------------------------------

    def write_record(self, record: RunRecord) -> None:
        """Insert or replace one run with its metrics, curves and arrays, in one transaction.

        Raises:
            ValueError: an array is not a rectangular nested list of numbers (nothing of the
                run is written).
            StoreError: SQLite refused the write (disk full, folder made read-only, locked
                by another writer); nothing of the run is written.
        """
        try:
            self._write_record(record)
        except sqlite3.OperationalError as exc:
            raise StoreError(f"{self.path}: cannot write run {record.run_id} ({exc})") from None

    def _write_record(self, record: RunRecord) -> None:
        with self._transaction():
            self._con.execute("delete from metrics where run_id = ?", (record.run_id,))
            self._con.execute("delete from curves where run_id = ?", (record.run_id,))
            self._con.execute("delete from arrays where run_id = ?", (record.run_id,))
            self._con.execute(
                "insert or replace into runs values (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (record.run_id, record.suite, record.env, record.agent, record.attack,
                 record.defense, record.seed, record.spec_json, record.status, record.error,
                 record.started_at, record.finished_at,
                 json.dumps(record.provenance, sort_keys=True)))
            self._con.executemany(
                "insert into metrics values (?,?,?)",
                [(record.run_id, k, _finite_or_none(v)) for k, v in sorted(record.metrics.items())])
            self._con.executemany(
                "insert into curves values (?,?,?,?)",
                [(record.run_id, int(s), n, _finite_or_none(v)) for s, n, v in record.curves])
            self._con.executemany(
                "insert into arrays values (?,?,?,?)",
                [(record.run_id, name, *_array_json(values))
                 for name, values in sorted(record.arrays.items())])

    def write_metrics(self, run_id: str, metrics: dict[str, float]) -> None:
        """Add or replace derived metrics of an existing run (cross-run metrics)."""
        with self._transaction():
            self._con.executemany(
                "insert or replace into metrics values (?,?,?)",
                [(run_id, k, _finite_or_none(v)) for k, v in sorted(metrics.items())])

    def write_stored_runs(self, runs: Iterable[StoredRun]) -> None:
        """Insert or replace runs with their rows exactly as another store held them, all in
        one transaction (``bellwether merge``)."""
        try:
            with self._transaction():
                for run in runs:
                    for table in RUN_TABLES:
                        self._con.execute(f"delete from {table} where run_id = ?",
                                          (run.run_id,))
                    self._con.execute(
                        f"insert or replace into runs ({', '.join(_RUN_COLUMN)}) values "
                        f"({','.join('?' * len(_RUN_COLUMN))})", run.run)
                    for table, rows in run.rows.items():
                        columns = _TABLE_COLUMNS[table]
                        self._con.executemany(
                            f"insert into {table} ({', '.join(columns)}) values "
                            f"({','.join('?' * len(columns))})", rows)
        except sqlite3.OperationalError as exc:
            raise StoreError(f"{self.path}: cannot write the merged runs ({exc})") from None

    # -- claims (harness.runner.claims) ------------------------------------------------------

    def take_claim(self, claim: Claim, may_take_over: Callable[[Claim], bool]
                   ) -> tuple[bool, Claim | None]:
        """Claim ``claim.run_id`` for ``claim.owner`` in one write transaction, unless another
        owner holds it and ``may_take_over(its claim)`` is false.

        Returns:
            Whether the claim is now ``claim``'s, and the claim held before (None if none).
        """
        with self._transaction():
            self._con.execute(_CLAIMS_SCHEMA)
            row = self._con.execute("select * from claims where run_id = ?",
                                    (claim.run_id,)).fetchone()
            held = Claim(*row) if row is not None else None
            if held is not None and held.owner != claim.owner and not may_take_over(held):
                return False, held
            self._con.execute("insert or replace into claims values (?,?,?,?,?,?)",
                              (claim.run_id, claim.host, claim.pid, claim.owner,
                               claim.started_at, claim.heartbeat_at))
            return True, held

    def refresh_claims(self, owner: str, heartbeat_at: str) -> list[str]:
        """Set ``heartbeat_at`` of every claim ``owner`` holds; returns their run ids."""
        with self._transaction():
            self._con.execute(_CLAIMS_SCHEMA)
            self._con.execute("update claims set heartbeat_at = ? where owner = ?",
                              (heartbeat_at, owner))
            return [row[0] for row in self._con.execute(
                "select run_id from claims where owner = ? order by run_id", (owner,))]

    def release_claims(self, owner: str, run_ids: Iterable[str] | None = None) -> int:
        """Drop ``owner``'s claims on ``run_ids`` (all of its claims when None); claims that
        another owner took over stay. Returns how many were dropped."""
        if "claims" not in self._tables():
            return 0
        with self._transaction():
            if run_ids is None:
                return self._con.execute("delete from claims where owner = ?", (owner,)).rowcount
            return sum(self._con.execute("delete from claims where owner = ? and run_id = ?",
                                         (owner, run_id)).rowcount for run_id in run_ids)

    def claims(self) -> list[Claim]:
        """Every claim, sorted by run id ([] for a store that never had one)."""
        if "claims" not in self._tables():
            return []
        return [Claim(*row) for row in self._con.execute(
            "select * from claims order by run_id")]

    # -- reading -------------------------------------------------------------------------

    def status_of(self, run_ids: Iterable[str]) -> dict[str, str]:
        """Status of each of ``run_ids`` that the store holds."""
        return self._column_of("status", run_ids)

    def finished_at_of(self, run_ids: Iterable[str]) -> dict[str, str | None]:
        """``finished_at`` (ISO 8601) of each of ``run_ids`` that the store holds."""
        return self._column_of("finished_at", run_ids)

    def _column_of(self, column: str, run_ids: Iterable[str]) -> dict[str, Any]:
        ids = list(run_ids)
        out: dict[str, Any] = {}
        for i in range(0, len(ids), 500):
            chunk = ids[i:i + 500]
            marks = ",".join("?" * len(chunk))
            out.update(self._con.execute(
                f"select run_id, {column} from runs where run_id in ({marks})", chunk).fetchall())
        return out

    def runs(self) -> list[dict[str, Any]]:
        """All runs as dicts of the ``runs`` columns, sorted by (suite, env, agent, attack,
        defense, seed, run_id)."""
        cur = self._con.execute(
            "select * from runs order by suite, env, agent, attack, defense, seed, run_id")
        cols = [c[0] for c in cur.description]
        return [dict(zip(cols, row)) for row in cur.fetchall()]

    def metrics(self) -> dict[str, dict[str, float]]:
        """``run_id -> {metric name: value}``; NaN where the stored value is NULL."""
        out: dict[str, dict[str, float]] = {}
        for run_id, name, value in self._con.execute(
                "select run_id, name, value from metrics order by run_id, name"):
            out.setdefault(run_id, {})[name] = float("nan") if value is None else float(value)
        return out

    def curves(self) -> dict[str, list[tuple[int, str, float]]]:
        """``run_id -> [(step, name, value), ...]`` sorted by name then step."""
        out: dict[str, list[tuple[int, str, float]]] = {}
        for run_id, step, name, value in self._con.execute(
                "select run_id, step, name, value from curves order by run_id, name, step"):
            out.setdefault(run_id, []).append(
                (int(step), name, float("nan") if value is None else float(value)))
        return out

    def arrays(self) -> dict[str, dict[str, np.ndarray]]:
        """``run_id -> {array name: float64 array of its stored shape}``; NaN where the stored
        value is null."""
        out: dict[str, dict[str, np.ndarray]] = {}
        for run_id, name, shape_json, values_json in self._con.execute(
                "select run_id, name, shape_json, values_json from arrays order by run_id, name"):
            flat = [np.nan if v is None else v for v in json.loads(values_json)]
            out.setdefault(run_id, {})[name] = np.array(flat, dtype=np.float64).reshape(
                json.loads(shape_json))
        return out

    def stored_runs(self) -> dict[str, StoredRun]:
        """``run_id -> StoredRun``: every run's rows exactly as stored (no NaN decoding)."""
        runs = {row[0]: StoredRun(tuple(row), {t: [] for t in RUN_TABLES})
                for row in self._con.execute(
                    f"select {', '.join(_RUN_COLUMN)} from runs order by run_id")}
        for table, columns in _TABLE_COLUMNS.items():
            for row in self._con.execute(f"select {', '.join(columns)} from {table} "
                                         f"order by {', '.join(columns)}"):
                if row[0] in runs:
                    runs[row[0]].rows[table].append(tuple(row))
        return runs


_TABLE_COLUMNS = {"metrics": ("run_id", "name", "value"),
                  "curves": ("run_id", "step", "name", "value"),
                  "arrays": ("run_id", "name", "shape_json", "values_json")}


class _Transaction:
    def __init__(self, con: sqlite3.Connection) -> None:
        self._con = con

    def __enter__(self) -> None:
        self._con.execute("begin immediate")

    def __exit__(self, exc_type: object, *rest: object) -> None:
        self._con.execute("rollback" if exc_type else "commit")


def _array_json(values: list[Any]) -> tuple[str, str]:
    """``(shape_json, values_json)`` of a rectangular nested list: the shape and the row-major
    flat values, non-finite ones as null (JSON has no NaN)."""
    array = np.asarray(values, dtype=np.float64)  # ragged or non-numeric input raises here
    flat = [_finite_or_none(v) for v in array.ravel().tolist()]
    return json.dumps(list(array.shape)), json.dumps(flat)


def _finite_or_none(value: float) -> float | None:
    value = float(value)
    return value if value == value and abs(value) != float("inf") else None
