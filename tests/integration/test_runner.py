"""``run_one`` and ``run_suite`` end to end on tiny fake-corridor specs, into a real Store."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import pytest
import torch
from rich.console import Console
from tensordict import TensorDict

from harness.agents import DQNAgent
from harness.agents.dqn import DirectDQNLoss
from harness.runner import run_one, run_suite
from harness.runner.progress import PROGRESS_INTERVAL_ENV
from harness.store import Store
from harness.suite import RunSpec, expand, load_suite, package_versions


# docs/design.md "Metric names" that apply to a clean run on a family with success.
DESIGN_METRICS = ("return/train", "return/test", "gap", "gap/normalized", "return/test/cvar10",
                  "success/train", "success/test", "q/overestimation", "td/clean",
                  "cost/wall_s", "cost/frames_per_s")


@pytest.fixture(scope="module")
def specs(corridor_suite) -> list[RunSpec]:  # noqa: ANN001
    out = expand(load_suite(corridor_suite("runner")))
    assert [s.seed for s in out] == [0, 1]
    return out


def without_cost(metrics: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in metrics.items() if not k.startswith("cost/")}


def test_run_one_returns_every_design_metric_finite(specs: list[RunSpec]) -> None:
    spec = specs[0]
    frames: list[int] = []
    record = run_one(spec, progress=frames.append)
    assert record.status == "ok", record.error
    assert record.error is None
    assert (record.run_id, record.suite, record.env, record.agent, record.attack,
            record.defense, record.seed) == (spec.run_id, "runner", "fake/corridor", "dqn",
                                             "none", "none", 0)
    assert json.loads(record.spec_json) == json.loads(spec.canonical_json())
    assert record.provenance["versions"] == package_versions()
    assert record.provenance["torch_threads"] == 1
    assert record.provenance["flush_denormal"] is True
    missing = [m for m in DESIGN_METRICS if m not in record.metrics]
    assert not missing
    not_finite = {m: record.metrics[m] for m in DESIGN_METRICS
                  if not math.isfinite(record.metrics[m])}
    assert not not_finite
    m = record.metrics
    assert m["gap"] == pytest.approx(m["return/train"] - m["return/test"])
    assert 0.0 <= m["success/train"] <= 1.0 and 0.0 <= m["success/test"] <= 1.0
    assert m["return/test/cvar10"] <= m["return/test"] + 1e-12
    assert m["td/clean"] >= 0
    assert m["cost/wall_s"] > 0 and m["cost/frames_per_s"] > 0
    names = {name for _, name, _ in record.curves}
    assert "train/episode_return" in names
    steps = [s for s, name, _ in record.curves if name == "train/episode_return"]
    assert steps == sorted(steps) and steps[-1] <= spec.budget.frames
    assert frames and frames[-1] == spec.budget.frames
    assert record.started_at <= record.finished_at


def test_the_same_spec_twice_gives_identical_metrics_and_curves(specs: list[RunSpec]) -> None:
    first, second = run_one(specs[1]), run_one(specs[1])
    assert first.status == second.status == "ok"
    assert without_cost(first.metrics) == without_cost(second.metrics)
    assert first.curves == second.curves


def test_run_one_leaves_the_global_rngs_of_the_caller_seeded_by_the_spec(
        specs: list[RunSpec]) -> None:
    # run_one seeds every RNG itself, so what the caller drew before does not matter
    torch.manual_seed(12345)
    torch.rand(100)
    a = run_one(specs[0])
    torch.manual_seed(999)
    b = run_one(specs[0])
    assert without_cost(a.metrics) == without_cost(b.metrics)


def test_an_agent_that_raises_fails_its_run_and_the_suite_goes_on(
        specs: list[RunSpec], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    original = DQNAgent.update
    calls = {"n": 0}

    def update_that_fails_first(self: DQNAgent) -> float:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("boom in update")
        return original(self)

    monkeypatch.setattr(DQNAgent, "update", update_that_fails_first)
    with Store.in_results(tmp_path) as store:
        outcome = run_suite(specs, store, executor="serial")
        assert [r.status for r in outcome.records] == ["failed", "ok"]
        failed = outcome.records[0]
        assert failed.run_id == specs[0].run_id
        assert "RuntimeError: boom in update" in failed.error
        assert failed.metrics == {}
        assert outcome.failed == [failed]
        assert store.status_of(s.run_id for s in specs) == {specs[0].run_id: "failed",
                                                            specs[1].run_id: "ok"}
        [row] = [r for r in store.runs() if r["status"] == "failed"]
        assert "boom in update" in row["error"]
        ok_row = next(r for r in store.runs() if r["status"] == "ok")

        # a re-run skips the finished run and retries the failed one
        monkeypatch.undo()
        again = run_suite(specs, store, executor="serial")
        assert again.skipped == [specs[1].run_id]
        assert [(r.run_id, r.status) for r in again.records] == [(specs[0].run_id, "ok")]
        assert store.status_of(s.run_id for s in specs) == {specs[0].run_id: "ok",
                                                            specs[1].run_id: "ok"}
        rows = {r["run_id"]: r for r in store.runs()}
        assert len(rows) == 2
        assert rows[specs[1].run_id] == ok_row  # untouched
        assert rows[specs[0].run_id]["error"] is None

        # and a third run has nothing to do
        third = run_suite(specs, store, executor="serial")
        assert third.records == [] and sorted(third.skipped) == sorted(s.run_id for s in specs)
        assert third.summary() == "2 runs: 2 skipped (finished earlier)"


def poison_the_loss(monkeypatch: pytest.MonkeyPatch, factor: float) -> None:
    """Make every DQN loss value ``loss * factor`` (NaN or inf): the forward of the loss class
    the agent builds (DQNLoss's subclass with the direct path)."""
    original = DirectDQNLoss.forward

    def forward(self, tensordict):  # noqa: ANN001, ANN202
        out = original(self, tensordict)
        out.set("loss", out.get("loss") * factor)
        return out

    monkeypatch.setattr(DirectDQNLoss, "forward", forward)


def test_a_nan_loss_is_a_diverged_run(specs: list[RunSpec],
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    poison_the_loss(monkeypatch, float("nan"))
    record = run_one(specs[0])
    assert record.status == "diverged"
    assert "nan" in record.error.lower()
    assert record.metrics == {}


def test_a_diverged_run_is_stored_and_retried(specs: list[RunSpec], tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    poison_the_loss(monkeypatch, float("inf"))
    with Store.in_results(tmp_path) as store:
        outcome = run_suite(specs[:1], store, executor="serial")
        assert [r.status for r in outcome.records] == ["diverged"]
        assert store.status_of([specs[0].run_id]) == {specs[0].run_id: "diverged"}
        monkeypatch.undo()
        again = run_suite(specs[:1], store, executor="serial")
        assert again.skipped == [] and [r.status for r in again.records] == ["ok"]


def test_duplicate_specs_run_once(specs: list[RunSpec], tmp_path: Path) -> None:
    with Store.in_results(tmp_path) as store:
        outcome = run_suite([specs[0], specs[0]], store, executor="serial")
        assert [r.run_id for r in outcome.records] == [specs[0].run_id]
        assert len(store.runs()) == 1


def test_an_unknown_executor_is_rejected(specs: list[RunSpec], tmp_path: Path) -> None:
    with Store.in_results(tmp_path) as store, pytest.raises(ValueError, match="serial"):
        run_suite(specs, store, executor="threads")


def test_a_progress_interval_that_is_not_seconds_is_rejected_before_any_run(
        specs: list[RunSpec], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with Store.in_results(tmp_path) as store:
        with pytest.raises(ValueError, match=r"progress_interval_s = 0; allowed: seconds > 0"):
            run_suite(specs, store, executor="serial", progress_interval_s=0)
        monkeypatch.setenv(PROGRESS_INTERVAL_ENV, "never")
        with pytest.raises(ValueError, match=f"{PROGRESS_INTERVAL_ENV}: given 'never'"):
            run_suite(specs, store, executor="serial", console=Console(file=io.StringIO()))
        assert store.runs() == []


def test_the_process_executor_gives_the_serial_metrics(specs: list[RunSpec],
                                                       tmp_path: Path) -> None:
    with Store.in_results(tmp_path / "serial") as serial_store:
        serial = run_suite(specs, serial_store, executor="serial")
        serial_metrics = {k: without_cost(v) for k, v in serial_store.metrics().items()}
        serial_curves = serial_store.curves()
    with Store.in_results(tmp_path / "process") as process_store:
        pooled = run_suite(specs, process_store, executor="process", workers=2)
        assert sorted(r.status for r in pooled.records) == ["ok", "ok"], \
            [r.error for r in pooled.records]
        assert {k: without_cost(v) for k, v in process_store.metrics().items()} == \
            serial_metrics
        assert process_store.curves() == serial_curves
    assert {r.run_id for r in serial.records} == {r.run_id for r in pooled.records}


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, SystemExit])
def test_an_interrupt_inside_a_tensordict_context_stops_the_run(
        specs: list[RunSpec], monkeypatch: pytest.MonkeyPatch,
        interrupt: type[BaseException]) -> None:
    # tensordict's context managers (TorchRL's losses use them) replace a KeyboardInterrupt
    # or SystemExit raised inside them with "Converting a tensordict to boolean value is not
    # permitted"; a Ctrl-C or the driver's SIGTERM there must still stop the run, not record
    # it failed
    def update(self: DQNAgent) -> float:
        with TensorDict({}, []).lock_():
            raise interrupt()

    monkeypatch.setattr(DQNAgent, "update", update)
    with pytest.raises(interrupt):
        run_one(specs[0])


def test_a_crash_inside_a_tensordict_context_is_a_failed_run(
        specs: list[RunSpec], monkeypatch: pytest.MonkeyPatch) -> None:
    def update(self: DQNAgent) -> float:
        with TensorDict({}, []).lock_():
            raise ValueError("boom")

    monkeypatch.setattr(DQNAgent, "update", update)
    record = run_one(specs[0])
    assert record.status == "failed" and record.error.startswith("ValueError: boom")
