"""Executors: run RunSpecs serially or in a process pool; the driver alone writes the store.

Workers return RunRecords; the driver writes each one in its own transaction as soon as it
arrives, so a killed suite keeps every finished run and never half a run.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from harness.record import RunRecord
from harness.runner.detection import derive_detection_metrics
from harness.runner.run import provenance, run_one
from harness.runner.security import MODELS_DIRNAME, derive_security_metrics
from harness.store import Store
from harness.suite import RunSpec

log = logging.getLogger(__name__)

EXECUTORS = ("serial", "process")


@dataclass
class SuiteOutcome:
    """What happened to each spec of a suite run."""

    skipped: list[str] = field(default_factory=list)
    records: list[RunRecord] = field(default_factory=list)

    @property
    def failed(self) -> list[RunRecord]:
        return [r for r in self.records if r.status != "ok"]

    def summary(self) -> str:
        counts: dict[str, int] = {}
        for record in self.records:
            counts[record.status] = counts.get(record.status, 0) + 1
        parts = [f"{n} {status}" for status, n in sorted(counts.items())]
        if self.skipped:
            parts.append(f"{len(self.skipped)} skipped (finished earlier)")
        total = len(self.records) + len(self.skipped)
        return f"{total} runs: " + (", ".join(parts) if parts else "nothing to do")


def default_workers() -> int:
    """One worker per core: each run uses one torch thread."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def pending_specs(specs: Sequence[RunSpec], store: Store) -> tuple[list[RunSpec], list[str]]:
    """Split ``specs`` into those to run and the ids of finished (``ok``) ones to skip.

    Failed and diverged runs are retried; duplicate specs run once.
    """
    status = store.status_of(s.run_id for s in specs)
    todo, skipped, seen = [], [], set()
    for spec in specs:
        if spec.run_id in seen:
            continue
        seen.add(spec.run_id)
        if status.get(spec.run_id) == "ok":
            skipped.append(spec.run_id)
        else:
            todo.append(spec)
    return todo, skipped


def run_suite(specs: Sequence[RunSpec], store: Store, *, executor: str = "process",
              workers: int | None = None, console: Console | None = None) -> SuiteOutcome:
    """Run every unfinished spec and write each record to ``store`` as it finishes.

    Each run saves its final Q-network under ``<store folder>/models/``; when all runs are
    done, the cross-run ``attack/*`` metrics are derived and written onto the attacked runs
    (``harness.runner.security.derive_security_metrics``).

    Args:
        specs: the expanded suite.
        store: the results store (written by this process only).
        executor: ``serial`` (in this process) or ``process`` (a spawn-started pool).
        workers: pool size for ``process``; default one per core.
        console: where the progress bar goes; quiet when None.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r}; allowed: {', '.join(EXECUTORS)}")
    todo, skipped = pending_specs(specs, store)
    outcome = SuiteOutcome(skipped=skipped)
    models_dir = store.path.parent / MODELS_DIRNAME
    if not todo:
        derive_security_metrics(specs, store, models_dir)
        derive_detection_metrics(specs, store)
        return outcome
    workers = min(workers or default_workers(), len(todo))
    with _ProgressDisplay(todo, console) as display:
        if executor == "serial" or workers == 1:
            for spec in todo:
                record = run_one(spec, models_dir=models_dir,
                                 progress=lambda f, rid=spec.run_id: display.frames(rid, f))
                _finish(record, store, outcome, display)
        else:
            _run_pool(todo, store, workers, outcome, display, models_dir)
    derive_security_metrics(specs, store, models_dir)
    derive_detection_metrics(specs, store)
    return outcome


def _finish(record: RunRecord, store: Store, outcome: SuiteOutcome,
            display: _ProgressDisplay) -> None:
    store.write_record(record)
    outcome.records.append(record)
    display.done(record)


def _run_pool(todo: list[RunSpec], store: Store, workers: int, outcome: SuiteOutcome,
              display: _ProgressDisplay, models_dir: Path) -> None:
    # torchrl switches the start method to spawn on import; say so explicitly, so the pool
    # behaves the same whatever was imported first.
    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager:
        progress_queue = manager.Queue()
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures: dict[Future[RunRecord], RunSpec] = {
                pool.submit(_worker, spec, progress_queue, models_dir): spec for spec in todo}
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                _drain(progress_queue, display)
                for future in finished:
                    _finish(_record_of(future, futures[future]), store, outcome, display)
            _drain(progress_queue, display)


def quiet_torchrl(verbose: bool = False) -> None:
    """torchrl logs every buffer it creates at INFO with its own handler; keep runs quiet."""
    logging.getLogger("torchrl").setLevel(logging.INFO if verbose else logging.WARNING)


def _worker(spec: RunSpec, progress_queue: queue.Queue[tuple[str, int]],
            models_dir: Path) -> RunRecord:
    quiet_torchrl(logging.getLogger().isEnabledFor(logging.INFO))
    return run_one(spec, models_dir=models_dir,
                   progress=lambda frames: progress_queue.put((spec.run_id, frames)))


def _record_of(future: Future[RunRecord], spec: RunSpec) -> RunRecord:
    """The worker's record, or a failed record when the worker itself died."""
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001 - a lost worker fails its run, not the suite
        now = time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime())
        return RunRecord(
            run_id=spec.run_id, suite=spec.suite, env=spec.env.label, agent=spec.agent.label,
            attack=spec.attack_label, defense=spec.defense_label, seed=spec.seed,
            spec_json=spec.canonical_json(), status="failed",
            error=f"worker process failed: {type(exc).__name__}: {exc}", started_at=now,
            finished_at=now, provenance=provenance())


def _drain(progress_queue: queue.Queue[tuple[str, int]], display: _ProgressDisplay) -> None:
    while True:
        try:
            run_id, frames = progress_queue.get_nowait()
        except queue.Empty:
            return
        display.frames(run_id, frames)


class _ProgressDisplay:
    """A rich progress bar: runs done/total, current frames/s, ETA (from frames)."""

    def __init__(self, specs: Sequence[RunSpec], console: Console | None) -> None:
        self._budget = {s.run_id: s.budget.frames for s in specs}
        self._frames: dict[str, int] = {}
        self._runs_total = len(specs)
        self._runs_done = 0
        self._rate = 0.0
        self._last = (time.perf_counter(), 0)
        self._progress: Progress | None = None
        if console is not None:
            self._progress = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("frames  {task.fields[rate]} frames/s  {task.fields[runs]}"),
                TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                console=console, transient=False)
            self._task = self._progress.add_task("runs", total=sum(self._budget.values()),
                                                 rate="-", runs=self._runs_text())

    def _runs_text(self) -> str:
        return f"{self._runs_done}/{self._runs_total} runs done"

    def __enter__(self) -> _ProgressDisplay:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def frames(self, run_id: str, frames: int) -> None:
        self._frames[run_id] = min(frames, self._budget.get(run_id, frames))
        self._refresh()

    def done(self, record: RunRecord) -> None:
        self._frames[record.run_id] = self._budget.get(record.run_id, 0)
        self._runs_done += 1
        if record.status != "ok" and self._progress is not None:
            first_line = (record.error or "").splitlines()[0] if record.error else ""
            self._progress.console.print(
                f"[red]{record.status}[/red] {escape(record.env)} / {escape(record.agent)} / "
                f"seed {record.seed}: {escape(first_line)}", highlight=False)
        self._refresh()

    def _refresh(self) -> None:
        total = sum(self._frames.values())
        now = time.perf_counter()
        then, before = self._last
        if now - then >= 1.0:
            instant = (total - before) / (now - then)
            self._rate = instant if self._rate == 0 else 0.7 * self._rate + 0.3 * instant
            self._last = (now, total)
        if self._progress is not None:
            self._progress.update(self._task, completed=total,
                                  rate=f"{self._rate:,.0f}" if self._rate else "-",
                                  runs=self._runs_text())

