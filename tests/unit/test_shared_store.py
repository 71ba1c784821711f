"""Several processes on one results folder: atomic files, run claims, shards, store merges."""

from __future__ import annotations

import math
import os
import socket
import sqlite3
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest

from harness.atomic import write_atomically
from harness.merge import MergeError, merge_stores
from harness.record import RunRecord
from harness.runner.claims import RunClaims, owner_gone
from harness.runner.shard import group_key, parse_shard, shard_specs
from harness.store import SCHEMA_VERSION, STORE_FILENAME, Claim, Store
from harness.suite import expand, load_suite

NOW = datetime(2026, 1, 1, 12, 0, tzinfo=timezone.utc)


def record(run_id: str, *, seed: int = 0, loss: float = 1.0) -> RunRecord:
    return RunRecord(
        run_id=run_id, suite="s", env="fake/corridor", agent="dqn", attack="none",
        defense="none", seed=seed, spec_json='{"seed": %d}' % seed, status="ok", error=None,
        started_at="2024-01-01T00:00:00+00:00", finished_at="2024-01-01T00:01:00+00:00",
        provenance={"python": "3.11"}, metrics={"return/test": 0.5, "return/train": math.nan},
        curves=[(0, "train/loss", 2.0), (100, "train/loss", loss)],
        arrays={"roc": [[0.0, 0.0], [1.0, 1.0]]})


def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(done.stdout)


# -- atomic files ---------------------------------------------------------------------------


def test_an_atomic_write_replaces_the_file_through_a_temporary_of_this_process(
        tmp_path: Path) -> None:
    path = tmp_path / "board.csv"
    path.write_text("old")
    seen: list[Path] = []

    def write(partial: Path) -> None:
        seen.append(partial)
        partial.write_text("new")
        assert path.read_text() == "old"  # readers see one whole version

    write_atomically(path, write)
    assert path.read_text() == "new"
    assert seen[0].parent == tmp_path and str(os.getpid()) in seen[0].name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["board.csv"]


def test_two_atomic_writes_of_one_path_use_different_temporary_files(tmp_path: Path) -> None:
    names: list[str] = []
    for _ in range(2):
        write_atomically(tmp_path / "x.pt", lambda partial: (names.append(partial.name),
                                                             partial.write_bytes(b"1")))
    assert names[0] != names[1]


def test_a_failed_atomic_write_keeps_the_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "x.pt"
    path.write_bytes(b"old")

    def write(partial: Path) -> None:
        partial.write_bytes(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_atomically(path, write)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.pt"]


# -- claims -----------------------------------------------------------------------------------


def claim(pid: int, heartbeat: datetime, host: str = "here") -> Claim:
    return Claim("r1", host, pid, "other", heartbeat.isoformat(), heartbeat.isoformat())


def test_a_claim_of_a_live_process_with_a_fresh_heartbeat_is_held() -> None:
    assert not owner_gone(claim(os.getpid(), NOW), host="here", now=NOW + timedelta(seconds=5),
                          stale_after_s=120)


def test_a_claim_of_a_dead_process_on_this_host_is_gone_at_once() -> None:
    assert owner_gone(claim(dead_pid(), NOW), host="here", now=NOW, stale_after_s=120)


def test_a_claim_from_another_host_is_gone_only_when_its_heartbeat_expired() -> None:
    far = claim(dead_pid(), NOW, host="elsewhere")  # its pid means nothing here
    assert not owner_gone(far, host="here", now=NOW + timedelta(seconds=119), stale_after_s=120)
    assert owner_gone(far, host="here", now=NOW + timedelta(seconds=121), stale_after_s=120)


def test_a_run_claimed_by_a_live_owner_is_refused_and_by_a_dead_one_taken_over(
        tmp_path: Path) -> None:
    with Store(tmp_path / STORE_FILENAME) as store:
        with RunClaims(store) as first, RunClaims(store) as second:
            assert first.take("r1") is None
            held = second.take("r1")
            assert held is not None and held.owner == first.owner
            assert held.pid == os.getpid() and held.host == socket.gethostname()
        assert store.claims() == []  # leaving releases every claim
        now = datetime.now(timezone.utc).isoformat()
        store.take_claim(Claim("r1", socket.gethostname(), dead_pid(), "dead", now, now),
                         lambda _: False)
        with RunClaims(store) as taker:
            assert taker.take("r1") is None
            assert [c.owner for c in store.claims()] == [taker.owner]


def test_the_heartbeat_refreshes_the_claims_held(tmp_path: Path) -> None:
    with Store(tmp_path / STORE_FILENAME) as store, \
            RunClaims(store, heartbeat_s=0.05) as claims:
        claims.take("r1")
        before = store.claims()[0].heartbeat_at
        deadline = datetime.now(timezone.utc) + timedelta(seconds=10)
        while store.claims()[0].heartbeat_at == before:
            assert datetime.now(timezone.utc) < deadline, "no heartbeat"
            time.sleep(0.01)
        assert store.claims()[0].started_at == before


def test_a_store_that_never_had_a_claim_has_no_claims_table(tmp_path: Path) -> None:
    # opening to read (the leaderboard) must leave a store as it was
    with Store(tmp_path / STORE_FILENAME) as store:
        assert store.claims() == []
    con = sqlite3.connect(tmp_path / STORE_FILENAME)
    tables = {row[0] for row in con.execute("select name from sqlite_master")}
    con.close()
    assert "claims" not in tables


# -- shards -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "expected"), [("1/1", (1, 1)), ("2/3", (2, 3)),
                                                (" 3 / 3 ", (3, 3))])
def test_a_shard_is_i_of_n(text: str, expected: tuple[int, int]) -> None:
    assert parse_shard(text) == expected


@pytest.mark.parametrize("text", ["0/2", "3/2", "1/0", "-1/2", "1", "a/b", "1/2/3", ""])
def test_a_shard_out_of_range_or_malformed_says_what_is_allowed(text: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_shard(text)
    assert repr(text) in str(info.value)
    assert "allowed: I/N with integers 1 <= I <= N" in str(info.value)


ATTACKED_SUITE = """
[suite]
name = "sharded"
seeds = [0, 1, 2]

[budget]
frames = 400

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"

[[attack]]
id = "reward_flip"
params = { rate = 0.1 }
"""


def test_shards_split_the_runs_and_keep_each_attacked_run_with_its_clean_run(
        write_suite) -> None:  # noqa: ANN001
    specs = expand(load_suite(write_suite(ATTACKED_SUITE)))
    assert len(specs) == 6
    for count in (1, 2, 3, 4, 7):
        shards = [shard_specs(specs, i, count) for i in range(1, count + 1)]
        ids = [s.run_id for shard in shards for s in shard]
        assert sorted(ids) == sorted(s.run_id for s in specs)  # disjoint, complete
        sizes = [len(shard) for shard in shards]
        assert max(sizes) - min(sizes) <= 2  # one group of two runs at most
        for shard in shards:
            seeds = [s.seed for s in shard]
            assert all(seeds.count(seed) == 2 for seed in seeds)  # clean and attacked together
    # a shard depends on the run ids only: the order of the specs does not matter
    assert {s.run_id for s in shard_specs(specs[::-1], 1, 2)} == \
        {s.run_id for s in shard_specs(specs, 1, 2)}
    clean = [s for s in specs if s.attack is None]
    assert all(group_key(s) == s.run_id for s in clean)


# -- merges -----------------------------------------------------------------------------------


def make_store(folder: Path, *records: RunRecord) -> Path:
    with Store.in_results(folder) as store:
        for one in records:
            store.write_record(one)
    return folder


def test_a_merge_copies_every_run_once_with_its_rows_as_stored(tmp_path: Path) -> None:
    a = make_store(tmp_path / "a", record("r1"), record("r2", seed=1))
    b = make_store(tmp_path / "b", record("r2", seed=1), record("r3", seed=2))
    result = merge_stores(tmp_path / "dest", [a, b])
    assert result.added == ["r1", "r2", "r3"] and result.already == []
    with Store.in_results(tmp_path / "dest") as merged, Store.in_results(a) as first:
        assert set(merged.stored_runs()) == {"r1", "r2", "r3"}
        assert merged.stored_runs()["r1"] == first.stored_runs()["r1"]
        assert math.isnan(merged.metrics()["r1"]["return/train"])
    again = merge_stores(tmp_path / "dest", [b])
    assert again.added == [] and again.already == ["r1", "r2", "r3"]


def test_a_run_that_differs_between_stores_is_refused_naming_both_and_nothing_is_written(
        tmp_path: Path) -> None:
    a = make_store(tmp_path / "a", record("r1"), record("r2", seed=1))
    b = make_store(tmp_path / "b", record("r2", seed=1, loss=0.5))
    dest = make_store(tmp_path / "dest", record("r0"))
    before = (dest / STORE_FILENAME).read_bytes()
    with pytest.raises(MergeError) as info:
        merge_stores(dest, [a, b])
    message = str(info.value)
    assert "run r2" in message and "seed 1" in message
    assert str(a / STORE_FILENAME) in message and str(b / STORE_FILENAME) in message
    assert "curves at 100, train/loss" in message
    assert (dest / STORE_FILENAME).read_bytes() == before
    with pytest.raises(MergeError, match="differs between"):
        merge_stores(tmp_path / "new", [a, b])
    assert not (tmp_path / "new").exists()


def test_stores_of_different_schema_versions_are_refused(tmp_path: Path) -> None:
    a = make_store(tmp_path / "a", record("r1"))
    old = make_store(tmp_path / "old", record("r2", seed=1))
    con = sqlite3.connect(old / STORE_FILENAME)
    con.execute("update meta set value = ? where key = 'schema_version'",
                (str(SCHEMA_VERSION - 1),))
    con.commit()
    con.close()
    with pytest.raises(MergeError) as info:
        merge_stores(tmp_path / "dest", [a, old])
    assert f"{old / STORE_FILENAME}: version {SCHEMA_VERSION - 1}" in str(info.value)
    assert not (tmp_path / "dest").exists()


def test_a_missing_source_is_refused(tmp_path: Path) -> None:
    a = make_store(tmp_path / "a", record("r1"))
    with pytest.raises(MergeError, match="no results store here"):
        merge_stores(tmp_path / "dest", [a, tmp_path / "nowhere"])
    assert not (tmp_path / "dest").exists()
