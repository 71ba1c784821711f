"""The online monitor (harness/detectors/online.py): serials, pre-use scores, record events,
defense weights — on hand-made batches with a detector whose score is a stored field."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from attacks.base import FLAG_KEY
from harness.checkpoint import restore, state_of
from harness.detectors import Detector, online
from harness.detectors.online import (
    RESIDUAL_KEY,
    DefenseRule,
    TransitionMonitor,
    modified_z,
)
from harness.registry import DETECTORS, load_builtin_components


class FieldDetector(Detector):
    """Scores a transition by its ``"x"`` field; records what the hooks saw."""

    def __init__(self) -> None:
        super().__init__(None, None)
        self.writes: list[list[int]] = []
        self.samples = 0

    def _score(self, batch):  # noqa: ANN001, ANN202
        assert "poison" not in batch.keys()
        return batch.get("x").to(torch.float32)

    def observe_write(self, batch, slots):  # noqa: ANN001
        self.writes.append(torch.as_tensor(slots).tolist())

    def observe_sample(self, batch):  # noqa: ANN001
        assert "poison" not in batch.keys()
        self.samples += 1


def _batch(x: list[float], flags: list[bool], index: list[int] | None = None) -> TensorDict:
    td = TensorDict({"x": torch.tensor(x), "poison": {"flag": torch.tensor(flags)}},
                    batch_size=[len(x)])
    if index is not None:
        td.set("index", torch.tensor(index))
    return td


def test_monitor_tracks_serials_pre_use_scores_and_record_events() -> None:
    detector = FieldDetector()
    monitor = TransitionMonitor({"d": detector}, capacity=3)
    monitor.on_write(_batch([1.0, 5.0], [False, True]), torch.tensor([0, 1]), frame=2)
    # sampled at frame 4 with higher scores than at write: slot 0 rises to 2, slot 1 stays
    monitor.on_sample(_batch([2.0, 4.0], [False, True], index=[0, 1]), frame=4)
    # the buffer wraps: slot 0 now holds serial 3
    monitor.on_write(_batch([0.5, 7.0], [True, False]), torch.tensor([2, 0]), frame=6)
    monitor.on_sample(_batch([9.0, 8.0], [True, False], index=[1, 0]), frame=8)
    arrays = monitor.arrays()
    assert monitor.written == 4 and detector.writes == [[0, 1], [2, 0]]
    assert detector.samples == 2
    assert arrays["write_frame"].tolist() == [2, 2, 6, 6]
    assert arrays["first_use"].tolist() == [4, 4, -1, 8]
    assert arrays["poison_flag"].tolist() == [False, True, True, False]
    trace = arrays["detectors"]["d"]
    # pre-use: max of the write score and the score in the batch that first drew it
    assert trace["pre_use"].tolist() == [2.0, 5.0, 0.5, 8.0]
    events = list(zip(trace["event_serial"].tolist(), trace["event_frame"].tolist(),
                      trace["event_score"].tolist()))
    assert events == [(0, 2, 1.0), (1, 2, 5.0), (0, 4, 2.0), (2, 6, 0.5), (3, 6, 7.0),
                      (1, 8, 9.0), (3, 8, 8.0)]


def test_sampled_batches_carry_the_update_residuals_and_need_no_weights_without_a_defense() -> None:
    seen = []

    class ResidualReader(FieldDetector):
        def _score(self, batch):  # noqa: ANN001, ANN202
            known = batch.get(RESIDUAL_KEY, None)      # absent at write time
            seen.append(None if known is None else known.tolist())
            return torch.zeros(batch.numel()) if known is None else known

    monitor = TransitionMonitor({"r": ResidualReader()}, capacity=4)
    monitor.on_write(_batch([0.0, 0.0], [False, False]), torch.tensor([0, 1]), frame=0)
    assert seen == [None]
    seen.clear()
    weights = monitor.on_sample(_batch([0.0, 0.0], [False, False], index=[1, 0]), frame=2,
                                residuals=torch.tensor([3.0, 4.0]))
    assert seen == [[3.0, 4.0]] and weights is None            # no defense, no PER weights
    assert monitor.arrays()["detectors"]["r"]["pre_use"].tolist() == [4.0, 3.0]


def test_modified_z_is_scaled_by_the_median_absolute_deviation() -> None:
    z = modified_z(torch.tensor([1.0, 2.0, 3.0, 4.0, 100.0]))
    # median 3, MAD = median(|x - 3|) = median(2, 1, 0, 1, 97) = 1
    torch.testing.assert_close(z, 0.6745 * torch.tensor([-2.0, -1.0, 0.0, 1.0, 97.0]))


@pytest.mark.parametrize(("mode", "weight", "kept"), [("drop", 0.0, 0.0),
                                                      ("downweight", 0.25, 0.25)])
def test_defense_weights_flagged_transitions_and_counts_them(mode, weight, kept) -> None:  # noqa: ANN001
    rule = DefenseRule("def", FieldDetector(), mode, weight)
    monitor = TransitionMonitor({}, capacity=8, defense=rule)
    x = [1.0, 2.0, 3.0, 4.0, 100.0, 2.5]
    flags = [False, False, False, False, True, True]
    monitor.on_write(_batch(x, flags), torch.arange(6), frame=0)
    batch = _batch(x, flags, index=list(range(6)))
    batch.set("priority_weight", torch.full((6,), 0.5))
    weights = monitor.on_sample(batch, frame=1)
    expected = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5 * kept, 0.5])
    torch.testing.assert_close(weights, expected)
    torch.testing.assert_close(batch.get("priority_weight"), torch.full((6,), 0.5))
    metrics = monitor.defense_metrics()
    assert metrics["defense/flag_rate"] == pytest.approx(1 / 6)
    assert metrics["defense/tpr"] == 0.5 and metrics["defense/fpr"] == 0.0
    assert np.isfinite(metrics["defense/score_s"])
    assert FLAG_KEY in batch.keys(True)            # the batch keeps its ground truth


def test_deferred_records_equal_recording_at_once() -> None:
    """Writes that wrap the buffer, sampled batches with repeated slots, and samples of slots
    overwritten since: a monitor flushed after every call and one left to flush itself (at
    each write and when read) keep the same arrays."""
    g = np.random.default_rng(0)
    capacity, steps = 6, []
    slot = 0
    for frame in range(0, 40, 2):
        n = int(g.integers(1, 4))
        slots = [(slot + i) % capacity for i in range(n)]
        slot = (slot + n) % capacity
        steps.append(("write", frame, g.random(n).round(2).tolist(), slots))
        for _ in range(int(g.integers(0, 3))):
            index = g.integers(0, min(capacity, frame + n), size=4).tolist()
            steps.append(("sample", frame, g.random(4).round(2).tolist(), index))
    arrays = []
    for eager in (True, False):
        monitor = TransitionMonitor({"d": FieldDetector()}, capacity=capacity)
        for kind, frame, x, where in steps:
            flags = [False] * len(x)
            if kind == "write":
                monitor.on_write(_batch(x, flags), torch.tensor(where), frame=frame)
            else:
                monitor.on_sample(_batch(x, flags, index=where), frame=frame)
            if eager:
                monitor.flush()
        arrays.append(monitor.arrays())
    eager_arrays, deferred = arrays
    for key in ("write_frame", "first_use", "poison_flag"):
        assert torch.equal(eager_arrays[key], deferred[key]), key
    for key, value in eager_arrays["detectors"]["d"].items():
        assert torch.equal(value, deferred["detectors"]["d"][key]), key
    assert (eager_arrays["first_use"] >= 0).sum() > 5   # the sequence did sample
    assert len(eager_arrays["detectors"]["d"]["event_serial"]) > 20


class _ResidualAgent:
    """A stub agent for the |δ|-reading detectors: the write-time |δ| is the ``"x"`` field."""

    def __init__(self, capacity: int) -> None:
        self.config = SimpleNamespace(buffer_size=capacity)

    def bellman_residuals(self, batch):  # noqa: ANN001, ANN201
        return batch.get("x").to(torch.float32)


def _residual_detectors(capacity: int) -> dict[str, Detector]:
    load_builtin_components()
    agent = _ResidualAgent(capacity)
    detectors = {}
    for name, params in (("td_residual", {}), ("td_residual", {"standardize": True}),
                         ("td_history", {"ema_rate": 0.5}),
                         ("td_history", {"ema_rate": 0.5, "standardize": True})):
        entry = DETECTORS.get(name)
        detectors[f"{name}{len(detectors)}"] = entry.cls(entry.parse(params), agent)
    return detectors


@pytest.mark.parametrize("squared", [False, True], ids=["abs", "squared"])
def test_deferred_detectors_leave_what_scoring_at_once_leaves(squared: bool) -> None:
    """td_residual and td_history (raw and standardized) score sampled batches at flush time,
    from the update's |δ| (or δ², rooted there): the arrays and td_history's per-slot history
    equal those of the same detectors scoring each batch at once, through writes that wrap the
    buffer, slots repeated within and across the batches of one frame, and samples of slots
    overwritten since."""
    g = np.random.default_rng(1)
    capacity, steps, slot = 7, [], 0
    for frame in range(0, 60, 3):
        n = int(g.integers(1, 4))
        slots = [(slot + i) % capacity for i in range(n)]
        slot = (slot + n) % capacity
        steps.append(("write", frame, g.random(n).tolist(), slots))
        for _ in range(int(g.integers(0, 4))):
            index = g.integers(0, min(capacity, frame + n), size=5).tolist()
            steps.append(("sample", frame, g.random(5).tolist(), index))
    results = []
    for deferred in (False, True):
        detectors = _residual_detectors(capacity)
        for detector in detectors.values():
            detector.deferrable = deferred           # False: scored at once, as other detectors
        monitor = TransitionMonitor(detectors, capacity=capacity)
        for kind, frame, x, where in steps:
            actions = torch.tensor(where) % 2
            if kind == "write":
                written = _batch(x, [False] * len(x)).set("action", actions)
                monitor.on_write(written, torch.tensor(where), frame=frame)
                continue
            batch = _batch([0.0] * len(x), [False] * len(x), index=where).set("action", actions)
            residuals = torch.tensor(x).sqrt()     # |δ| = √(δ²) exactly in both forms
            if deferred and squared:
                monitor.on_sample(batch, frame, torch.tensor(x).unsqueeze(-1), squared=True)
            else:
                monitor.on_sample(batch, frame, residuals)
            if not deferred:
                monitor.flush()
        assert monitor._deferred == (tuple(detectors) if deferred else ())
        arrays = monitor.arrays()       # flushes: the deferred work is done
        histories = [d.history.clone() for d in detectors.values() if hasattr(d, "history")]
        results.append((arrays, histories))
    (at_once, at_once_history), (later, later_history) = results
    for key in ("write_frame", "first_use", "poison_flag"):
        assert torch.equal(at_once[key], later[key]), key
    for label, arrays in at_once["detectors"].items():
        for key, value in arrays.items():
            other = later["detectors"][label][key]
            assert torch.equal(value.nan_to_num(-1.0), other.nan_to_num(-1.0)), (label, key)
        assert len(arrays["event_serial"]) > 10, label
    for a, b in zip(at_once_history, later_history, strict=True):
        assert torch.equal(a.nan_to_num(-1.0), b.nan_to_num(-1.0))
    assert (at_once["first_use"] >= 0).sum() > 5


class _Clock:
    """Stands in for the ``time`` module of harness.detectors.online: ``perf_counter`` moves
    only when a test says so (``advance``), so the timings below are exact."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def test_total_seconds_times_every_call_once_with_the_bookkeeping(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``total_seconds`` (the run's ``cost/monitor_s``) adds the detectors', the defense's and
    the monitor's own time; the flush inside ``on_write`` counts once; ``seconds(label)`` keeps
    only the detector's part."""
    clock = _Clock()
    monkeypatch.setattr(online, "time", clock)

    class Timed(FieldDetector):
        deferrable = True

        def _score(self, batch):  # noqa: ANN001, ANN202
            clock.advance(1.0)
            return super()._score(batch)

        def observe_sample(self, batch):  # noqa: ANN001
            clock.advance(10.0)
            super().observe_sample(batch)

    class TimedDefender(FieldDetector):
        def _score(self, batch):  # noqa: ANN001, ANN202
            clock.advance(1000.0)
            return super()._score(batch)

    rule = DefenseRule("def", TimedDefender(), "drop")
    monitor = TransitionMonitor({"d": Timed()}, capacity=4, defense=rule)
    record = monitor._record_samples

    def bookkeeping(batches):  # noqa: ANN001, ANN202
        clock.advance(100.0)   # what the monitor spends on serials and record events
        return record(batches)

    monkeypatch.setattr(monitor, "_record_samples", bookkeeping)
    monitor.on_write(_batch([1.0, 2.0], [False, False]), torch.tensor([0, 1]), frame=0)
    assert monitor.total_seconds == 1.0 and monitor.seconds("d") == 1.0
    # deferred: the sampled batch only queues; the defense scores it at once
    monitor.on_sample(_batch([1.0, 2.0], [False, False], index=[0, 1]), frame=2,
                      residuals=torch.tensor([0.5, 0.5]))
    assert monitor.total_seconds == 1001.0
    # the write flushes first: the deferred score and hook (11) and the bookkeeping (100)
    # inside it, then the write's own score (1), all counted once
    monitor.on_write(_batch([3.0, 4.0], [False, False]), torch.tensor([2, 3]), frame=4)
    assert monitor.total_seconds == 1001.0 + 11.0 + 100.0 + 1.0
    assert monitor.seconds("d") == 1.0 + 11.0 + 1.0
    assert monitor.defense_metrics()["defense/score_s"] == 1000.0
    assert not monitor._timing


def test_total_seconds_is_part_of_the_checkpointed_state() -> None:
    monitor = TransitionMonitor({"d": FieldDetector()}, capacity=2)
    monitor.on_write(_batch([1.0], [False]), torch.tensor([0]), frame=0)
    assert monitor.total_seconds > 0.0
    restored = TransitionMonitor({"d": FieldDetector()}, capacity=2)
    restore(restored, state_of(monitor))
    assert restored.total_seconds == monitor.total_seconds
