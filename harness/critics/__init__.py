"""Q-network bodies (registry ``CRITICS``) and the Q heads agents put on top of them.

A critic body is built as ``cls(config, observation_shape)``, maps observations to features
``[B, feature_dim]`` and declares the ``observation_kinds`` it reads (``flat`` vectors or
``entities`` rows); ``q_head`` says which head the agent puts on it.
"""

from harness.critics.attention import (
    EgoAttentionConfig,
    EgoAttentionCritic,
    TokenAttentionConfig,
    TokenAttentionCritic,
)
from harness.critics.heads import (
    DuelingHead,
    LinearQHead,
    QNetwork,
    build_q_network,
    parameter_count,
)
from harness.critics.mlp import DuelingCritic, MLPCritic, MLPCriticConfig

__all__ = ["DuelingCritic", "DuelingHead", "EgoAttentionConfig", "EgoAttentionCritic",
           "LinearQHead", "MLPCritic", "MLPCriticConfig", "QNetwork", "TokenAttentionConfig",
           "TokenAttentionCritic", "build_q_network", "parameter_count"]
