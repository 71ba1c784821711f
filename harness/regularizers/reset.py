"""Plasticity-preserving resets (Nikishin et al., ICML 2022, "The Primacy Bias in Deep RL")."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, ClassVar

import torch
from pydantic import BaseModel, Field
from torch import nn
from torch.nn.utils import parametrize

from harness.errors import ConfigError
from harness.registry import REGULARIZERS, ComponentConfig
from harness.regularizers.base import (
    ALL_CRITICS,
    AgentParts,
    Regularizer,
    body_linears,
    critic_linear_count,
)

if TYPE_CHECKING:
    from harness.suite import ComponentSpec


class ResetConfig(ComponentConfig):
    """How many of the last layers, how often, and whether the target follows.

    ``layers`` counts from the output: 1 is the Q head (its Linear layers: one, or the value
    and advantage streams of a dueling head), 2 adds the body's last Linear layer, and so on
    backwards through the body's Linear layers in registration order.
    """

    layers: Annotated[int, Field(ge=1, le=64)] = 1
    every_frames: Annotated[int, Field(gt=0)] = 20_000
    sync_target: bool = True


def reinitialise_linear(layer: nn.Linear) -> None:
    """Give ``layer`` a fresh default ``nn.Linear`` initialisation, in place (through a
    spectral-norm parametrization when there is one, so ``state_dict`` keys stay the same)."""
    fresh = nn.Linear(layer.in_features, layer.out_features, bias=layer.bias is not None)
    weight = (layer.parametrizations.weight.original
              if parametrize.is_parametrized(layer, "weight") else layer.weight)
    with torch.no_grad():
        weight.copy_(fresh.weight)
        if layer.bias is not None:
            layer.bias.copy_(fresh.bias)


@REGULARIZERS.register("reset", config=ResetConfig)
class ResetRegularizer(Regularizer):
    """Re-initialise the last k layers every N frames; the replay buffer is kept."""

    applies_to: ClassVar[frozenset[str]] = ALL_CRITICS
    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("next_reset_frames", "resets_done")

    def __init__(self, config: ResetConfig) -> None:
        super().__init__(config)
        self.next_reset_frames = config.every_frames
        self.resets_done = 0

    @classmethod
    def check_fits(cls, config: BaseModel, critic: ComponentSpec, path: str) -> None:
        count = critic_linear_count(critic) + 1
        if config.layers > count:
            raise ConfigError(f"{path}.layers", config.layers,
                              f"1..{count} (the Q head and the {count - 1} Linear layers of "
                              f"critic {critic.id!r})")

    def reset_layers(self, qnet: nn.Module) -> list[nn.Linear]:
        """The Linear layers that a reset re-initialises: the head's, then the body's from the
        last one backwards, ``layers`` layers in all."""
        body = list(reversed(body_linears(qnet.body)))
        head = [m for m in qnet.head.modules() if isinstance(m, nn.Linear)]
        return head + body[:self.config.layers - 1]

    def on_frames(self, agent: AgentParts, frames: int) -> None:
        if frames < self.next_reset_frames:
            return
        while self.next_reset_frames <= frames:
            self.next_reset_frames += self.config.every_frames
        for layer in self.reset_layers(agent.qnet):
            reinitialise_linear(layer)
            # fresh weights start with fresh Adam moments, as in Nikishin et al.
            for param in layer.parameters():
                agent.optimizer.state.pop(param, None)
        if self.config.sync_target:
            with torch.no_grad():
                agent.loss.target_value_network_params.data.update_(
                    agent.loss.value_network_params.data)
        self.resets_done += 1
