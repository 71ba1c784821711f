"""Suite progress: one count of frames and runs, shown two ways.

- On a terminal, a rich bar: runs done/total, frames done/total, frames/s and ETA. At 80
  columns the totals keep their full width; the bar and then the frames/s column shrink.
- Anywhere else (a make log, CI, a file), a plain line every ``interval_s`` seconds, at the
  start and at the end::

      progress: 12,000/50,000 frames (24%), 1,850 frames/s, runs 1/6 done, ETA 0:00:21

  The interval is ``BELLWETHER_PROGRESS_INTERVAL_S`` (seconds, default 30).

Both show the same :class:`ProgressSnapshot`: frames/s is a moving average of the frames
reported, and the ETA is the frames left at that rate.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import timedelta

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, ProgressColumn, Task, TextColumn
from rich.table import Column
from rich.text import Text

from harness.record import RunRecord
from harness.suite import RunSpec

PROGRESS_INTERVAL_ENV = "BELLWETHER_PROGRESS_INTERVAL_S"
DEFAULT_PROGRESS_INTERVAL_S = 30.0
"""Seconds between two plain progress lines when stderr is not a terminal."""

_RATE_SAMPLE_S = 1.0  # frames/s is sampled at most this often
_RATE_WEIGHT = 0.3  # weight of the newest sample in the moving average


def progress_interval_from_env(environ: Mapping[str, str] | None = None) -> float:
    """The interval between plain progress lines: ``BELLWETHER_PROGRESS_INTERVAL_S`` or the
    default (30 s).

    Raises:
        ValueError: the variable is set to something other than a number of seconds > 0.
    """
    text = (os.environ if environ is None else environ).get(PROGRESS_INTERVAL_ENV, "").strip()
    if not text:
        return DEFAULT_PROGRESS_INTERVAL_S
    try:
        seconds = float(text)
    except ValueError:
        seconds = float("nan")
    if not (seconds > 0 and seconds != float("inf")):
        raise ValueError(f"environment variable {PROGRESS_INTERVAL_ENV}: given {text!r}; "
                         "allowed: a number of seconds > 0, e.g. 30")
    return seconds


@dataclass(frozen=True)
class ProgressSnapshot:
    """Where a suite run stands.

    Attributes:
        frames_done: frames collected by the runs of this suite run (a finished run counts
            its whole budget).
        frames_total: the frame budgets of all its runs.
        runs_done: runs finished (ok or not).
        runs_total: runs it has to run.
        frames_per_s: recent frames per second; 0 until measured.
    """

    frames_done: int
    frames_total: int
    runs_done: int
    runs_total: int
    frames_per_s: float

    @property
    def eta_s(self) -> float | None:
        """Seconds until the frames left are done at ``frames_per_s``; None while unknown."""
        left = max(self.frames_total - self.frames_done, 0)
        if left == 0:
            return 0.0
        return left / self.frames_per_s if self.frames_per_s > 0 else None

    @property
    def percent(self) -> int:
        """Whole percent of the frames done (100 when there are none to do)."""
        if self.frames_total <= 0:
            return 100
        return min(100, 100 * self.frames_done // self.frames_total)


def format_eta(seconds: float | None) -> str:
    """``H:MM:SS`` rounded up to the second, ``-`` while unknown."""
    if seconds is None:
        return "-"
    return str(timedelta(seconds=int(-(-seconds // 1))))


def format_rate(frames_per_s: float) -> str:
    return f"{frames_per_s:,.0f}" if frames_per_s > 0 else "-"


def progress_line(snapshot: ProgressSnapshot) -> str:
    """The plain progress line, e.g. ``progress: 12,000/50,000 frames (24%), 1,850
    frames/s, runs 1/6 done, ETA 0:00:21``."""
    s = snapshot
    return (f"progress: {s.frames_done:,}/{s.frames_total:,} frames ({s.percent}%), "
            f"{format_rate(s.frames_per_s)} frames/s, runs {s.runs_done}/{s.runs_total} done, "
            f"ETA {format_eta(s.eta_s)}")


class ProgressCounter:
    """Frames and runs of a suite run, counted from the reports of its runs (thread-safe: the
    plain lines are printed from their own thread).

    Args:
        specs: the runs to run.
        clock: seconds, for frames/s (monotonic).
    """

    def __init__(self, specs: Sequence[RunSpec],
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self._budget = {s.run_id: s.budget.frames for s in specs}
        self._frames: dict[str, int] = {}
        self._done: set[str] = set()
        self._runs_done = 0
        self._rate = 0.0
        self._clock = clock
        self._last = (clock(), 0)
        self._lock = threading.Lock()

    def frames(self, run_id: str, frames: int) -> None:
        """``run_id`` has collected ``frames`` (0 again when it is retried)."""
        with self._lock:
            if run_id in self._done:
                return  # a late report of a finished run
            self._frames[run_id] = min(frames, self._budget.get(run_id, frames))

    def drop(self, run_id: str) -> None:
        """Leave out a run that another process runs or ran."""
        with self._lock:
            if run_id in self._budget and run_id not in self._done:
                del self._budget[run_id]
                self._frames.pop(run_id, None)

    def done(self, run_id: str) -> None:
        with self._lock:
            if run_id in self._done:
                return
            self._frames[run_id] = self._budget.get(run_id, 0)
            self._done.add(run_id)
            self._runs_done += 1

    def snapshot(self) -> ProgressSnapshot:
        with self._lock:
            done = sum(self._frames.values())
            now = self._clock()
            then, before = self._last
            if now - then >= _RATE_SAMPLE_S:
                instant = max(done - before, 0) / (now - then)
                self._rate = instant if self._rate == 0 else (
                    (1 - _RATE_WEIGHT) * self._rate + _RATE_WEIGHT * instant)
                self._last = (now, done)
            return ProgressSnapshot(frames_done=done, frames_total=sum(self._budget.values()),
                                    runs_done=self._runs_done, runs_total=len(self._budget),
                                    frames_per_s=self._rate)


class ProgressDisplay:
    """A suite run's progress on ``console``: a rich bar on a terminal, plain lines every
    ``interval_s`` seconds elsewhere, nothing when ``console`` is None. Failed runs are
    printed there too, one line each."""

    def __init__(self, specs: Sequence[RunSpec], console: Console | None,
                 interval_s: float = DEFAULT_PROGRESS_INTERVAL_S, *,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.counter = ProgressCounter(specs, clock)
        self._console = console
        self._view: _RichBar | _PlainLines | None = None
        if console is not None:
            live = console.is_terminal and not console.is_dumb_terminal
            self._view = _RichBar(console) if live else _PlainLines(console, interval_s,
                                                                      self.counter)

    def __enter__(self) -> ProgressDisplay:
        if self._view is not None:
            self._view.start(self.counter.snapshot())
        return self

    def __exit__(self, *exc: object) -> None:
        if self._view is not None:
            self._view.stop(self.counter.snapshot())

    def frames(self, run_id: str, frames: int) -> None:
        self.counter.frames(run_id, frames)
        self._refresh()

    def drop(self, run_id: str) -> None:
        self.counter.drop(run_id)
        self._refresh()

    def done(self, record: RunRecord) -> None:
        self.counter.done(record.run_id)
        if record.status != "ok" and self._console is not None:
            first_line = (record.error or "").splitlines()[0] if record.error else ""
            self._console.print(
                f"[red]{record.status}[/red] {escape(record.env)} / {escape(record.agent)} / "
                f"seed {record.seed}: {escape(first_line)}", highlight=False)
        self._refresh()

    def _refresh(self) -> None:
        if isinstance(self._view, _RichBar):
            self._view.update(self.counter.snapshot())


class _ShrinkingText(ProgressColumn):
    """A one-line text field that the table narrows (with an ellipsis) before the others."""

    def __init__(self, field: str) -> None:
        self.field = field
        super().__init__(table_column=Column(no_wrap=False, overflow="ellipsis"))

    def render(self, task: Task) -> Text:
        return Text(task.fields[self.field], no_wrap=True, overflow="ellipsis")


class _RichBar:
    """``runs 12/36 done ━━━━━━ 345,000/1,200,000 frames 12,345 frames/s ETA 0:01:09``: the
    totals never shrink; the bar takes what is left, and frames/s gives way first when the
    line is too narrow."""

    def __init__(self, console: Console) -> None:
        self.progress = Progress(
            TextColumn("runs {task.fields[runs]} done"),
            BarColumn(bar_width=None, table_column=Column(ratio=1)),
            TextColumn("{task.fields[frames]} frames"), _ShrinkingText("rate"),
            TextColumn("ETA {task.fields[eta]}"), console=console, transient=False,
            expand=True)
        self._task = self.progress.add_task("runs", total=None, **self._fields(None))

    @staticmethod
    def _fields(snapshot: ProgressSnapshot | None) -> dict[str, str]:
        if snapshot is None:
            return {"runs": "0/0", "frames": "0/0", "rate": "- frames/s", "eta": "-"}
        s = snapshot
        return {"runs": f"{s.runs_done}/{s.runs_total}",
                "frames": f"{s.frames_done:,}/{s.frames_total:,}",
                "rate": f"{format_rate(s.frames_per_s)} frames/s", "eta": format_eta(s.eta_s)}

    def update(self, snapshot: ProgressSnapshot) -> None:
        self.progress.update(self._task, completed=snapshot.frames_done,
                             total=snapshot.frames_total, **self._fields(snapshot))

    def start(self, snapshot: ProgressSnapshot) -> None:
        self.update(snapshot)
        self.progress.start()

    def stop(self, snapshot: ProgressSnapshot) -> None:
        self.update(snapshot)
        self.progress.stop()


class _PlainLines:
    """One :func:`progress_line` at the start, every ``interval_s`` seconds from a thread of
    its own (so a long run between two reports still shows the rate falling), and at the
    end."""

    def __init__(self, console: Console, interval_s: float, counter: ProgressCounter) -> None:
        self._console = console
        self._interval_s = interval_s
        self._counter = counter
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="bellwether-progress",
                                        daemon=True)

    def _print(self, snapshot: ProgressSnapshot) -> None:
        self._console.print(progress_line(snapshot), markup=False, highlight=False,
                            soft_wrap=True)

    def _loop(self) -> None:
        while not self._stop.wait(self._interval_s):
            self._print(self._counter.snapshot())

    def start(self, snapshot: ProgressSnapshot) -> None:
        self._print(snapshot)
        self._thread.start()

    def stop(self, snapshot: ProgressSnapshot) -> None:
        self._stop.set()
        self._thread.join()
        self._print(snapshot)
