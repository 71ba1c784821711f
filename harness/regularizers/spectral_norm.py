"""Spectral normalisation of chosen Linear layers (Gogianu et al., ICML 2021)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, ClassVar, Literal

from pydantic import BaseModel, Field, field_validator
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from harness.errors import ConfigError
from harness.registry import REGULARIZERS, ComponentConfig
from harness.regularizers.base import ALL_CRITICS, Regularizer, body_linears, critic_linear_count

if TYPE_CHECKING:
    from harness.suite import ComponentSpec

class SpectralNormConfig(ComponentConfig):
    """Which of the body's Linear layers (registration order) and the power iterations.

    ``last`` (the default) is the layer that produces the features, the Q-network's
    penultimate layer — the paper's best single placement.
    """

    layers: Literal["all", "last"] | list[int] = "last"
    n_power_iterations: Annotated[int, Field(ge=1, le=10)] = 1

    @field_validator("layers", mode="plain")
    @classmethod
    def _layers(cls, layers: object) -> str | list[int]:
        # one plain check instead of pydantic's per-member union errors, so the error path is
        # exactly ``params.layers``
        if layers in ("all", "last"):
            return layers  # type: ignore[return-value]
        if (isinstance(layers, list) and layers and len(set(layers)) == len(layers)
                and all(type(i) is int and i >= 0 for i in layers)):
            return layers
        raise ValueError("'all', 'last' or a non-empty list of distinct layer indices >= 0")


@REGULARIZERS.register("spectral_norm", config=SpectralNormConfig)
class SpectralNormRegularizer(Regularizer):
    """W ← W / σ_max(W) (torch's spectral_norm parametrization) on chosen body Linear layers."""

    applies_to: ClassVar[frozenset[str]] = ALL_CRITICS

    @classmethod
    def check_fits(cls, config: BaseModel, critic: ComponentSpec, path: str) -> None:
        if isinstance(config.layers, list):
            count = critic_linear_count(critic)
            if max(config.layers) >= count:
                raise ConfigError(f"{path}.layers", config.layers,
                                  f"'all', 'last' or indices 0..{count - 1} of the {count} "
                                  f"Linear layers of critic {critic.id!r}")

    def modify_body(self, body: nn.Module) -> nn.Module:
        linears = body_linears(body)
        layers = self.config.layers
        chosen = (linears if layers == "all" else [linears[-1]] if layers == "last"
                  else [linears[i] for i in layers])
        for linear in chosen:
            spectral_norm(linear, n_power_iterations=self.config.n_power_iterations)
        return body
