"""LayerNorm inside the critic's MLPs (DroQ, PQN)."""

from __future__ import annotations

from typing import ClassVar

from torch import nn

from harness.registry import REGULARIZERS, ComponentConfig
from harness.regularizers.base import ALL_CRITICS, Regularizer, insert_in_mlps


class LayerNormConfig(ComponentConfig):
    """Whether the norm has a learned gain and bias."""

    elementwise_affine: bool = True


@REGULARIZERS.register("layer_norm", config=LayerNormConfig)
class LayerNormRegularizer(Regularizer):
    """nn.LayerNorm after every Linear of the critic's MLPs (Linear→Dropout→Norm→Act)."""

    applies_to: ClassVar[frozenset[str]] = ALL_CRITICS

    def modify_body(self, body: nn.Module) -> nn.Module:
        return insert_in_mlps(
            body, lambda linear: nn.LayerNorm(linear.out_features,
                                              elementwise_affine=self.config.elementwise_affine),
            (nn.Dropout,), "layer_norm")
