"""Suite progress: the counting, the plain line and its ETA, the interval variable, and the
rich bar's layout at 80 columns."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
from rich.console import Console

from harness.record import RunRecord
from harness.runner.progress import (
    DEFAULT_PROGRESS_INTERVAL_S,
    PROGRESS_INTERVAL_ENV,
    ProgressCounter,
    ProgressDisplay,
    ProgressSnapshot,
    format_eta,
    progress_interval_from_env,
    progress_line,
)
from harness.suite import RunSpec, expand, load_suite

SUITE = """
[suite]
name = "progress"
seeds = {seeds}

[budget]
frames = {frames}

[[env]]
id = "fake/corridor"
split = "iid"
train_levels = 2
test_levels = 2

[[agent]]
name = "dqn"
id = "dqn"
critic = {{ id = "mlp" }}
"""


def specs_of(write_suite, frames: int, runs: int) -> list[RunSpec]:  # noqa: ANN001
    path: Path = write_suite(SUITE.format(seeds=list(range(runs)), frames=frames))
    return expand(load_suite(path))


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def record_of(spec: RunSpec, status: str = "ok", error: str | None = None) -> RunRecord:
    return RunRecord(run_id=spec.run_id, suite=spec.suite, env=spec.env.label,
                     agent=spec.agent.label, attack=spec.attack_label,
                     defense=spec.defense_label, seed=spec.seed,
                     spec_json=spec.canonical_json(), status=status, error=error,
                     started_at="2026-12-24T00:00:00+00:00",
                     finished_at="2026-12-24T00:00:01+00:00", provenance={})


# -- the line and its ETA ---------------------------------------------------------------------


def test_the_line_reads_frames_rate_runs_and_eta() -> None:
    snapshot = ProgressSnapshot(frames_done=12_000, frames_total=50_000, runs_done=1,
                                runs_total=6, frames_per_s=1_850.0)
    # 38,000 frames left at 1,850 frames/s: 20.5 s, shown rounded up
    assert snapshot.eta_s == pytest.approx(38_000 / 1_850)
    assert progress_line(snapshot) == ("progress: 12,000/50,000 frames (24%), 1,850 frames/s, "
                                       "runs 1/6 done, ETA 0:00:21")


def test_before_a_rate_is_measured_the_rate_and_eta_are_dashes() -> None:
    snapshot = ProgressSnapshot(0, 400, 0, 2, 0.0)
    assert snapshot.eta_s is None
    assert progress_line(snapshot) == ("progress: 0/400 frames (0%), - frames/s, "
                                       "runs 0/2 done, ETA -")


def test_eta_is_zero_when_every_frame_is_done_and_hours_when_far() -> None:
    assert ProgressSnapshot(400, 400, 2, 2, 0.0).eta_s == 0.0
    assert format_eta(0.0) == "0:00:00"
    assert format_eta(3 * 3600 + 25 * 60 + 7.2) == "3:25:08"
    assert format_eta(None) == "-"


# -- the counting -----------------------------------------------------------------------------


def test_the_counter_averages_the_rate_over_time_and_counts_finished_runs(write_suite) -> None:  # noqa: ANN001
    specs = specs_of(write_suite, frames=1_000, runs=3)
    clock = FakeClock()
    counter = ProgressCounter(specs, clock)
    counter.frames(specs[0].run_id, 500)
    assert counter.snapshot().frames_per_s == 0.0  # under a second: not measured yet
    clock.now += 2.0
    first = counter.snapshot()
    assert (first.frames_done, first.frames_total, first.frames_per_s) == (500, 3_000, 250.0)
    assert first.eta_s == pytest.approx(2_500 / 250)
    counter.done(specs[0].run_id)  # a finished run counts its whole budget
    counter.frames(specs[0].run_id, 10)  # a late report of a finished run changes nothing
    counter.frames(specs[1].run_id, 2_000)  # never more than the run's budget
    clock.now += 1.0
    second = counter.snapshot()
    # 1,500 new frames in 1 s, weighted 0.3 against the 250 frames/s before
    assert second.frames_per_s == pytest.approx(0.7 * 250 + 0.3 * 1_500)
    assert (second.frames_done, second.runs_done, second.runs_total) == (2_000, 1, 3)


def test_a_retried_run_starts_again_and_a_run_elsewhere_leaves_the_totals(write_suite) -> None:  # noqa: ANN001
    specs = specs_of(write_suite, frames=1_000, runs=3)
    counter = ProgressCounter(specs)
    counter.frames(specs[0].run_id, 700)
    counter.frames(specs[0].run_id, 0)  # its worker died: the retry starts from 0
    counter.drop(specs[2].run_id)
    snapshot = counter.snapshot()
    assert (snapshot.frames_done, snapshot.frames_total, snapshot.runs_total) == (0, 2_000, 2)


# -- the interval -----------------------------------------------------------------------------


def test_the_interval_comes_from_the_environment_or_defaults_to_30_s() -> None:
    assert progress_interval_from_env({}) == DEFAULT_PROGRESS_INTERVAL_S == 30.0
    assert progress_interval_from_env({PROGRESS_INTERVAL_ENV: " 0.5 "}) == 0.5


@pytest.mark.parametrize("text", ["abc", "0", "-1", "inf", "nan"])
def test_a_bad_interval_names_the_variable_the_value_and_what_is_allowed(text: str) -> None:
    with pytest.raises(ValueError) as caught:
        progress_interval_from_env({PROGRESS_INTERVAL_ENV: text})
    assert str(caught.value) == (f"environment variable {PROGRESS_INTERVAL_ENV}: given "
                                 f"{text!r}; allowed: a number of seconds > 0, e.g. 30")


# -- the two views ----------------------------------------------------------------------------


def test_off_a_terminal_the_display_prints_plain_lines_and_failed_runs(write_suite) -> None:  # noqa: ANN001
    specs = specs_of(write_suite, frames=400, runs=2)
    out = io.StringIO()
    console = Console(file=out, width=80, highlight=False, soft_wrap=True)
    assert not console.is_terminal
    with ProgressDisplay(specs, console, interval_s=3600.0) as display:
        display.frames(specs[0].run_id, 200)
        display.done(record_of(specs[0], "failed", "ValueError: boom\ntraceback"))
    assert out.getvalue().splitlines() == [
        "progress: 0/800 frames (0%), - frames/s, runs 0/2 done, ETA -",
        "failed fake/corridor / dqn / seed 0: ValueError: boom",
        "progress: 400/800 frames (50%), - frames/s, runs 1/2 done, ETA -",
    ]


def last_bar_line(specs: list[RunSpec], width: int) -> str:
    """Draw the bar at ``width`` with 12 of the runs done, one partly, at a measured rate;
    return the last frame drawn, without its cursor controls."""
    out = io.StringIO()
    console = Console(file=out, width=width, force_terminal=True, color_system=None)
    clock = FakeClock()
    with ProgressDisplay(specs, console, clock=clock) as display:
        for spec in specs[:12]:
            display.done(record_of(spec))
        display.frames(specs[12].run_id, 1_234_567)
        clock.now += 2.0
        display.frames(specs[13].run_id, 1)
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "\n", out.getvalue().replace("\r", "\n"))
    return [row for row in text.splitlines() if row.strip()][-1]


def test_at_80_columns_the_bar_keeps_its_totals_whole(write_suite) -> None:  # noqa: ANN001
    # 36 runs of 2,000,000 frames: totals as long as a published suite's
    line = last_bar_line(specs_of(write_suite, frames=2_000_000, runs=36), width=80)
    assert len(line) <= 80
    assert line.startswith("runs 12/36 done ")
    assert " 25,234,568/72,000,000 frames " in line
    # 25,234,568 frames in 2 s, then 46,765,432 frames left at that rate: 3.7 s
    assert line.endswith(" 12,617,284 frames/s ETA 0:00:04")
    assert "━" in line  # and the bar still has room


def test_a_narrower_bar_gives_up_the_rate_before_the_totals(write_suite) -> None:  # noqa: ANN001
    line = last_bar_line(specs_of(write_suite, frames=2_000_000, runs=36), width=60)
    assert len(line) <= 60
    assert line.startswith("runs 12/36 done ")
    assert " 25,234,568/72,000,000 frames " in line
    assert line.endswith("… ETA 0:00:04")
