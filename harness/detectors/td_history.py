"""``td_history``: an exponential moving average of each stored transition's |TD residual|.

A single residual is noisy: the networks move after every update, and a clean transition whose
target has just shifted scores as high as a poisoned one. Work on noisy labels finds a loss that
*stays* high across training a better signal than one loss value (reference/security.md §5.3,
"historical" TD residuals). Per storage slot i, with |δ| the residual under the networks of the
moment (``agent.bellman_residuals``, the agent's own DQNLoss target):

    hᵢ ← |δᵢ|                        when the slot is written (``observe_write``: a slot that is
                                     overwritten after the buffer wraps restarts),
    hᵢ ← (1 − α)·hᵢ + α·|δᵢ|         every time the slot is sampled (``observe_sample``, with the
                                     |δ| the agent's update computed before its gradient step),

α = ``ema_rate``. The score of a transition is its slot's hᵢ: a batch with ``"index"`` (sampled
batches, storage slices) reads its slots, and slots never observed, like a batch without
``"index"``, fall back to the current |δ|. With ``standardize = true`` the score is the robust
z-score (h − median)/MAD per logged action over the scored set, as ``td_residual`` does.

Why a long memory: the residual a transition has when it is written, before the network has
been trained on it, carries most of the signal against reward poisoning; later the network
partly fits the poisoned target and the residual shrinks, while a false terminal flag shows
up better in the later residuals. The default α = 0.02 keeps most of the write-time residual
and some of the later ones: a smaller α detects reward poisoning better and a false terminal
flag worse (docs/measurements/detection-quality.md, "Detector defaults").

A written batch is scored with its own write-time |δ| (the monitor runs ``observe_write``
before it scores the write), a sampled batch with the history *before* that sample (it scores,
then calls ``observe_sample``). Online cost: the write-time |δ| of every written batch (one
``bellman_residuals`` call per write, which its write-time score reuses) and an indexed update
per sampled batch, which reuses the residuals of the agent's own loss
(``harness.detectors.online.RESIDUAL_KEY``).
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar

import numpy as np
import torch
from pydantic import Field
from tensordict import TensorDictBase

from harness.detectors.base import RESIDUAL_KEY, SCAN_CHUNK, Detector, without_labels
from harness.detectors.td_residual import robust_standardize
from harness.registry import DETECTORS, ComponentConfig


class TDHistoryConfig(ComponentConfig):
    """``td_history`` parameters.

    Attributes:
        ema_rate: α, the weight of the newest residual (1 = the residual of the last sample).
            A transition is drawn about 12 times in a 50k-frame DQN run with one update per 10
            frames; with α = 0.02 its write-time residual keeps 78% of the weight after those,
            the later residuals the rest (see the module docstring for why).
        standardize: score the per-action robust z-score of the history instead of its value.
    """

    ema_rate: Annotated[float, Field(gt=0.0, le=1.0)] = 0.02
    standardize: bool = False


def ema_update(history: torch.Tensor, value: torch.Tensor, rate: float) -> torch.Tensor:
    """(1 − rate)·history + rate·value, elementwise; a NaN history (never observed) takes
    ``value``. Shapes ``[N]``, float32 on the CPU; a new tensor.

    The average is ``torch.lerp`` (its CPU kernel rounds as one fused multiply-add, which
    numpy's separate operations would not reproduce); the NaN test and the selection run on
    numpy views of the same memory, cheaper than two more torch calls on a 128-row batch."""
    updated = torch.lerp(history, value, rate)
    unobserved = np.isnan(history.numpy())
    if unobserved.any():
        updated.numpy()[unobserved] = value.numpy()[unobserved]
    return updated


def require_discrete_actions(agent: Any, detector: str) -> None:
    """Raise TypeError when ``agent`` acts in continuous actions only (its class's
    ``action_kinds`` lacks ``discrete``): ``detector`` reads logged actions as indices."""
    kinds = getattr(type(agent), "action_kinds", frozenset({"discrete"}))
    if "discrete" not in kinds:
        raise TypeError(f"detector {detector!r} needs a discrete-action agent (it reads logged "
                        f"actions as indices); {type(agent).__name__} acts in "
                        f"{', '.join(sorted(kinds))} actions")


def action_indices(batch: TensorDictBase) -> torch.Tensor:
    """The logged actions ``[B]`` (int64) of a discrete-action batch; one-hot actions become
    indices."""
    action = batch.get("action")
    return (action.argmax(-1) if action.ndim > 1 else action.reshape(-1)).long()


@DETECTORS.register("td_history", config=TDHistoryConfig)
class TDHistoryDetector(Detector):
    """Per-slot EMA of |TD residual| across updates (initialised at write, updated per sample)."""

    needs_q_values: ClassVar[bool] = True
    deferrable: ClassVar[bool] = True   # sampled batches: the update's |δ|, own state
    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("history",)

    def __init__(self, config: TDHistoryConfig, agent: Any) -> None:
        super().__init__(config, agent)
        # float32 per storage slot: 40 MB for a 10M-transition buffer
        self.history = torch.full((int(agent.config.buffer_size),), float("nan"))
        self._written: tuple[TensorDictBase | None, torch.Tensor] = (None, torch.zeros(0))

    def residuals(self, batch: TensorDictBase) -> torch.Tensor:
        """|δ| ``[B]`` under the current networks; reuses the agent's own on a sampled batch."""
        known = batch.get(RESIDUAL_KEY, None)
        if known is not None:
            return known.reshape(-1).to(torch.float32)
        return self.agent.bellman_residuals(without_labels(batch)).to(torch.float32)

    def observe_write(self, batch: TensorDictBase, slots: torch.Tensor) -> None:
        residuals = self.residuals(batch)
        self.history[torch.as_tensor(slots).reshape(-1)] = residuals
        # the monitor scores the same written batch next: its |δ| is this one
        self._written = (batch, residuals)

    def observe_sample(self, batch: TensorDictBase) -> None:
        self._sampled(self.history.numpy(), batch.get("index"), self.residuals(batch))

    def _sampled(self, history: np.ndarray, index: torch.Tensor, residuals: torch.Tensor
                 ) -> np.ndarray:
        """The EMA step of a sampled batch's slots ``index`` [B] on ``history`` (the history's
        numpy view) with its |δ| [B] (float32); returns the slots' histories before it, where
        a slot never observed has its |δ| (the batch's td_history scores)."""
        # a slot drawn twice in one batch gets the same update twice (same old value, same |δ|);
        # the gather and the scatter are numpy's on the history's memory, cheaper than torch's
        # indexing of a 128-row batch
        slots = (index if index.ndim == 1 else index.reshape(-1)).numpy()
        before = history[slots]                                          # a copy
        value = residuals if residuals.ndim == 1 else residuals.reshape(-1)
        history[slots] = ema_update(torch.from_numpy(before), value, self.config.ema_rate).numpy()
        missing = np.isnan(before)
        if missing.any():
            before[missing] = value.numpy()[missing]
        return before

    def score_deferred(self, samples: list[tuple[TensorDictBase, torch.Tensor]]
                       ) -> list[torch.Tensor]:
        # score() then observe_sample() of each batch, on the history's memory: the score is
        # the history before the batch's EMA step (raw_scores), its |δ| where never observed
        if self.config.standardize:
            return super().score_deferred(samples)
        history = self.history.numpy()
        return [torch.from_numpy(self._sampled(history, batch.get("index"), residuals))
                for batch, residuals in samples]

    def raw_scores(self, batch: TensorDictBase) -> torch.Tensor:
        """h ``[B]`` of the batch's slots, the current |δ| where a slot was never observed."""
        index = batch.get("index", None)
        if index is None:
            written, residuals = self._written
            return residuals if batch is written else self.residuals(batch)
        scores = self.history.numpy()[index.reshape(-1).numpy()]   # a copy
        missing = np.isnan(scores)
        if missing.any():
            scores[missing] = self.residuals(batch[torch.from_numpy(missing)]).numpy()
        return torch.from_numpy(scores)

    def _score(self, batch: TensorDictBase) -> torch.Tensor:
        raw = self.raw_scores(batch)
        if not self.config.standardize:
            return raw
        return robust_standardize(raw, action_indices(batch))

    def scan(self, storage: Any, size: int, chunk: int = SCAN_CHUNK) -> torch.Tensor:
        raw, actions = [], []
        for lo in range(0, size, chunk):
            batch = without_labels(storage[lo:min(size, lo + chunk)])
            raw.append(self.raw_scores(batch))
            actions.append(action_indices(batch))
        if not raw:
            return torch.zeros(0)
        scores = torch.cat(raw)
        return robust_standardize(scores, torch.cat(actions)) if self.config.standardize \
            else scores
