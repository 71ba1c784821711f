"""Coupled L2: an explicit penalty added to the loss (CoinRun; mixreg's Rainbow)."""

from __future__ import annotations

from typing import Annotated, ClassVar

import torch
from pydantic import Field
from torch import nn

from harness.registry import REGULARIZERS, ComponentConfig
from harness.regularizers.base import ALL_CRITICS, Regularizer


class L2Config(ComponentConfig):
    """The penalty coefficient λ (CoinRun sweeps 0.1e-4–2.5e-4; mixreg uses 1e-4)."""

    coef: Annotated[float, Field(gt=0.0, le=1.0)] = 1e-4


def l2_penalty(module: nn.Module, coef: float) -> torch.Tensor:
    """λ · Σ ‖w‖² / 2 over the weights of ``module`` — every parameter with ≥ 2 dimensions
    (weight matrices, embeddings); biases and LayerNorm gains are left out."""
    weights = [p for p in module.parameters() if p.ndim >= 2]
    return coef * 0.5 * sum(w.pow(2).sum() for w in weights)


@REGULARIZERS.register("l2", config=L2Config)
class L2Regularizer(Regularizer):
    """Coupled L2: loss += coef · Σ‖w‖²/2 over the online network's non-bias weights."""

    applies_to: ClassVar[frozenset[str]] = ALL_CRITICS

    def loss_term(self, qnet: nn.Module) -> torch.Tensor:
        return l2_penalty(qnet, self.config.coef)
