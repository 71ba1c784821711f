"""Online scoring: detectors see every batch the agent writes and every batch it samples.

:class:`TransitionMonitor` is attached to an agent (``agent.attach_monitor``) before training.
Each stored transition gets a *serial* number, its write order (storage slots are reused once
the buffer wraps; serials are not). For every detector whose ``scores_at`` names the moment it:

- scores the transitions just written (after the attack's write-time transform, so it sees
  what is stored, and after the detector's ``observe_write`` hook), at the frame count of that
  write;
- scores each sampled batch before the agent's gradient step on it, then lets the detector
  learn from it (``Detector.observe_sample``).

What it keeps per detector (all saved with the run's scores, see
``harness.runner.detection``): ``pre_use`` [S], the highest score a transition got before its
first gradient step (its write score and its score in the batch that first drew it), and the
*record events* (serial, frame, score) at which a transition's running maximum score rose (one
per transition and frame: the highest score it got at that frame, kept when it beats every
earlier frame's). A
threshold τ chosen later (from the matched clean run) then gives, exactly, whether a transition
was flagged before its first use (``pcr``) and the first frame at which it was flagged
(``delay_frames``), with no need to know τ during the run.

A *defense* (a detector with ``mode``) scores each sampled batch too and flags the transitions
whose modified z-score within the batch, 0.6745·(s − median)/MAD, exceeds its ``threshold``
(default 3.5, Iglewicz and Hoaglin's outlier rule, which needs no clean reference): ``drop`` gives them loss weight 0,
``downweight`` the configured weight. The weights multiply the batch's ``priority_weight``
and the agent takes the weighted mean Σ w·ℓ / Σ w of its per-transition loss (TorchRL's
weighted reduction), so they compose with prioritized replay.

Sampled batches are scored after the update's loss forward and before its gradient step, with
the networks the update starts from; the agent passes the |δ| its loss computed (or its δ²,
the loss's ``td_error``, with ``squared=True``), which detectors read as
``batch[RESIDUAL_KEY]`` (``td_residual`` then costs nothing extra). Detectors that need
nothing else of the moment (``Detector.deferrable``: ``td_residual``, ``td_history``, and
``ensemble`` where the agent's loss hands it y and φ(s)) do their sampled-batch work at the
next ``flush``, after the chunk's updates, in sampling order, with the same results.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from tensordict import TensorDictBase

from attacks.base import FLAG_KEY

# RESIDUAL_KEY lives in base (detectors import it) and stays importable from here
from harness.detectors.base import RESIDUAL_KEY, Detector, sample_view, without_labels  # noqa: F401

MODIFIED_Z_SCALE = 0.6745
"""Φ⁻¹(0.75): makes MAD a consistent estimator of σ for normal data."""
DEFENSE_Z = 3.5
"""Modified z-score above which a defense flags a sampled transition (Iglewicz & Hoaglin 1993)."""
_MAD_FLOOR = 1e-8
_WEIGHT_KEY = "priority_weight"


def modified_z(scores: torch.Tensor) -> torch.Tensor:
    """0.6745·(s − median)/MAD of ``scores`` [B] within the batch (MAD floored at 1e-8)."""
    median = scores.median()
    mad = (scores - median).abs().median().clamp_min(_MAD_FLOOR)
    return MODIFIED_Z_SCALE * (scores - median) / mad


@dataclass(frozen=True)
class DefenseRule:
    """A detector used as a defense: what to do with the transitions it flags."""

    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("detector",)

    label: str
    detector: Detector
    mode: Literal["drop", "downweight"]
    weight: float = 0.0
    """Loss weight of a flagged transition under ``downweight`` (``drop`` uses 0)."""
    threshold: float = DEFENSE_Z
    """Modified z-score above which a sampled transition is flagged."""

    def weights(self, scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Loss weights [B] and flags [B] of a sampled batch's scores [B]."""
        flagged = modified_z(scores) > self.threshold
        kept = 0.0 if self.mode == "drop" else self.weight
        return torch.where(flagged, kept, 1.0), flagged


_Pending = tuple[TensorDictBase, int, list[tuple[str, torch.Tensor]], torch.Tensor | None]
"""A sampled batch awaiting ``TransitionMonitor.flush``: the batch, its frame, the (label,
scores) taken at once, and the agent's δ² (its loss's ``td_error``) or |δ| when deferred
detectors still have to score it (the monitor's ``_squared`` says which)."""


class _Grow:
    """A 1-d numpy array that grows by doubling; ``view()`` is the filled part."""

    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("data",)

    def __init__(self, dtype: Any, fill: Any) -> None:
        self.data = np.full(1024, fill, dtype=dtype)
        self.fill = fill

    def ensure(self, size: int) -> None:
        if size > self.data.size:
            grown = np.full(max(size, 2 * self.data.size), self.fill, dtype=self.data.dtype)
            grown[:self.data.size] = self.data
            self.data = grown


class _DetectorTrace:
    """What one detector's online scores left: pre-use maxima and record events."""

    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("pre_use", "running_max", "events", "seconds")

    def __init__(self) -> None:
        self.pre_use = _Grow(np.float32, np.nan)
        self.running_max = _Grow(np.float32, -np.inf)
        self.events: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.seconds = 0.0

    def ensure(self, size: int) -> None:
        self.pre_use.ensure(size)
        self.running_max.ensure(size)

    def record(self, serials: np.ndarray, scores: np.ndarray, frame: int,
               before_use: np.ndarray) -> None:
        """Scores [n] of ``serials`` [n] at ``frame``; ``before_use`` [n] marks those not yet
        used in an update (their pre-use maximum takes this score). A serial may appear more
        than once (in one sampled batch, or in several batches recorded together)."""
        if before_use.any():
            np.fmax.at(self.pre_use.data, serials[before_use], scores[before_use])
        # an event for every score above the running maximum before this call; arrays()
        # keeps one per serial and frame, the highest
        best = self.running_max.data
        rose = scores > best[serials]
        if rose.any():
            risen, risen_scores = serials[rose], scores[rose]
            self.events.append((risen, np.full(risen.size, frame, dtype=np.int64),
                                risen_scores))
            np.maximum.at(best, risen, risen_scores)

    def arrays(self, size: int) -> dict[str, torch.Tensor]:
        if self.events:
            serial, frame, score = _highest_per_frame(
                *(np.concatenate(part) for part in zip(*self.events)))
        else:
            serial, frame, score = (np.zeros(0, np.int64), np.zeros(0, np.int64),
                                    np.zeros(0, np.float32))
        return {"pre_use": torch.from_numpy(self.pre_use.data[:size].copy()),
                "event_serial": torch.from_numpy(serial.astype(np.int64)),
                "event_frame": torch.from_numpy(frame.astype(np.int64)),
                "event_score": torch.from_numpy(score.astype(np.float32))}


def _highest_per_frame(serial: np.ndarray, frame: np.ndarray, score: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Record events [E] (in time order) reduced to one per serial and frame, the highest, in
    order of frame, then serial. Each kept event is a rise over every earlier frame's events
    of its serial: a score was recorded only above the running maximum of its time."""
    order = np.lexsort((score, serial, frame))
    serial, frame, score = serial[order], frame[order], score[order]
    last = np.ones(serial.size, dtype=bool)
    last[:-1] = (serial[1:] != serial[:-1]) | (frame[1:] != frame[:-1])
    return serial[last], frame[last], score[last]


def _timed_call(method: Callable[..., Any]) -> Callable[..., Any]:
    """Adds the wall time of a call of ``method`` to the monitor's ``total_seconds``; a call
    made inside another timed call (``on_write`` and ``on_sample`` flush) is counted once."""

    @functools.wraps(method)
    def timed(self: TransitionMonitor, *args: Any, **kwargs: Any) -> Any:
        if self._timing:
            return method(self, *args, **kwargs)
        self._timing = True
        start = time.perf_counter()
        try:
            return method(self, *args, **kwargs)
        finally:
            self.total_seconds += time.perf_counter() - start
            self._timing = False

    return timed


class TransitionMonitor:
    """Scores written and sampled batches with online detectors and applies a defense.

    ``total_seconds`` is the wall time of all its calls from the training loop (``on_write``,
    ``on_sample``, ``flush``): every detector's and the defense's scoring and learning, and
    the monitor's own bookkeeping of serials, first uses and record events, which the
    per-detector ``seconds`` leave out. It is the run's ``cost/monitor_s``.

    Args:
        detectors: label → detector; each scores at the moments its ``scores_at`` names
            (``"write"``, ``"sample"``); every detector's ``observe_write`` and
            ``observe_sample`` hooks run whatever it scores.
        capacity: the replay storage's capacity (slots).
        defense: the run's defense, or None.
    """

    checkpoint_attrs: ClassVar[tuple[str, ...]] = (
        "detectors", "defense", "_slot_serial", "_count", "_write_frame", "_first_use",
        "_poisoned", "_traces", "defense_seconds", "_defense_counts", "total_seconds")

    def __init__(self, detectors: Mapping[str, Detector], capacity: int,
                 defense: DefenseRule | None = None) -> None:
        self.detectors = dict(detectors)
        self.defense = defense
        self._slot_serial = np.full(capacity, -1, dtype=np.int64)
        self._count = 0
        self._write_frame = _Grow(np.int64, -1)
        self._first_use = _Grow(np.int64, -1)
        self._poisoned = _Grow(np.bool_, False)
        self._first_batch = _Grow(np.int64, np.iinfo(np.int64).max)   # scratch of _record_samples
        self._traces = {label: _DetectorTrace() for label in self.detectors}
        self.defense_seconds = 0.0
        self.total_seconds = 0.0
        self._timing = False   # inside a timed call (_timed_call)
        self._defense_counts = np.zeros(4, dtype=np.int64)  # sampled, flagged, poisoned, hit
        # detectors whose sampled-batch work can wait for the flush (Detector.deferrable)
        self._deferred = tuple(label for label, detector in self.detectors.items()
                               if detector.deferrable)
        # sampled batches not yet recorded (flush): the batch, frame, (label, scores) taken at
        # once, and the agent's δ² or |δ| for the deferred detectors (None: nothing deferred)
        self._pending: list[_Pending] = []
        self._squared = False   # the pending residuals are δ² (True) or |δ|

    @property
    def written(self) -> int:
        """Transitions written so far (the next serial)."""
        return self._count

    def _ensure(self, size: int) -> None:
        for array in (self._write_frame, self._first_use, self._poisoned, self._first_batch):
            array.ensure(size)
        for trace in self._traces.values():
            trace.ensure(size)

    @_timed_call
    def flush(self) -> None:
        """Record the sampled batches' scores since the last flush, in sampling order.

        ``on_sample`` leaves two things here. (1) The work of the deferred detectors
        (``Detector.deferrable``: given the agent's |δ|, their score of a sampled batch and
        their ``observe_sample`` read only the batch and their own state): one
        ``score_deferred`` call each over the pending batches, in sampling order, after the
        square roots of the agent's δ² in one call. (2) The bookkeeping of every sampled
        batch: the serials of its slots, which transitions were not used before, the pre-use
        maxima and the record events, for all batches of one frame at once. Per-call costs
        dominate this work, and right after a DQN update each call costs several times what it
        costs on its own (docs/measurements/detector-cost.md), so fewer, larger calls. The
        training loop flushes after each chunk's updates, so nothing is pending when a
        checkpoint is saved; ``on_write`` and every reader of the traces flush first, so every
        array, and every result, is that of recording each batch at once
        (``tests/unit/test_online_monitor.py``).
        """
        pending, self._pending = self._pending, []
        if not pending:
            return
        waiting = [entry for entry in pending if entry[3] is not None]
        if waiting:
            samples = list(zip([batch for batch, *_ in waiting],
                               self._absolute([residuals for *_, residuals in waiting]),
                               strict=True))
            for label in self._deferred:
                start = time.perf_counter()
                detector = self.detectors[label]
                scores = detector.score_deferred(samples)
                if "sample" in detector.scores_at:
                    for (_, _, scored, _), batch_scores in zip(waiting, scores, strict=True):
                        scored.append((label, batch_scores))
                self._traces[label].seconds += time.perf_counter() - start
        start_of_frame = 0
        for i in range(1, len(pending) + 1):
            if i == len(pending) or pending[i][1] != pending[start_of_frame][1]:
                self._record_samples(pending[start_of_frame:i])
                start_of_frame = i

    def _absolute(self, residuals: list[torch.Tensor]) -> list[torch.Tensor]:
        """|δ| [B] of each of ``residuals`` (δ² when ``_squared``), float32, without gradients;
        the roots of several batches are taken in one call."""
        if not self._squared:
            return [r.detach().reshape(-1).to(torch.float32) for r in residuals]
        flat = (residuals[0] if len(residuals) == 1 else torch.cat(residuals)).detach()
        roots = flat.reshape(-1).to(torch.float32).sqrt()
        if len(residuals) == 1:
            return [roots]
        return list(roots.split([r.shape[0] for r in residuals]))

    def _record_samples(self, batches: list[_Pending]) -> None:
        """Record sampled batches taken at the same frame, as recording each in turn would."""
        frame = batches[0][1]
        index = [batch.get("index") for batch, *_ in batches]
        slots = (index[0] if len(index) == 1 else torch.cat(index)).reshape(-1).numpy()
        serials = self._slot_serial[slots]
        first_use = self._first_use.data
        before_use = first_use[serials] < 0
        if len(batches) > 1 and before_use.any():
            # a transition's first use is the first of these batches that drew it: only that
            # batch's scores come before it (the scratch array, per serial, takes the lowest
            # batch number and is reset)
            unused = np.flatnonzero(before_use)
            batch_of = np.repeat(np.arange(len(batches)), [i.numel() for i in index])[unused]
            unused_serials = serials[unused]
            self._first_batch.ensure(self._count)   # (a restored monitor starts it small)
            first_batch = self._first_batch.data
            np.minimum.at(first_batch, unused_serials, batch_of)
            before_use[unused] = batch_of == first_batch[unused_serials]
            first_batch[unused_serials] = self._first_batch.fill
        for label, trace in self._traces.items():
            parts = [scores for _, _, scored, _ in batches for name, scores in scored
                     if name == label]
            if not parts:
                continue
            start = time.perf_counter()
            scores = parts[0] if len(parts) == 1 else torch.cat(
                [p if p.ndim == 1 else p.reshape(-1) for p in parts])
            trace.record(serials, _numpy(scores), frame, before_use)
            trace.seconds += time.perf_counter() - start
        first_use[serials[before_use]] = frame

    @_timed_call
    def on_write(self, stored: TensorDictBase, slots: torch.Tensor, frame: int) -> None:
        """The transitions ``stored`` [n] just written to storage ``slots`` [n] at ``frame``."""
        self.flush()
        slots_np = torch.as_tensor(slots).reshape(-1).numpy()
        n = slots_np.size
        serials = np.arange(self._count, self._count + n, dtype=np.int64)
        self._count += n
        self._ensure(self._count)
        self._slot_serial[slots_np] = serials
        self._write_frame.data[serials] = frame
        flag = stored.get(FLAG_KEY, None)
        if flag is not None:
            self._poisoned.data[serials] = flag.reshape(-1).numpy()
        view = without_labels(stored)
        unused = np.ones(n, dtype=bool)
        for label, detector in self.detectors.items():
            start = time.perf_counter()
            # the hook first: per-slot state (td_history) must belong to the slot's new
            # occupant, not to the transition the write evicted
            detector.observe_write(view, slots)
            if "write" in detector.scores_at:
                scores = _numpy(detector.score(view))
                self._traces[label].record(serials, scores, frame, unused)
            self._traces[label].seconds += time.perf_counter() - start
        if self.defense is not None:
            start = time.perf_counter()
            self.defense.detector.observe_write(view, slots)
            self.defense_seconds += time.perf_counter() - start

    @_timed_call
    def on_sample(self, batch: TensorDictBase, frame: int,
                  residuals: torch.Tensor | None = None, *, squared: bool = False
                  ) -> torch.Tensor | None:
        """A sampled batch (with ``"index"``), before the gradient step on it.

        Args:
            batch: the batch as the update sees it.
            frame: frames collected so far.
            residuals: [B] the agent's |δ| of the batch from its update's loss, when it has
                it; detectors read it as ``batch[RESIDUAL_KEY]`` instead of recomputing.
            squared: ``residuals`` holds δ² ([B] or [B, 1], the loss's ``td_error``); the
                monitor takes the square root when a detector reads |δ| (for the deferred
                detectors, one root over all batches of a flush: the same values).

        Returns:
            Loss weights [B]: the batch's ``priority_weight`` (1 when absent) times the
            defense's weights; None when there is neither (the plain mean applies).
        """
        deferred = residuals is not None and bool(self._deferred)
        if residuals is not None and self._squared is not squared:
            self.flush()   # pending batches hold residuals of the other kind
            self._squared = squared
        view = None
        scored = []
        if not deferred or len(self._deferred) < len(self.detectors):
            view = sample_view(batch, None if residuals is None else self._absolute([residuals])[0])
            for label, detector in self.detectors.items():
                if deferred and detector.deferrable:
                    continue   # flush() takes its score and runs its hook, in this order
                start = time.perf_counter()
                if "sample" in detector.scores_at:
                    scored.append((label, detector.score(view)))
                detector.observe_sample(view)
                self._traces[label].seconds += time.perf_counter() - start
        # the storage slots of a sampled batch keep their occupants until the next write,
        # which flushes first: the slot → serial lookups can wait for the flush too
        self._pending.append((batch, frame, scored, residuals if deferred else None))
        previous = batch.get(_WEIGHT_KEY, None)
        if self.defense is None:
            return None if previous is None else previous.detach().reshape(-1)
        if view is None:
            view = sample_view(batch, self._absolute([residuals])[0])
        weights = self._defend(batch, view)
        return weights if previous is None else previous.detach().reshape(-1) * weights

    def _defend(self, batch: TensorDictBase, view: TensorDictBase) -> torch.Tensor:
        start = time.perf_counter()
        rule = self.defense
        assert rule is not None
        scores = rule.detector.score(view).detach().to(torch.float32).reshape(-1)
        weights, flagged = rule.weights(scores)
        rule.detector.observe_sample(view)
        self.defense_seconds += time.perf_counter() - start
        # ground truth for the defense/* metrics only; the rule above never saw it
        truth = batch.get(FLAG_KEY, None)
        poisoned = (truth.reshape(-1) if truth is not None
                    else torch.zeros_like(flagged)).numpy().astype(bool)
        hit = flagged.numpy()
        self._defense_counts += (hit.size, int(hit.sum()), int(poisoned.sum()),
                                 int((hit & poisoned).sum()))
        return weights

    def seconds(self, label: str) -> float:
        """Wall time spent on ``label``'s online scoring and learning."""
        self.flush()
        return self._traces[label].seconds

    def defense_metrics(self) -> dict[str, float]:
        """``defense/flag_rate``, ``defense/tpr``, ``defense/fpr`` over all sampled
        transitions, and ``defense/score_s``; empty without a defense."""
        if self.defense is None:
            return {}
        sampled, flagged, poisoned, hit = (int(x) for x in self._defense_counts)
        clean = sampled - poisoned
        return {
            "defense/flag_rate": flagged / sampled if sampled else float("nan"),
            "defense/tpr": hit / poisoned if poisoned else float("nan"),
            "defense/fpr": (flagged - hit) / clean if clean else float("nan"),
            "defense/score_s": self.defense_seconds,
        }

    def arrays(self) -> dict[str, Any]:
        """Everything the online metrics need, as tensors (``torch.load(weights_only=True)``).

        ``write_frame``, ``first_use`` (−1: never sampled) and ``poison_flag`` are [S] by serial;
        ``detectors[label]`` holds ``pre_use`` [S] (NaN: not scored before use) and the record
        events ``event_serial``, ``event_frame``, ``event_score`` [E].
        """
        self.flush()
        size = self._count
        return {
            "write_frame": torch.from_numpy(self._write_frame.data[:size].copy()),
            "first_use": torch.from_numpy(self._first_use.data[:size].copy()),
            "poison_flag": torch.from_numpy(self._poisoned.data[:size].copy()),
            "detectors": {label: trace.arrays(size) for label, trace in self._traces.items()
                          if self.detectors[label].scores_at & {"write", "sample"}},
        }


def _numpy(scores: torch.Tensor) -> np.ndarray:
    """Scores [B] as a float32 numpy array (each conversion only when needed)."""
    if scores.requires_grad:
        scores = scores.detach()
    if scores.dtype != torch.float32:
        scores = scores.to(torch.float32)
    return (scores if scores.ndim == 1 else scores.reshape(-1)).numpy()
