"""Executors: run RunSpecs serially, in worker processes or on Ray; the driver alone writes
the store.

Workers return RunRecords; the driver writes each one in its own transaction as soon as it
arrives, so an interrupted or killed suite keeps every finished run and never half a run.

- ``serial`` runs every spec in the calling process.
- ``process`` runs them in spawn-started worker processes that the driver supervises: a worker
  that dies (a segfault, the OOM killer) loses only its own run, which is retried ``retries``
  times on a fresh worker; a run still going after ``run_timeout_s`` has its worker killed and
  is recorded ``failed`` with an error that starts with ``timeout:``.
- ``ray`` runs them as Ray tasks (``pip install 'bellwether[ray]'``), each asking for
  ``cpus_per_run`` CPUs, on a local Ray instance or the cluster at ``address``; a task whose
  worker died is submitted again up to ``retries`` times, and a timed-out task is cancelled
  with its worker killed.

A Ctrl-C (SIGINT) stops any of them: workers are killed, what finished is stored, and
:class:`SuiteInterrupted` carries the partial :class:`SuiteOutcome` to the caller.

Each run is claimed in the store before it is handed to a worker (``harness.runner.claims``),
so several suite runs on one store run each run once.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import partial
from pathlib import Path
from typing import Any

from rich.console import Console

from harness.checkpoint import (
    CHECKPOINTS_DIRNAME,
    DEFAULT_CHECKPOINT_FRAMES,
    CheckpointPolicy,
)
from harness.errors import MissingExtraError
from harness.record import RunRecord
from harness.plugins import load_components
from harness.registry import ENVS, load_builtin_components
from harness.runner.claims import ClaimQueue, RunClaims
from harness.runner.detection import derive_detection_metrics
from harness.runner.loggers import LoggerTarget, stream_record
from harness.runner.progress import (
    DEFAULT_PROGRESS_INTERVAL_S,
    ProgressDisplay,
    progress_interval_from_env,
)
from harness.runner.run import provenance, run_one
from harness.runner.security import MODELS_DIRNAME, derive_security_metrics
from harness.store import Store
from harness.suite import RunSpec

log = logging.getLogger(__name__)

EXECUTORS = ("serial", "process", "ray")
DEFAULT_RETRIES = 1
"""Times a run whose worker process died is tried again (``process`` and ``ray``)."""

TIMEOUT_PREFIX = "timeout:"
"""Start of the ``error`` of a run stopped by ``run_timeout_s`` (its status is ``failed``)."""

_POLL_S = 0.25  # how often the driver looks at progress, timeouts and dead workers
_STOP_GRACE_S = 5.0  # how long an idle worker gets to exit before it is killed
_TERMINATE_GRACE_S = 2.0  # how long a busy worker gets to unwind after SIGTERM


@dataclass
class SuiteOutcome:
    """What happened to each spec of a suite run.

    Attributes:
        skipped: run ids that had finished ``ok`` earlier.
        rerun: run ids that had finished ``ok`` before ``rerun_before`` and were run again
            (each is in ``records`` too when its new run finished).
        records: the records of the runs done now, in the order they finished.
        interrupted: run ids left unfinished by a Ctrl-C (nothing of them is stored but
            their last checkpoint).
        unavailable: reason → run ids not run because their env family's packages are not
            installed (``LevelFamily.check_extra``); nothing of them is stored.
        running_elsewhere: run ids left to another live process that had claimed them
            (without ``wait_for_others``); that process stores them.
        done_elsewhere: run id → stored status of the runs that another process finished
            while this suite ran (they are not in ``records``).
    """

    skipped: list[str] = field(default_factory=list)
    rerun: list[str] = field(default_factory=list)
    records: list[RunRecord] = field(default_factory=list)
    interrupted: list[str] = field(default_factory=list)
    unavailable: dict[str, list[str]] = field(default_factory=dict)
    running_elsewhere: list[str] = field(default_factory=list)
    done_elsewhere: dict[str, str] = field(default_factory=dict)

    @property
    def failed(self) -> list[RunRecord]:
        return [r for r in self.records if r.status != "ok"]

    @property
    def timed_out(self) -> list[RunRecord]:
        """The failed runs that were stopped by ``run_timeout_s``."""
        return [r for r in self.records if r.status == "failed"
                and (r.error or "").startswith(TIMEOUT_PREFIX)]

    def summary(self) -> str:
        counts: dict[str, int] = {}
        for record in self.records:
            counts[record.status] = counts.get(record.status, 0) + 1
        parts = [f"{n} {status}" for status, n in sorted(counts.items())]
        if self.timed_out:
            parts = [f"{p} ({len(self.timed_out)} timed out)" if p.endswith(" failed") else p
                     for p in parts]
        resumed = sum("resumed_from_frame" in r.provenance for r in self.records)
        if resumed:
            parts.append(f"{resumed} resumed from a checkpoint")
        if self.rerun:
            parts.append(f"{len(self.rerun)} rerun (had finished before the rerun time)")
        if self.skipped:
            parts.append(f"{len(self.skipped)} skipped (finished earlier)")
        for reason, run_ids in sorted(self.unavailable.items()):
            parts.append(f"{len(run_ids)} skipped ({reason})")
        if self.done_elsewhere:
            not_ok = Counter(s for s in self.done_elsewhere.values() if s != "ok")
            detail = ", ".join(f"{n} {status}" for status, n in sorted(not_ok.items()))
            parts.append(f"{len(self.done_elsewhere)} done elsewhere (by another process"
                         + (f"; {detail})" if detail else ")"))
        if self.running_elsewhere:
            parts.append(f"{len(self.running_elsewhere)} running elsewhere (claimed by "
                         "another process)")
        if self.interrupted:
            parts.append(f"{len(self.interrupted)} not run (interrupted)")
        total = (len(self.records) + len(self.skipped) + len(self.interrupted)
                 + sum(len(ids) for ids in self.unavailable.values())
                 + len(self.done_elsewhere) + len(self.running_elsewhere))
        return f"{total} runs: " + (", ".join(parts) if parts else "nothing to do")


class SuiteInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_suite`: the workers are stopped and every run that finished
    before is stored; ``outcome`` says which (``outcome.interrupted`` lists the rest)."""

    def __init__(self, outcome: SuiteOutcome) -> None:
        super().__init__(outcome.summary())
        self.outcome = outcome


class ExecutorError(RuntimeError):
    """The executor cannot start (e.g. the Ray cluster cannot be reached)."""


def default_workers() -> int:
    """One worker per core: each run uses one torch thread."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def unavailable_specs(specs: Sequence[RunSpec]) -> dict[str, list[str]]:
    """Reason → ids of the specs whose env family cannot build its envs here because an
    extra is not installed (``LevelFamily.check_extra``; e.g. ``highway-env (highway/*)
    needs the 'highway' extra: pip install 'bellwether[highway]'``)."""
    load_builtin_components()
    reasons: dict[str, str] = {}
    for env_id in sorted({s.env.id for s in specs}):
        try:
            ENVS.get(env_id).cls.check_extra()
        except MissingExtraError as exc:
            reasons[env_id] = str(exc)
    out: dict[str, list[str]] = {}
    for spec in specs:
        if spec.env.id in reasons:
            out.setdefault(reasons[spec.env.id], []).append(spec.run_id)
    # duplicate specs are one run, as pending_specs counts them
    return {reason: list(dict.fromkeys(ids)) for reason, ids in out.items()}


def pending_specs(specs: Sequence[RunSpec], store: Store,
                  rerun_before: datetime | None = None
                  ) -> tuple[list[RunSpec], list[str], list[str]]:
    """Split ``specs`` into those to run, the ids of finished (``ok``) ones to skip, and the
    ids of the finished ones to run again (those to run include them).

    Failed and diverged runs are retried; duplicate specs run once. With ``rerun_before``
    (timezone-aware), an ``ok`` run whose ``finished_at`` is earlier is run again.
    """
    ids = [s.run_id for s in specs]
    status = store.status_of(ids)
    finished = store.finished_at_of(ids) if rerun_before is not None else {}
    todo, skipped, rerun, seen = [], [], [], set()
    for spec in specs:
        if spec.run_id in seen:
            continue
        seen.add(spec.run_id)
        if status.get(spec.run_id) != "ok":
            todo.append(spec)
        elif rerun_before is not None and _finished_before(finished.get(spec.run_id),
                                                            rerun_before):
            todo.append(spec)
            rerun.append(spec.run_id)
        else:
            skipped.append(spec.run_id)
    return todo, skipped, rerun


def as_utc(moment: datetime) -> datetime:
    """``moment`` itself when it is timezone-aware, else the same wall time read as UTC."""
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=timezone.utc)


def _finished_before(finished_at: str | None, moment: datetime) -> bool:
    """Whether a stored ``finished_at`` (ISO 8601; UTC when it has no offset) is earlier than
    ``moment``; a run with no finish time counts as earlier."""
    return not finished_at or as_utc(datetime.fromisoformat(finished_at)) < moment


@dataclass(frozen=True)
class _Options:
    """How runs execute (see :func:`run_suite`)."""

    executor: str
    workers: int | None
    run_timeout_s: float | None
    retries: int
    cpus_per_run: float
    address: str | None
    verbose: bool


def run_suite(specs: Sequence[RunSpec], store: Store, *, executor: str = "process",
              workers: int | None = None, console: Console | None = None,
              run_timeout_s: float | None = None, retries: int = DEFAULT_RETRIES,
              cpus_per_run: float = 1.0, address: str | None = None,
              checkpoint_every: int = DEFAULT_CHECKPOINT_FRAMES,
              rerun_before: datetime | None = None,
              wait_for_others: bool = False,
              progress_interval_s: float | None = None,
              loggers: Sequence[LoggerTarget] = ()) -> SuiteOutcome:
    """Run every unfinished spec and write each record to ``store`` as it finishes.

    Specs whose env family needs an extra that is not installed are not run; the outcome
    lists them under ``unavailable`` with the install command.

    Each run saves its final Q-network under ``<store folder>/models/``; when all runs are
    done, the cross-run ``attack/*`` metrics are derived and written onto the attacked runs
    (``harness.runner.security.derive_security_metrics``).

    Args:
        specs: the expanded suite.
        store: the results store (written by this process only).
        executor: ``serial`` (in this process), ``process`` (spawn-started worker processes)
            or ``ray`` (Ray tasks; needs the ``ray`` extra).
        workers: parallel runs for ``process``, CPUs of the local Ray instance for ``ray``;
            default one per core.
        console: where progress goes (``harness.runner.progress``): a rich bar on a
            terminal, a plain line every ``progress_interval_s`` elsewhere; quiet when None.
        run_timeout_s: wall-clock limit of one run, from when its worker starts it; a run
            past it has its worker killed and is recorded ``failed`` (error ``timeout: ...``).
            Not with ``serial``, which cannot stop a run.
        retries: times a run whose worker process died is tried again (``process``, ``ray``).
        cpus_per_run: CPUs each Ray task asks for (``ray`` only).
        address: the Ray cluster to connect to (``ray`` only); default: an already initialized
            Ray, else a local instance that is shut down at the end.
        checkpoint_every: frames between a run's checkpoints in
            ``<store folder>/checkpoints/<run_id>.pt`` (``harness.checkpoint``; 0: none); an
            unfinished run with a checkpoint resumes from it exactly.
        rerun_before: run again, too, the finished (``ok``) specs whose ``finished_at`` is
            earlier than this moment (timezone-aware): each new record replaces the old one
            when the new run ends (a failed new run replaces it too); until then the old
            record stays, so an interrupted rerun loses nothing, and the same call later
            reruns only the runs still older than the moment.
        wait_for_others: wait for the runs that another process claimed
            (``harness.runner.claims``) until it stores them or is gone (then take them over
            and resume them from their checkpoints), instead of leaving them to it.
        progress_interval_s: seconds between plain progress lines; default
            ``BELLWETHER_PROGRESS_INTERVAL_S`` (read only with a ``console``) or 30.
        loggers: TorchRL loggers that get a copy of each run once it is stored
            (``harness.runner.loggers``); one that fails only logs a warning.

    Raises:
        ValueError: an unknown executor or an option it does not take, or a progress
            interval (or, with a ``console``, its variable) that is not seconds > 0.
        SuiteInterrupted: on Ctrl-C, after the workers are stopped.
        ExecutorError, MissingExtraError: Ray cannot start or is not installed.
    """
    options = _Options(executor, workers, run_timeout_s, retries, cpus_per_run, address,
                       logging.getLogger().isEnabledFor(logging.INFO))
    _check_options(options)
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) \
            or checkpoint_every < 0:
        raise ValueError(f"checkpoint_every = {checkpoint_every!r}; allowed: frames >= 0 "
                         "(0: never)")
    if rerun_before is not None and rerun_before.tzinfo is None:
        raise ValueError(f"rerun_before = {rerun_before.isoformat()}; allowed: a "
                         "timezone-aware datetime")
    if progress_interval_s is None:  # the variable matters only where lines are printed
        progress_interval_s = (progress_interval_from_env() if console is not None
                               else DEFAULT_PROGRESS_INTERVAL_S)
    elif not (math.isfinite(progress_interval_s) and progress_interval_s > 0):
        raise ValueError(f"progress_interval_s = {progress_interval_s}; allowed: seconds > 0")
    unavailable = unavailable_specs(specs)
    missing = {run_id for ids in unavailable.values() for run_id in ids}
    specs = [s for s in specs if s.run_id not in missing]
    # before planning: a run whose record changes after this was finished by another process
    finished_before = store.finished_at_of(s.run_id for s in specs)
    todo, skipped, rerun = pending_specs(specs, store, rerun_before)
    outcome = SuiteOutcome(skipped=skipped, rerun=rerun, unavailable=unavailable)
    # absolute: Ray workers do not share the driver's working directory
    models_dir = (store.path.parent / MODELS_DIRNAME).absolute()
    checkpoints = (CheckpointPolicy((store.path.parent / CHECKPOINTS_DIRNAME).absolute(),
                                    checkpoint_every) if checkpoint_every > 0 else None)
    files = _RunFiles(models_dir, checkpoints)
    if todo:
        with ProgressDisplay(todo, console, progress_interval_s) as display, RunClaims(store) as claims:
            queue = ClaimQueue(todo, claims, finished_before, wait=wait_for_others,
                               settled=display.drop)
            outcome.running_elsewhere = queue.running_elsewhere
            outcome.done_elsewhere = queue.done_elsewhere
            try:
                _run_todo(queue, _Driver(store, outcome, display, checkpoints, claims,
                                         tuple(loggers)), files, options)
            except KeyboardInterrupt:
                settled = ({r.run_id for r in outcome.records} | set(queue.done_elsewhere)
                           | set(queue.running_elsewhere))
                outcome.interrupted = [s.run_id for s in todo if s.run_id not in settled]
                # the pairs that did finish get their cross-run metrics now, while the
                # attacked runs' saved files are certainly here (a rerun derives the rest)
                _derive(specs, store, models_dir)
                raise SuiteInterrupted(outcome) from None
    _derive(specs, store, models_dir)
    return outcome


def _derive(specs: Sequence[RunSpec], store: Store, models_dir: Path) -> None:
    """The cross-run metrics of every finished pair (attacked and matched clean run)."""
    derive_security_metrics(specs, store, models_dir)
    derive_detection_metrics(specs, store)


def _check_options(options: _Options) -> None:
    if options.executor not in EXECUTORS:
        raise ValueError(f"executor {options.executor!r}; allowed: {', '.join(EXECUTORS)}")
    if options.workers is not None and options.workers < 1:
        raise ValueError(f"workers = {options.workers}; allowed: an integer >= 1")
    if options.run_timeout_s is not None:
        if not (math.isfinite(options.run_timeout_s) and options.run_timeout_s > 0):
            raise ValueError(f"run_timeout_s = {options.run_timeout_s}; allowed: seconds > 0")
        if options.executor == "serial":
            raise ValueError("run_timeout_s needs executor 'process' or 'ray': a serial run "
                             "shares the caller's process and cannot be stopped")
    if isinstance(options.retries, bool) or not isinstance(options.retries, int) \
            or options.retries < 0:
        raise ValueError(f"retries = {options.retries!r}; allowed: an integer >= 0")
    if not (math.isfinite(options.cpus_per_run) and options.cpus_per_run > 0):
        raise ValueError(f"cpus_per_run = {options.cpus_per_run}; allowed: a number > 0")
    if options.executor != "ray" and (options.address is not None
                                      or options.cpus_per_run != 1.0):
        raise ValueError("address and cpus_per_run are options of executor 'ray'")


@dataclass(frozen=True)
class _RunFiles:
    """Where every run of a suite saves its model and its checkpoints (absolute paths: Ray
    workers do not share the driver's working directory)."""

    models_dir: Path
    checkpoints: CheckpointPolicy | None

    def run(self, spec: RunSpec, progress: Callable[[int], None]) -> RunRecord:
        return run_one(spec, models_dir=self.models_dir, checkpoints=self.checkpoints,
                       progress=progress)


def _run_todo(queue: ClaimQueue, driver: _Driver, files: _RunFiles,
              options: _Options) -> None:
    if options.executor == "ray":
        num_cpus = options.workers or default_workers()
        with ray_session(options.address, num_cpus=num_cpus, verbose=options.verbose):
            _run_ray(queue, driver, files, options)
        return
    workers = min(options.workers or default_workers(), len(queue))
    # One worker and no timeout: no process is worth spawning (and monkeypatches apply).
    if options.executor == "serial" or (workers == 1 and options.run_timeout_s is None):
        while queue:
            spec = queue.popleft()
            if spec is None:  # waiting for runs held elsewhere
                time.sleep(_POLL_S)
                continue
            progress = partial(driver.display.frames, spec.run_id)
            driver.finish(files.run(spec, progress))
        return
    _run_pool(queue, driver, files, options, workers)


class _Driver:
    """The driver's side of every executor: records in, store rows and progress out."""

    def __init__(self, store: Store, outcome: SuiteOutcome, display: ProgressDisplay,
                 checkpoints: CheckpointPolicy | None = None,
                 claims: RunClaims | None = None,
                 loggers: Sequence[LoggerTarget] = ()) -> None:
        self.store = store
        self.outcome = outcome
        self.display = display
        self.checkpoints = checkpoints
        self.claims = claims
        self.loggers = loggers

    def finish(self, record: RunRecord) -> None:
        """Write ``record``; a Ctrl-C meanwhile waits until the store and the outcome agree.

        The checkpoint of a run stored ``ok`` is deleted after the write (a kill between the
        two leaves a checkpoint that nothing resumes: ok runs are skipped); a failed run
        keeps its checkpoint, so its retry resumes from it. The run's claim is released
        last, once its record and checkpoint are as they stay; then the loggers get a copy
        of the stored record."""
        with _sigint_deferred():
            self.store.write_record(record)
            self.outcome.records.append(record)
        if record.status == "ok" and self.checkpoints is not None:
            self.checkpoints.path_for(record.run_id).unlink(missing_ok=True)
        if self.claims is not None:
            self.claims.release(record.run_id)
        self.display.done(record)
        stream_record(record, self.loggers)


@contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold a SIGINT that arrives inside the block and deliver it after the block."""
    # Only the main thread may set handlers, and one installed outside Python (None) could not
    # be put back: then the block simply runs undeferred (each run is one transaction anyway).
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is None:
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            if callable(previous):
                previous(signal.SIGINT, None)
            elif previous != signal.SIG_IGN:
                raise KeyboardInterrupt


def quiet_torchrl(verbose: bool = False) -> None:
    """torchrl logs every buffer it creates at INFO with its own handler; keep runs quiet."""
    logging.getLogger("torchrl").setLevel(logging.INFO if verbose else logging.WARNING)


def failed_record(spec: RunSpec, error: str) -> RunRecord:
    """A ``failed`` record for a run that returned nothing (its worker died or timed out);
    its provenance is the driver's, without the numeric mode it cannot know."""
    now = time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime())
    return RunRecord(
        run_id=spec.run_id, suite=spec.suite, env=spec.env.label, agent=spec.agent.label,
        attack=spec.attack_label, defense=spec.defense_label, seed=spec.seed,
        spec_json=spec.canonical_json(), status="failed", error=error, started_at=now,
        finished_at=now, provenance=provenance(numerics=False, spec=spec))


def _timeout_error(run_timeout_s: float, how: str) -> str:
    return (f"{TIMEOUT_PREFIX} still running after run_timeout_s = {run_timeout_s:g} s; "
            f"{how}")


# -- process: supervised spawn-started workers -------------------------------------------------


def _run_pool(queue: ClaimQueue, driver: _Driver, files: _RunFiles, options: _Options,
              workers: int) -> None:
    """Feed ``queue``'s runs to ``workers`` worker processes, one run at a time each.

    Unlike a ``ProcessPoolExecutor`` (which breaks as a whole when one worker dies and cannot
    stop one task), each worker here is a process the driver can kill and replace.
    """
    # torchrl switches the start method to spawn on import; say so explicitly, so the workers
    # behave the same whatever was imported first.
    context = multiprocessing.get_context("spawn")
    deaths: Counter[str] = Counter()
    start_failures = 0
    pool: list[_PoolWorker] = []
    try:
        while queue or any(w.spec is not None for w in pool):
            busy = sum(w.spec is not None for w in pool)
            while len(pool) < min(workers, busy + len(queue)):
                pool.append(_PoolWorker(context, files, options.verbose))
            for worker in pool:
                if worker.ready and worker.spec is None:
                    spec = queue.popleft()
                    if spec is None:
                        break
                    worker.assign(spec)
            multiprocessing.connection.wait(
                [w.conn for w in pool] + [w.process.sentinel for w in pool], timeout=_POLL_S)
            for worker in list(pool):
                for record in worker.receive(driver.display):
                    driver.finish(record)
                spec, timeout_s = worker.spec, options.run_timeout_s
                if spec is not None and timeout_s is not None and worker.running_s() > timeout_s:
                    worker.terminate()
                    worker.kill(_TERMINATE_GRACE_S)
                    pool.remove(worker)
                    driver.finish(failed_record(spec, _timeout_error(
                        timeout_s, "its worker process was killed")))
                elif not worker.alive():
                    exit_text = worker.exit_text()
                    worker.kill()
                    pool.remove(worker)
                    if spec is not None:
                        deaths[spec.run_id] += 1
                        if deaths[spec.run_id] <= options.retries:
                            log.warning("worker process died (%s) running %s; retrying",
                                        exit_text, spec.describe())
                            driver.display.frames(spec.run_id, 0)
                            queue.retry(spec)
                        else:
                            driver.finish(failed_record(spec, (
                                f"worker lost: its process died ({exit_text}) on each of "
                                f"{deaths[spec.run_id]} attempts (retries = {options.retries})")))
                    elif not worker.ready:
                        start_failures += 1
                        if start_failures > workers + 2:
                            _fail_all(queue, driver, f"worker processes exit before they can "
                                                     f"take a run ({exit_text})")
    except BaseException:
        for worker in pool:
            worker.terminate()
        deadline = time.monotonic() + _TERMINATE_GRACE_S
        for worker in pool:
            worker.kill(max(0.0, deadline - time.monotonic()))
        raise
    for worker in pool:
        worker.stop()


def _fail_all(queue: ClaimQueue, driver: _Driver, error: str) -> None:
    for spec in queue.pop_all():
        driver.finish(failed_record(spec, error))


class _PoolWorker:
    """One spawn-started worker process, its pipe and the run it holds."""

    def __init__(self, context: Any, files: _RunFiles, verbose: bool) -> None:
        self.conn, child = context.Pipe(duplex=True)
        self.process = context.Process(target=_pool_worker_main, args=(child, files, verbose),
                                       daemon=True, name="bellwether-worker")
        self.process.start()
        child.close()  # so that the driver sees EOF when the worker dies
        self.ready = False
        self.spec: RunSpec | None = None
        self._started = 0.0
        self._lost = False

    def assign(self, spec: RunSpec) -> None:
        self.conn.send(spec)
        self.spec = spec
        self._started = time.monotonic()

    def running_s(self) -> float:
        return time.monotonic() - self._started

    def receive(self, display: ProgressDisplay) -> list[RunRecord]:
        """Read every waiting message: progress goes to ``display``, records are returned."""
        records = []
        try:
            while not self._lost and self.conn.poll():
                kind, *payload = self.conn.recv()
                if kind == "ready":
                    self.ready = True
                elif kind == "frames":
                    display.frames(*payload)
                elif kind == "record":
                    records.append(payload[0])
                    self.spec = None
        except (EOFError, OSError):
            self._lost = True
        return records

    def alive(self) -> bool:
        return not self._lost and self.process.is_alive()

    def exit_text(self) -> str:
        self.process.join(timeout=1.0)
        code = self.process.exitcode
        if code is None:
            return "its pipe closed"
        if code < 0:
            try:
                return f"killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"killed by signal {-code}"
        return f"exit code {code}"

    def terminate(self) -> None:
        """Ask the process to exit now (SIGTERM: it unwinds and frees its semaphores)."""
        if self.process.is_alive():
            self.process.terminate()

    def kill(self, grace_s: float = 0.0) -> None:
        """Wait up to ``grace_s`` for the process to end, then SIGKILL it."""
        self.process.join(timeout=grace_s)
        if self.process.is_alive():
            self.process.kill()
        self.process.join()
        self.conn.close()

    def stop(self) -> None:
        """Ask an idle worker to exit; kill it if it does not (or is still starting)."""
        if not self.ready:
            self.kill()
            return
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(timeout=_STOP_GRACE_S)
        self.kill()


def _pool_worker_main(conn: multiprocessing.connection.Connection, files: _RunFiles,
                      verbose: bool) -> None:
    # Ctrl-C reaches the whole process group; the driver decides what it stops. SIGTERM (a
    # timeout, or the driver stopping) unwinds the run, so its semaphores are released.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    quiet_torchrl(verbose)
    # before "ready", so a run's timeout clock measures the run; each run imports the
    # [suite] plugins it needs itself (run_one)
    load_components()
    conn.send(("ready",))
    while True:
        try:
            spec = conn.recv()
        except EOFError:
            return
        if spec is None:
            return
        def progress(frames: int, run_id: str = spec.run_id) -> None:
            conn.send(("frames", run_id, frames))

        conn.send(("record", files.run(spec, progress)))


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


# -- ray ---------------------------------------------------------------------------------------


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise MissingExtraError("the ray executor", "ray") from None
    return ray


@contextmanager
def ray_session(address: str | None = None, *, num_cpus: int | None = None,
                verbose: bool = False) -> Iterator[None]:
    """Make Ray available for the block: an already initialized Ray is used as it is;
    otherwise connect to ``address`` or start a local instance with ``num_cpus`` CPUs (default
    one per core), and shut it down after the block.

    Raises:
        MissingExtraError: ray is not installed.
        ExecutorError: Ray cannot start or the cluster cannot be reached.
    """
    ray = _import_ray()
    if ray.is_initialized():
        yield
        return
    # No usage-stats prompt or upload from a benchmark run.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    kwargs: dict[str, Any] = {"logging_level": logging.INFO if verbose else logging.WARNING,
                              "log_to_driver": verbose}
    if address is None:
        kwargs.update(num_cpus=num_cpus or default_workers(), include_dashboard=False)
    try:
        ray.init(address=address, **kwargs)
    except Exception as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        raise ExecutorError(f"cannot start {where}: {type(exc).__name__}: {exc}") from None
    try:
        yield
    finally:
        ray.shutdown()


class _ProgressSink:
    """A Ray actor that keeps the latest frame count each run attempt reported."""

    def __init__(self) -> None:
        self._latest: dict[tuple[str, int], int] = {}

    def report(self, run_id: str, attempt: int, frames: int) -> None:
        self._latest[(run_id, attempt)] = frames

    def drain(self) -> dict[tuple[str, int], int]:
        latest, self._latest = self._latest, {}
        return latest


def _run_on_ray(spec: RunSpec, attempt: int, files: _RunFiles, sink: Any,
                verbose: bool) -> RunRecord:
    """The Ray task: one attempt at one run, its progress reported to ``sink`` (fire and
    forget)."""
    quiet_torchrl(verbose)

    def report(frames: int) -> None:
        sink.report.remote(spec.run_id, attempt, frames)

    report(0)  # starts this attempt's timeout clock on the driver
    return files.run(spec, report)


def _lost_worker_errors(ray: Any) -> tuple[type[BaseException], ...]:
    """Ray errors that mean the task's process or node died, not that the run failed."""
    names = ("WorkerCrashedError", "OutOfMemoryError", "NodeDiedError", "LocalRayletDiedError")
    return tuple(getattr(ray.exceptions, n) for n in names if hasattr(ray.exceptions, n))


def _run_ray(queue: ClaimQueue, driver: _Driver, files: _RunFiles, options: _Options) -> None:
    """One Ray task per run attempt, submitted as soon as its run is claimed; a task whose
    worker died is submitted again (at most ``retries`` times), so each attempt has its own
    timeout clock."""
    ray = _import_ray()
    lost_worker = _lost_worker_errors(ray)
    sink = ray.remote(num_cpus=0)(_ProgressSink).remote()
    # Ray's own task retries are off: the driver counts attempts itself.
    task = ray.remote(_run_on_ray).options(num_cpus=options.cpus_per_run, max_retries=0,
                                           retry_exceptions=False)
    attempt_of: dict[Any, tuple[RunSpec, int]] = {}
    started: dict[tuple[str, int], float] = {}  # (run id, attempt) -> first report seen

    def submit(spec: RunSpec, attempt: int) -> Any:
        ref = task.remote(spec, attempt, files, sink, options.verbose)
        attempt_of[ref] = (spec, attempt)
        return ref

    pending: list[Any] = []
    try:
        while pending or queue:
            pending.extend(submit(spec, 0) for spec in queue.pop_all())
            if not pending:  # waiting for runs held elsewhere
                time.sleep(_POLL_S)
                continue
            ready, pending = ray.wait(pending, num_returns=len(pending), timeout=_POLL_S)
            for ref in ready:
                spec, attempt = attempt_of.pop(ref)
                try:
                    record = ray.get(ref)
                except lost_worker as exc:
                    if attempt < options.retries:
                        log.warning("Ray worker lost (%s) running %s; retrying",
                                    type(exc).__name__, spec.describe())
                        driver.display.frames(spec.run_id, 0)
                        pending.append(submit(spec, attempt + 1))
                        continue
                    record = failed_record(spec, (
                        f"worker lost: its Ray worker died on each of {attempt + 1} attempts "
                        f"(retries = {options.retries}): {type(exc).__name__}: "
                        f"{_first_line(exc)}"))
                except ray.exceptions.RayError as exc:
                    record = failed_record(spec, f"ray task failed: {type(exc).__name__}: {exc}")
                driver.finish(record)
            now = time.monotonic()
            for (run_id, attempt), frames in ray.get(sink.drain.remote()).items():
                started.setdefault((run_id, attempt), now)
                driver.display.frames(run_id, frames)
            if options.run_timeout_s is None:
                continue
            for ref in list(pending):
                spec, attempt = attempt_of[ref]
                since = started.get((spec.run_id, attempt))
                if since is not None and now - since > options.run_timeout_s:
                    ray.cancel(ref, force=True)
                    pending.remove(ref)
                    del attempt_of[ref]
                    driver.finish(failed_record(spec, _timeout_error(
                        options.run_timeout_s, "its Ray task was cancelled and its worker killed")))
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        ray.kill(sink)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""
