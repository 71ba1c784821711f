"""``bellwether merge``: several results stores combined into one (the shards of a CI matrix).

Every run appears once in the merged store, with its rows (``runs``, ``metrics``, ``curves``,
``arrays``) exactly as its source holds them. Everything is checked before anything is
written: a run id whose rows differ between two stores (the destination included) and stores
of different schema versions are refused, and then the destination is left as it was.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from harness.store import SCHEMA_VERSION, STORE_FILENAME, Store, StoredRun, StoreError

log = logging.getLogger(__name__)


class MergeError(ValueError):
    """Stores that cannot be merged; nothing was written."""


@dataclass(frozen=True)
class MergeResult:
    """What a merge did.

    Attributes:
        dest: the destination store file.
        added: run ids copied into ``dest``.
        already: run ids ``dest`` held already, identical in every source that holds them.
    """

    dest: Path
    added: list[str]
    already: list[str]


def store_file(path: Path) -> Path:
    """The store file of ``path``: a results folder (its ``bellwether.sqlite``) or the file
    itself."""
    return path if path.suffix == ".sqlite" or path.is_file() else path / STORE_FILENAME


def merge_stores(dest: Path, sources: Sequence[Path]) -> MergeResult:
    """Copy every run of ``sources`` (results folders or store files) into ``dest`` (one, or
    its folder; created when missing) in one transaction.

    Raises:
        MergeError: a source that is missing or not a results store, stores of different
            schema versions, or a run id whose rows differ between two stores (both named);
            ``dest`` is then not written.
    """
    if not sources:
        raise MergeError("no source stores given; allowed: one or more results folders")
    dest_file = store_file(dest)
    stores: list[tuple[Path, dict[str, StoredRun], int]] = []
    for path in ([dest_file] if dest_file.is_file() else []) + [store_file(s) for s in sources]:
        if not path.is_file():
            raise MergeError(f"{path}: no results store here (run a suite into its folder "
                             "first)")
        try:
            with Store(path, readonly=True) as store:
                stores.append((path, store.stored_runs(), store.schema_version))
        except StoreError as exc:
            raise MergeError(str(exc)) from None
    versions = {version for _, _, version in stores}
    listed = [f"{path}: version {version}" for path, _, version in stores]
    if not dest_file.is_file():  # a new destination is of this Bellwether's version
        versions.add(SCHEMA_VERSION)
        listed.insert(0, f"{dest_file} (new): version {SCHEMA_VERSION}")
    if len(versions) > 1:
        raise MergeError(f"the stores have different schema versions ({'; '.join(listed)}); "
                         "allowed: stores of one schema version (run each shard with one "
                         "Bellwether)")
    held_by: dict[str, tuple[StoredRun, Path]] = {}
    for path, runs, _ in stores:
        for run_id, run in runs.items():
            if run_id not in held_by:
                held_by[run_id] = (run, path)
                continue
            first, first_path = held_by[run_id]
            difference = first.difference(run)
            if difference is not None:
                raise MergeError(
                    f"run {run_id} ({run.describe()}) differs between {first_path} and "
                    f"{path}: {difference}; "
                    "allowed: a run id in several stores only with identical records (keep "
                    "the store whose record is wanted, or delete the run from the other)")
    in_dest = stores[0][1] if dest_file.is_file() else {}
    added = sorted(run_id for run_id in held_by if run_id not in in_dest)
    try:
        with Store(dest_file) as store:
            store.write_stored_runs(held_by[run_id][0] for run_id in added)
    except StoreError as exc:
        raise MergeError(str(exc)) from None
    log.info("merged %d runs into %s", len(added), dest_file)
    return MergeResult(dest_file, added, sorted(in_dest))
