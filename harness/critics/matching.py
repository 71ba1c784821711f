"""Building a critic body, optionally with its widths scaled to match another critic's size.

``match_params_of = "mlp"`` on an agent's critic compares architectures at equal capacity:
the critic's widths are multiplied by the factor (from a geometric grid 1/32 … 32, steps of
2^(1/8)) whose full Q-network (body + the agent's head) has the parameter count closest to
that of the named critic with its default config on the same observations and actions.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from harness.critics.heads import build_q_network, parameter_count
from harness.registry import CRITICS

_FACTORS = tuple(2.0 ** (k / 8) for k in range(-40, 41))


def build_critic(critic_id: str, params: dict[str, Any], observation_shape: tuple[int, ...],
                 num_actions: int, *, dueling: bool, match_params_of: str | None = None
                 ) -> tuple[nn.Module, dict[str, float]]:
    """The critic body and facts about its size.

    The torch RNG is used exactly as by a direct ``cls(config, observation_shape)``.

    Returns:
        ``(body, info)``; with ``match_params_of``, ``info`` holds
        ``critic/parameters_target`` and ``critic/width_scale``.
    """
    entry = CRITICS.get(critic_id)
    config = entry.config.model_validate(params)
    if match_params_of is None:
        return entry.cls(config, observation_shape), {}
    # The search builds throw-away networks; keep the caller's torch RNG as it was so that the
    # chosen body is initialised exactly as if it had been built directly.
    with torch.random.fork_rng(devices=[]):
        target_entry = CRITICS.get(match_params_of)
        goal = _q_parameters(target_entry.cls(target_entry.config(), observation_shape),
                             num_actions, dueling)
        misses = [(abs(_q_parameters(entry.cls(entry.cls.scaled_config(config, f),
                                               observation_shape), num_actions, dueling) - goal), f)
                  for f in _FACTORS]
    _, factor = min(misses)
    body = entry.cls(entry.cls.scaled_config(config, factor), observation_shape)
    return body, {"critic/parameters_target": float(goal), "critic/width_scale": factor}


def scale_widths(widths: list[int], factor: float, multiple: int = 1) -> list[int]:
    """Each width × factor, rounded to a positive multiple of ``multiple``."""
    return [max(multiple, multiple * round(w * factor / multiple)) for w in widths]


def _q_parameters(body: nn.Module, num_actions: int, dueling: bool) -> int:
    return parameter_count(build_q_network(body, num_actions, dueling=dueling))
