"""Q-network bodies (registry ``CRITICS``) and the Q heads agents put on top of them."""

from harness.critics.heads import DuelingHead, LinearQHead, QNetwork, build_q_network
from harness.critics.mlp import MLPCritic, MLPCriticConfig

__all__ = ["DuelingHead", "LinearQHead", "MLPCritic", "MLPCriticConfig", "QNetwork",
           "build_q_network"]
