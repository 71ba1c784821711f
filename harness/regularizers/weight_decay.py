"""Decoupled weight decay: AdamW (Loshchilov & Hutter 2019) instead of Adam + an L2 term."""

from __future__ import annotations

from typing import Annotated, ClassVar

from pydantic import Field

from harness.registry import REGULARIZERS, ComponentConfig
from harness.regularizers.base import ALL_CRITICS, Regularizer


class WeightDecayConfig(ComponentConfig):
    """The decoupled decay λ; each step shrinks a weight by lr · λ · w (torch's AdamW default
    λ = 1e-2)."""

    coef: Annotated[float, Field(gt=0.0, le=1.0)] = 1e-2


@REGULARIZERS.register("weight_decay", config=WeightDecayConfig)
class WeightDecayRegularizer(Regularizer):
    """Decoupled decay: fused AdamW, w ← w − lr·coef·w on the non-bias weights each step."""

    applies_to: ClassVar[frozenset[str]] = ALL_CRITICS

    def optimizer_options(self) -> dict[str, float]:
        return {"weight_decay": self.config.coef}
