"""``td_residual``: the Bellman residual of each transition under the agent's own networks.

|δ| = |r + γⁿ(1 − terminated)·Q_target(s′, a′) − Q(s, a)|, with a′ = argmax Q(s′) for a double-DQN
agent and argmax Q_target(s′) otherwise: exactly the target of the agent's TorchRL ``DQNLoss``,
which computes it (its ``td_error`` is δ²; ``agent.bellman_residuals``). With ``standardize = true`` the score is the robust
z-score (|δ| − median)/MAD, median and MAD taken per logged action over the scored set (the
batch for ``score``, the whole storage for ``scan``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from harness.detectors.base import RESIDUAL_KEY, SCAN_CHUNK, Detector, without_labels
from harness.registry import DETECTORS, ComponentConfig

_MAD_FLOOR = 1e-8


class TDResidualConfig(ComponentConfig):
    """``td_residual`` parameters.

    Attributes:
        standardize: score the per-action robust z-score of |δ| instead of |δ|.
    """

    standardize: bool = False


def robust_standardize(values: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
    """(x − median)/MAD within each group; ``values`` and ``groups`` are ``[N]``. MAD is the
    median absolute deviation from the group's median, floored at 1e-8; a median of an even
    count is the lower middle value (``torch.median``)."""
    out = torch.empty_like(values)
    for g in torch.unique(groups):
        mask = groups == g
        x = values[mask]
        median = x.median()
        mad = (x - median).abs().median().clamp_min(_MAD_FLOOR)
        out[mask] = (x - median) / mad
    return out


@DETECTORS.register("td_residual", config=TDResidualConfig)
class TDResidualDetector(Detector):
    """|TD residual| under the agent's online and target Q-networks, raw or robust-standardised."""

    needs_q_values: ClassVar[bool] = True
    deferrable: ClassVar[bool] = True   # sampled batches: the update's |δ|, own state

    def residuals(self, batch: TensorDictBase) -> torch.Tensor:
        """|δ| ``[B]`` of ``batch`` (labels removed first): ``agent.bellman_residuals``, or
        the residuals the agent's update already computed for a sampled batch."""
        known = batch.get(RESIDUAL_KEY, None)
        if known is not None:
            return known.reshape(-1)
        return self.agent.bellman_residuals(without_labels(batch))

    def score_deferred(self, samples: list[tuple[TensorDictBase, torch.Tensor]]
                       ) -> list[torch.Tensor]:
        # the score of a sampled batch is the update's |δ| itself (no hook to run)
        if self.config.standardize:
            return super().score_deferred(samples)
        return [residuals.reshape(-1) for _, residuals in samples]

    def _score(self, batch: TensorDictBase) -> torch.Tensor:
        raw = self.residuals(batch)
        if not self.config.standardize:
            return raw
        return robust_standardize(raw, _actions(batch))

    def scan(self, storage: Any, size: int, chunk: int = SCAN_CHUNK) -> torch.Tensor:
        if not self.config.standardize:
            return super().scan(storage, size, chunk)
        raw, actions = [], []
        for lo in range(0, size, chunk):
            batch = without_labels(storage[lo:min(size, lo + chunk)])
            raw.append(self.residuals(batch))
            actions.append(_actions(batch))
        if not raw:
            return torch.zeros(0)
        return robust_standardize(torch.cat(raw), torch.cat(actions))


def _actions(batch: TensorDictBase) -> torch.Tensor:
    action = batch.get("action")
    # one-hot actions (a one-hot action spec) become indices
    return action.argmax(-1) if action.ndim > 1 else action.reshape(-1)
