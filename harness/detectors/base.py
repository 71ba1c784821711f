"""The detector protocol: ``score(batch) -> Tensor[B]``, higher = more suspicious.

A detector is built as ``cls(config, agent)`` from its registered config and the trained (or
training) agent whose networks it may use. It sees transitions only through ``score`` and
``scan``, with the ground truth ``("poison", ...)`` removed before any of its code runs
(:func:`without_labels`), so no detector can read the labels (``tests/contract/test_detectors.py``).

Capabilities are class attributes:

- ``needs_q_values``: the detector uses the agent's online and target Q-networks;
- ``action_kinds``: the families' action kinds it can read (the suite validator refuses a
  detector on an env of another kind);
- ``scores_at``: when Bellwether takes its scores, a subset of ``"write"`` (the batch just
  stored, after the attack's write-time transform), ``"sample"`` (each sampled batch, before
  the gradient step on it; ``harness.detectors.online``) and ``"hindsight"`` (a batched scan of
  the whole storage at the end of training);
- ``reads_loss_values``: the detector reads y and φ(s) of a sampled batch
  (:data:`TARGET_KEY`, :data:`FEATURES_KEY`) when the agent's loss formed them, and computes
  them itself otherwise; a DQN agent's loss then sets them (``agent.attach_monitor``), where
  they equal what the detector would compute (a mode-free critic on DQN's direct path);
- ``deferrable``: given the agent's |δ| of a sampled batch (:data:`RESIDUAL_KEY`), the
  detector's score of that batch and its ``observe_sample`` read only the batch and the
  detector's own state, never the networks of the moment, so the online monitor may run them
  after the chunk's updates (``TransitionMonitor.flush``, through ``score_deferred``), in
  sampling order, with the same results. A subclass inherits both; one that changes what it
  scores or learns must check them (``td_residual``'s and ``td_history``'s ``score_deferred``
  skip ``score`` for speed).

Learning detectors (learned models, running statistics) override the hooks ``observe_write``
(every written batch), ``observe_sample`` (every sampled batch, which carries ``"index"``, its
storage slots) and ``fit`` (once, before the hindsight scan); all default to doing nothing.
The same detector instance serves the online scores and the hindsight scan of a run.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from attacks.base import POISON

SCAN_CHUNK = 4096
"""Transitions per batch of a full-storage scan."""
RESIDUAL_KEY = "bellman_residual"
"""Set on a sampled batch's view when the agent's update already computed |δ| of it."""
TARGET_KEY = "bellman_target"
"""Set on a sampled batch by the agent's loss, for detectors with ``reads_loss_values``: the TD
target y [B] the loss regressed Q(s, a) to (DQN's direct path on a mode-free critic only)."""
FEATURES_KEY = "critic_features"
"""Set beside :data:`TARGET_KEY`: the online critic body's features φ(s) [B, F] of the batch's
observations, from the same forward pass as the loss's Q(s, a), detached."""


def without_labels(batch: TensorDictBase) -> TensorDictBase:
    """``batch`` without the ``"poison"`` ground truth: a shallow copy when it has labels,
    ``batch`` itself when it has none (detectors do not write into what they score)."""
    return batch.exclude(POISON) if POISON in batch.keys() else batch


def sample_view(batch: TensorDictBase, residuals: torch.Tensor | None) -> TensorDictBase:
    """What detectors see of a sampled batch: labels removed, as :func:`without_labels` does
    (a shallow copy only when there are labels: the residual key then goes on the sampled
    batch itself, which the update discards), and the agent's |δ| [B] as ``RESIDUAL_KEY``."""
    view = without_labels(batch)
    if residuals is not None:
        view.set(RESIDUAL_KEY, residuals.reshape(view.batch_size))
    return view


class Detector:
    """Base of every ``DETECTORS`` entry."""

    needs_q_values: ClassVar[bool] = False
    # what online learning changes, for exact resume (harness/checkpoint.py)
    checkpoint_attrs: ClassVar[tuple[str, ...]] = ()
    action_kinds: ClassVar[frozenset[str]] = frozenset({"discrete", "continuous"})
    scores_at: ClassVar[frozenset[str]] = frozenset({"write", "sample", "hindsight"})
    deferrable: ClassVar[bool] = False
    reads_loss_values: ClassVar[bool] = False

    def __init__(self, config: Any, agent: Any) -> None:
        self.config = config
        self.agent = agent

    def score(self, batch: TensorDictBase) -> torch.Tensor:
        """Suspicion scores ``[B]`` (float) of the transitions ``batch`` ``[B]``."""
        return self._score(without_labels(batch))

    def observe_write(self, batch: TensorDictBase, slots: torch.Tensor) -> None:
        """Hook: ``batch`` [n] (labels removed) was just written to storage ``slots`` [n]."""

    def observe_sample(self, batch: TensorDictBase) -> None:
        """Hook: the agent sampled ``batch`` (labels removed, ``"index"`` = storage slots)."""

    def score_deferred(self, samples: list[tuple[TensorDictBase, torch.Tensor]]
                       ) -> list[torch.Tensor]:
        """A deferrable detector's work on sampled batches, run later, in sampling order.

        ``samples`` holds (batch, float32 |δ| [B] of the agent's update) per sampled batch, the
        batch as the agent sampled it (labels still in). For each in turn: its scores [B] when
        ``"sample"`` is in ``scores_at`` (the list is empty otherwise), then
        ``observe_sample``; exactly what ``score`` and ``observe_sample`` of
        :func:`sample_view` would give. Deferrable detectors may override it with a cheaper
        loop that gives the same."""
        scores = []
        for batch, residuals in samples:
            view = sample_view(batch, residuals)
            if "sample" in self.scores_at:
                scores.append(self.score(view))
            self.observe_sample(view)
        return scores

    def fit(self, storage: Any, size: int) -> None:
        """Hook: called once before the hindsight scan of the first ``size`` stored transitions."""

    def scan(self, storage: Any, size: int, chunk: int = SCAN_CHUNK) -> torch.Tensor:
        """Scores ``[size]`` of the first ``size`` stored transitions, in batches of ``chunk``."""
        parts = [self.score(storage[lo:min(size, lo + chunk)]) for lo in range(0, size, chunk)]
        return torch.cat(parts) if parts else torch.zeros(0)

    def _score(self, batch: TensorDictBase) -> torch.Tensor:
        """The family's scores of a batch without labels; every registered detector overrides it."""
        raise TypeError(f"{type(self).__name__} is a Detector without _score()")
