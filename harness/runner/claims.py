"""Claims: several ``bellwether run``s on one store run each run once.

Before a run starts, the driver claims it in the store's ``claims`` table (one ``begin
immediate`` transaction: the check and the insert are atomic across processes) with its host,
pid, a token of this suite run (``owner``), the time and a heartbeat time. A heartbeat thread
refreshes every claim the driver holds each :data:`HEARTBEAT_S`; a claim is released when its
run's record is written, and every claim left is released when the suite run ends (a Ctrl-C
too), so another process can resume such a run from its checkpoint at once.

A claim held by another owner is taken over when :func:`owner_gone` says its owner is gone:
the same host and its pid no longer exists (a killed process), or its heartbeat is older than
:data:`STALE_AFTER_S` (a process on another machine, or one whose pid was reused). The taker
resumes the run from the checkpoint the previous owner left.

:class:`ClaimQueue` hands a suite's pending runs to the executors one at a time, each claimed
first; a run another live process holds is left to it ("running elsewhere") or, when asked,
waited for; a run that another process finished meanwhile is not run again ("done
elsewhere").
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from datetime import datetime, timezone

from harness.store import Claim, Store, StoreError
from harness.suite import RunSpec

log = logging.getLogger(__name__)

HEARTBEAT_S = 10.0
"""Seconds between a driver's refreshes of its claims' ``heartbeat_at``."""
STALE_AFTER_S = 120.0
"""A claim whose heartbeat is older than this is taken over (its owner is presumed gone)."""
RECHECK_S = 2.0
"""Seconds between looks at the runs held elsewhere, while waiting for them."""


def utc_now() -> datetime:
    """This moment, timezone-aware in UTC (claims store it in ISO 8601)."""
    return datetime.now(timezone.utc)


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (one of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    return True


def owner_gone(claim: Claim, *, host: str, now: datetime, stale_after_s: float) -> bool:
    """Whether ``claim``'s owner is gone: on ``host`` (this machine) with a pid that no longer
    exists, or silent for more than ``stale_after_s`` (its last heartbeat)."""
    if claim.host == host and not pid_alive(claim.pid):
        return True
    heartbeat = datetime.fromisoformat(claim.heartbeat_at)
    return (now - heartbeat).total_seconds() > stale_after_s


def describe_claim(claim: Claim) -> str:
    """Who holds ``claim`` and since when, for log lines."""
    return (f"pid {claim.pid} on {claim.host} (claimed {claim.started_at}, last heartbeat "
            f"{claim.heartbeat_at})")


class RunClaims:
    """The claims one suite run holds in a store, kept alive by a heartbeat thread while the
    object is entered; leaving it releases every claim still held.

    Args:
        store: the results store; the heartbeat thread opens its own connection to its file.
        heartbeat_s: seconds between heartbeats.
        stale_after_s: a heartbeat older than this marks another owner as gone.
    """

    def __init__(self, store: Store, *, heartbeat_s: float = HEARTBEAT_S,
                 stale_after_s: float = STALE_AFTER_S) -> None:
        self.store = store
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self.owner = uuid.uuid4().hex
        self.heartbeat_s = heartbeat_s
        self.stale_after_s = stale_after_s
        self.held: set[str] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> RunClaims:
        self._thread = threading.Thread(target=self._beat, name="bellwether-heartbeat",
                                        daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        try:
            self.store.release_claims(self.owner)
        except StoreError as exc:
            log.warning("cannot release the claims of this run (%s); other processes take "
                        "them over after %g s", exc, self.stale_after_s)
        self.held.clear()

    def take(self, run_id: str) -> Claim | None:
        """Claim ``run_id``: None when it is now this owner's, else the live claim that
        holds it."""
        now = utc_now().isoformat()
        mine = Claim(run_id, self.host, self.pid, self.owner, now, now)
        taken, before = self.store.take_claim(mine, self._may_take_over)
        if not taken:
            return before
        if before is not None and before.owner != self.owner:
            log.warning("run %s: taking over the claim of %s, whose owner is gone; it resumes "
                        "from its checkpoint if it has one", run_id, describe_claim(before))
        self.held.add(run_id)
        return None

    def release(self, run_id: str) -> None:
        """Release this owner's claim on ``run_id`` (after its record is written)."""
        if not self.store.release_claims(self.owner, [run_id]):
            log.warning("run %s had been taken over by another process (this one's heartbeat "
                        "was late): both ran it, and the last to finish wrote its record",
                        run_id)
        self.held.discard(run_id)

    def _may_take_over(self, claim: Claim) -> bool:
        return owner_gone(claim, host=self.host, now=utc_now(),
                          stale_after_s=self.stale_after_s)

    def _beat(self) -> None:
        try:
            store = Store(self.store.path)
        except StoreError as exc:
            log.warning("no heartbeat for this run's claims (%s)", exc)
            return
        with store:
            while not self._stop.wait(self.heartbeat_s):
                try:
                    store.refresh_claims(self.owner, utc_now().isoformat())
                except StoreError as exc:
                    log.warning("claim heartbeat failed (%s); retrying", exc)


class ClaimQueue:
    """A suite's pending runs, handed out one at a time, each claimed before it is handed out.

    A run another live process holds is put aside; without ``wait`` it is given up on once
    the rest are handed out (``running_elsewhere``), with ``wait`` it is looked at again every
    :data:`RECHECK_S` until its claim is released or its owner is gone. A run whose stored
    record changed since ``finished_before`` was taken (another process finished it) is not
    handed out (``done_elsewhere``, run id → its stored status).

    Args:
        todo: the runs to do, in order.
        claims: this suite run's claims.
        finished_before: ``finished_at`` of each run in ``todo`` that the store held before
            ``todo`` was planned (runs without a record are absent).
        wait: wait for the runs held elsewhere instead of giving up on them.
        settled: called with the run id of each run that will not be handed out.
    """

    def __init__(self, todo: Sequence[RunSpec], claims: RunClaims,
                 finished_before: dict[str, str | None], *, wait: bool = False,
                 settled: Callable[[str], None] = lambda run_id: None) -> None:
        self._fresh = deque(todo)
        self._ready: deque[RunSpec] = deque()  # claimed by this suite run, to hand out next
        self._aside: list[RunSpec] = []  # held elsewhere
        self._claims = claims
        self._finished_before = finished_before
        self._wait = wait
        self._settled = settled
        self._next_look = 0.0
        self.running_elsewhere: list[str] = []
        self.done_elsewhere: dict[str, str] = {}

    def __len__(self) -> int:
        """Runs that may be handed out now (those held elsewhere not counted)."""
        return len(self._fresh) + len(self._ready)

    def __bool__(self) -> bool:
        """Whether runs are left: to hand out, or held elsewhere and waited for."""
        return bool(self._fresh or self._ready or self._aside)

    def retry(self, spec: RunSpec) -> None:
        """Hand ``spec`` (claimed by this suite run) out again next."""
        self._ready.appendleft(spec)

    def popleft(self) -> RunSpec | None:
        """The next run, now claimed by this suite run; None when none can start now."""
        while not self._ready and self._fresh:
            self._claim(self._fresh.popleft())
        if not self._ready and self._aside and (
                not self._wait or time.monotonic() >= self._next_look):
            self._next_look = time.monotonic() + RECHECK_S
            aside, self._aside = self._aside, []
            for spec in aside:
                self._claim(spec)
            if not self._wait:
                for spec in self._aside:
                    self.running_elsewhere.append(spec.run_id)
                    self._settled(spec.run_id)
                self._aside = []
        return self._ready.popleft() if self._ready else None

    def pop_all(self) -> list[RunSpec]:
        """Every run that can be claimed now, without waiting for those held elsewhere."""
        out = []
        while (spec := self.popleft()) is not None:
            out.append(spec)
        return out

    def _claim(self, spec: RunSpec) -> None:
        """Claim ``spec`` and put it in ``_ready``; or aside when another process holds it;
        or settle it when another process finished it since it was planned."""
        holder = self._claims.take(spec.run_id)
        if holder is not None:
            log.info("run %s is running elsewhere: %s", spec.describe(), describe_claim(holder))
            self._aside.append(spec)
            return
        store = self._claims.store
        finished = store.finished_at_of([spec.run_id])
        if spec.run_id in finished and \
                finished[spec.run_id] != self._finished_before.get(spec.run_id):
            self._claims.release(spec.run_id)
            self.done_elsewhere[spec.run_id] = store.status_of([spec.run_id])[spec.run_id]
            self._settled(spec.run_id)
            return
        self._ready.append(spec)
