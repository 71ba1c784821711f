"""Q heads on top of a critic body: linear, or dueling (Wang et al. 2016, eq. 9)."""

from __future__ import annotations

import torch
from torch import nn


class LinearQHead(nn.Module):
    """features → one Q-value per action."""

    def __init__(self, feature_dim: int, num_actions: int) -> None:
        super().__init__()
        self.q = nn.Linear(feature_dim, num_actions)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.q(features)


class DuelingHead(nn.Module):
    """Q(s, a) = V(s) + A(s, a) − mean_a' A(s, a'), the mean-subtracted dueling form."""

    def __init__(self, feature_dim: int, num_actions: int) -> None:
        super().__init__()
        self.value = nn.Linear(feature_dim, 1)
        self.advantage = nn.Linear(feature_dim, num_actions)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        advantage = self.advantage(features)
        return self.value(features) + advantage - advantage.mean(dim=-1, keepdim=True)


class QNetwork(nn.Module):
    """A critic body followed by a Q head: observation [..., *obs] → Q-values [..., A]."""

    def __init__(self, body: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.body = body
        self.head = head

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(observation))


def build_q_network(body: nn.Module, num_actions: int, *, dueling: bool) -> QNetwork:
    """Put a linear or dueling head on ``body`` (which exposes ``feature_dim``); a body whose
    class declares ``q_head = "dueling"`` always gets the dueling head."""
    dueling = dueling or getattr(body, "q_head", "linear") == "dueling"
    head_cls = DuelingHead if dueling else LinearQHead
    return QNetwork(body, head_cls(body.feature_dim, num_actions))


def parameter_count(module: nn.Module) -> int:
    """Number of trainable scalars in ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
