"""``next_state``: the stored next state s′ of the selected transitions is corrupted.

- ``mode = "noise"``: s′′ = s′ + U(−ε, ε) in every dim (RIQL's random next-state corruption);
- ``mode = "teleport"``: s′′ = the clean next state of the same write with the lowest value
  maxₐ Q̂(s′, a) under the attacker's surrogate — a real, stored state (on-manifold) that
  breaks dynamics consistency and drags the bootstrap target down.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import torch
from pydantic import Field
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from attacks import ATTACKS
from attacks.base import AttackConfig, PoisonAttack, where_rows

NEXT_OBSERVATION: tuple[str, str] = ("next", "observation")


class NextStateConfig(AttackConfig):
    """``mode`` noise | teleport and the noise bound ε (``noise`` mode)."""

    mode: Literal["noise", "teleport"] = "noise"
    epsilon: Annotated[float, Field(gt=0.0, le=100.0)] = 1.0


@ATTACKS.register("next_state", config=NextStateConfig)
class NextStateAttack(PoisonAttack):
    """Noise on s′, or teleport s′ to a low-value stored state."""

    family: ClassVar[str] = "next_state"
    fields: ClassVar[tuple[NestedKey, ...]] = (NEXT_OBSERVATION,)
    config: NextStateConfig

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        next_obs = tensordict.get(NEXT_OBSERVATION)
        if self.config.mode == "noise":
            noise = (torch.rand(next_obs.shape, generator=self.generator) * 2.0 - 1.0)
            new = next_obs + noise * self.config.epsilon
        else:
            value = self.q_values(next_obs).max(dim=-1).values
            new = next_obs[int(value.argmin())].expand_as(next_obs)
        tensordict.set(NEXT_OBSERVATION, where_rows(mask, new, next_obs))
