"""Attention critic bodies: ego-attention over entities and self-attention over feature tokens.

``ego_attention`` follows Leurent & Mercat 2019 ("Social attention for autonomous
decision-making in dense traffic") as rl-agents codes it: separate [64, 64] encoders for the ego
row and the other rows, multi-head attention with the ego as the only query over all rows
(itself included), absent rows masked by their presence flag, the combined heads averaged with
the ego embedding, then a [64, 64] decoder; the agent's Q head is the last linear layer.
``token_attention`` applies the same machinery to flat observations: every scalar feature is a
token (its value times a learned vector plus a learned feature embedding) and a learned query
token attends over them.
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar

import torch
from pydantic import Field, model_validator
from torch import nn
from torchrl.modules import MLP

from harness.critics.matching import scale_widths
from harness.registry import CRITICS, ComponentConfig

Widths = Annotated[list[Annotated[int, Field(gt=0, le=4096)]], Field(min_length=1)]


class EgoQueryAttention(nn.Module):
    """One query row attending over key/value rows: [B, D] × [B, N, D] → [B, D].

    Bias-free projections as in rl-agents; ``mask`` [B, N] is True where a row is absent.
    The attention weights of the last call are kept in ``last_weights`` [B, heads, N].
    """

    def __init__(self, feature_dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = feature_dim // heads
        self.query = nn.Linear(feature_dim, feature_dim, bias=False)
        self.key = nn.Linear(feature_dim, feature_dim, bias=False)
        self.value = nn.Linear(feature_dim, feature_dim, bias=False)
        self.combine = nn.Linear(feature_dim, feature_dim, bias=False)
        self.last_weights: torch.Tensor | None = None

    def forward(self, query: torch.Tensor, rows: torch.Tensor,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        *batch, n, dim = rows.shape
        q = self.query(query).reshape(*batch, self.heads, 1, self.head_dim)
        k = self.key(rows).reshape(*batch, n, self.heads, self.head_dim).transpose(-3, -2)
        v = self.value(rows).reshape(*batch, n, self.heads, self.head_dim).transpose(-3, -2)
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(self.head_dim)  # [..., H, 1, N]
        if mask is not None:
            scores = scores.masked_fill(mask[..., None, None, :], -1e9)
        weights = scores.softmax(dim=-1)
        self.last_weights = weights.squeeze(-2).detach()
        out = (weights @ v).reshape(*batch, dim)
        return self.combine(out)


class EgoAttentionConfig(ComponentConfig):
    """Leurent & Mercat 2019, Table 1: encoder [64, 64], 2 heads, decoder [64, 64]."""

    encoder: Widths = [64, 64]
    heads: Annotated[int, Field(gt=0, le=64)] = 2
    decoder: Widths = [64, 64]
    presence_index: Annotated[int, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _heads_divide(self) -> EgoAttentionConfig:
        if self.encoder[-1] % self.heads:
            raise ValueError(f"heads ({self.heads}) dividing the last encoder width "
                             f"({self.encoder[-1]})")
        return self


@CRITICS.register("ego_attention", config=EgoAttentionConfig)
class EgoAttentionCritic(nn.Module):
    """Entity rows [B, N, F] (ego first, presence flag) → features through ego-attention."""

    observation_kinds: ClassVar[frozenset[str]] = frozenset({"entities"})

    def __init__(self, config: EgoAttentionConfig, observation_shape: tuple[int, ...]) -> None:
        super().__init__()
        if len(observation_shape) != 2:
            raise ValueError(f"ego_attention reads [entities, features] observations; "
                             f"given shape {observation_shape}")
        features = observation_shape[-1]
        self.presence_index = config.presence_index
        width = config.encoder[-1]
        self.ego_encoder = _mlp(features, config.encoder)
        self.others_encoder = _mlp(features, config.encoder)
        self.attention = EgoQueryAttention(width, config.heads)
        self.decoder = _mlp(width, config.decoder)
        self.feature_dim = config.decoder[-1]

    @classmethod
    def scaled_config(cls, config: EgoAttentionConfig, factor: float) -> EgoAttentionConfig:
        """Encoder and decoder widths × ``factor``; the attention width stays a multiple of
        the head count."""
        encoder = scale_widths(config.encoder[:-1], factor) + scale_widths(
            config.encoder[-1:], factor, multiple=config.heads)
        return config.model_copy(update={"encoder": encoder,
                                         "decoder": scale_widths(config.decoder, factor)})

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        ego = self.ego_encoder(observation[..., 0, :])
        others = self.others_encoder(observation[..., 1:, :])
        rows = torch.cat([ego.unsqueeze(-2), others], dim=-2)
        absent = observation[..., self.presence_index] < 0.5
        # the ego row is always attended, even if its presence flag is off
        absent = torch.cat([torch.zeros_like(absent[..., :1]), absent[..., 1:]], dim=-1)
        attended = self.attention(ego, rows, absent)
        # rl-agents' halved residual: the combined heads are averaged with the ego embedding
        return self.decoder((attended + ego) / 2)

    @property
    def attention_weights(self) -> torch.Tensor | None:
        """[B, heads, N] weights of the last forward pass (ego over every row)."""
        return self.attention.last_weights


class TokenAttentionConfig(ComponentConfig):
    """Token width, heads, and the decoder after the pooled token."""

    token_dim: Annotated[int, Field(gt=0, le=1024)] = 32
    heads: Annotated[int, Field(gt=0, le=64)] = 2
    decoder: Widths = [64, 64]

    @model_validator(mode="after")
    def _heads_divide(self) -> TokenAttentionConfig:
        if self.token_dim % self.heads:
            raise ValueError(f"heads ({self.heads}) dividing token_dim ({self.token_dim})")
        return self


@CRITICS.register("token_attention", config=TokenAttentionConfig)
class TokenAttentionCritic(nn.Module):
    """Flat [B, D] → D feature tokens; a learned query attends over them → decoder features."""

    observation_kinds: ClassVar[frozenset[str]] = frozenset({"flat"})

    def __init__(self, config: TokenAttentionConfig, observation_shape: tuple[int, ...]) -> None:
        super().__init__()
        features = math.prod(observation_shape)
        self.value_embedding = nn.Parameter(torch.randn(features, config.token_dim) * 0.1)
        self.feature_embedding = nn.Parameter(torch.randn(features, config.token_dim) * 0.1)
        self.query = nn.Parameter(torch.randn(config.token_dim) * 0.1)
        self.attention = EgoQueryAttention(config.token_dim, config.heads)
        self.decoder = _mlp(config.token_dim, config.decoder)
        self.feature_dim = config.decoder[-1]

    @classmethod
    def scaled_config(cls, config: TokenAttentionConfig, factor: float) -> TokenAttentionConfig:
        """Token width (a multiple of the head count) and decoder widths × ``factor``."""
        token_dim = scale_widths([config.token_dim], factor, multiple=config.heads)[0]
        return config.model_copy(update={"token_dim": token_dim,
                                         "decoder": scale_widths(config.decoder, factor)})

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        tokens = torch.relu(observation.unsqueeze(-1) * self.value_embedding
                            + self.feature_embedding)                          # [B, D, T]
        query = self.query.expand(*tokens.shape[:-2], -1)
        return self.decoder(self.attention(query, tokens) + query)

    @property
    def attention_weights(self) -> torch.Tensor | None:
        """[B, heads, D] weights of the last forward pass over the feature tokens."""
        return self.attention.last_weights


def _mlp(in_features: int, widths: list[int]) -> MLP:
    return MLP(in_features=in_features, out_features=widths[-1], num_cells=list(widths[:-1]),
               activation_class=nn.ReLU, activate_last_layer=True)
