"""The online monitor (harness/detectors/online.py): serials, pre-use scores, record events,
defense weights — on hand-made batches with a detector whose score is a stored field."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from attacks.base import FLAG_KEY
from harness.detectors import Detector
from harness.detectors.online import RESIDUAL_KEY, DefenseRule, TransitionMonitor, modified_z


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
