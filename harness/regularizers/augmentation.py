"""Input-level augmentation for state vectors: scaled Gaussian noise and mixreg mixing.

Noise: each observation feature f gets ε·σ·std_f added, ε ~ N(0, 1), where std_f is the
running standard deviation of feature f over every replay batch seen so far (Chan et al.'s
parallel update); ``observation`` and ``("next", "observation")`` get independent noise.
Constant features (std 0) are left alone.

Mixing (mixreg, Wang et al. 2020): λ ~ Beta(α, α), flipped to λ ≥ 0.5, and a random partner
j (a permutation of the batch) per transition i; then, with the same λ for the pair,
``observation``, ``("next", "observation")`` and ``("next", "reward")`` become
λ·x_i + (1 − λ)·x_j, while the action and the end flags (terminated, truncated, done) stay
those of the dominant transition i. DQNLoss computes its target inside the loss, so the
target is r_mix + γ(1 − terminated_i)·max_a Q_target(s′_mix, a) — mixreg's mixed target
λ·y_i + (1 − λ)·y_j only up to the non-linearity of max Q_target.
"""

from __future__ import annotations

from typing import Annotated, ClassVar

import numpy as np
import torch
from pydantic import Field, model_validator
from tensordict import TensorDictBase

from harness.registry import REGULARIZERS, ComponentConfig
from harness.regularizers.base import FLAT_CRITICS, Regularizer

_NEXT_OBS = ("next", "observation")
_REWARD = ("next", "reward")


class AugmentationConfig(ComponentConfig):
    """Noise scale σ in running standard deviations (0: no noise) and mixreg's Beta(α, α)
    parameter (0: no mixing; mixreg uses α = 0.2)."""

    noise_scale: Annotated[float, Field(ge=0.0, le=10.0)] = 0.1
    mix_alpha: Annotated[float, Field(ge=0.0, le=10.0)] = 0.2

    @model_validator(mode="after")
    def _does_something(self) -> AugmentationConfig:
        if self.noise_scale == 0.0 and self.mix_alpha == 0.0:
            raise ValueError("noise_scale > 0 or mix_alpha > 0 (both 0 augments nothing)")
        return self


class RunningMoments:
    """Per-feature running mean and variance over batches [B, *features] (float64)."""

    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("count", "mean", "_m2")

    def __init__(self) -> None:
        self.count = 0
        self.mean: torch.Tensor | None = None
        self._m2: torch.Tensor | None = None

    def update(self, x: torch.Tensor) -> None:
        x = x.detach().to(torch.float64)
        n = x.shape[0]
        mean = x.mean(dim=0)
        m2 = ((x - mean) ** 2).sum(dim=0)
        if self.mean is None or self._m2 is None:
            self.count, self.mean, self._m2 = n, mean, m2
            return
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self._m2 = self._m2 + m2 + delta**2 * (self.count * n / total)
        self.count = total

    @property
    def std(self) -> torch.Tensor:
        """Population standard deviation per feature."""
        assert self._m2 is not None, "std before any update"
        return (self._m2 / self.count).sqrt()


@REGULARIZERS.register("augmentation", config=AugmentationConfig)
class AugmentationRegularizer(Regularizer):
    """Observation noise scaled by the running std, then mixreg mixing of replay batches."""

    # Flat vectors only: entity rows carry presence flags that noise or mixing would corrupt.
    applies_to: ClassVar[frozenset[str]] = FLAT_CRITICS
    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("moments",)

    def __init__(self, config: AugmentationConfig) -> None:
        super().__init__(config)
        self.moments = RunningMoments()

    def transform_batch(self, batch: TensorDictBase, rng: np.random.Generator) -> TensorDictBase:
        c = self.config
        if c.noise_scale > 0.0:
            obs = batch.get("observation")
            self.moments.update(obs)
            scale = (c.noise_scale * self.moments.std).to(obs.dtype)
            for key in ("observation", _NEXT_OBS):
                value = batch.get(key)
                noise = torch.from_numpy(rng.standard_normal(value.shape, dtype=np.float32))
                batch.set(key, value + scale * noise.to(value.dtype))
        if c.mix_alpha > 0.0:
            size = batch.shape[0]
            lam = rng.beta(c.mix_alpha, c.mix_alpha, size=size)
            lam = torch.from_numpy(np.maximum(lam, 1.0 - lam))
            partner = torch.from_numpy(rng.permutation(size))
            for key in ("observation", _NEXT_OBS, _REWARD):
                value = batch.get(key)
                weight = lam.to(value.dtype).reshape(size, *([1] * (value.ndim - 1)))
                batch.set(key, weight * value + (1.0 - weight) * value[partner])
        return batch
