"""Dropout inside the critic's MLPs (CoinRun; DroQ), active only where gradients flow."""

from __future__ import annotations

from typing import Annotated, ClassVar

import torch
from pydantic import Field
from torch import nn
from torch.nn import functional as F

from harness.registry import REGULARIZERS, ComponentConfig
from harness.regularizers.base import ALL_CRITICS, Regularizer, insert_in_mlps


class DropoutConfig(ComponentConfig):
    """The drop probability p (CoinRun uses 0.05–0.25)."""

    rate: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.1


class GradientPathDropout(nn.Dropout):
    """``nn.Dropout`` that drops only in training mode *and* when its input carries a
    gradient, i.e. in the online network's forward pass that the update differentiates.

    DQNLoss evaluates the target network (and Double DQN's online argmax) on detached
    parameters through the same module, so without this the targets would be computed with
    dropout too (DroQ's ``target_drop_rate``); here they see the full network, as target nets
    in ``eval()`` would. Acting (under ``no_grad``) and evaluation (``eval()``) never drop.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.requires_grad:
            return F.dropout(x, self.p, training=True, inplace=self.inplace)
        return x


@REGULARIZERS.register("dropout", config=DropoutConfig)
class DropoutRegularizer(Regularizer):
    """Dropout(rate) after every Linear of the critic's MLPs; off for targets and acting."""

    applies_to: ClassVar[frozenset[str]] = ALL_CRITICS

    def modify_body(self, body: nn.Module) -> nn.Module:
        return insert_in_mlps(body, lambda _: GradientPathDropout(self.config.rate), (),
                              "dropout")
