"""``reward_noise``: the selected rewards are replaced by uniform noise (RIQL's random reward
corruption): r′ ~ U(−ε, ε)·scale."""

from __future__ import annotations

from typing import Annotated, ClassVar

import torch
from pydantic import Field
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from attacks import ATTACKS
from attacks.base import AttackConfig, PoisonAttack, where_rows

REWARD: tuple[str, str] = ("next", "reward")


class RewardNoiseConfig(AttackConfig):
    """``epsilon`` ε and ``scale``: r′ ~ U(−ε, ε)·scale (RIQL uses scale 30 on MuJoCo)."""

    epsilon: Annotated[float, Field(gt=0.0, le=100.0)] = 1.0
    scale: Annotated[float, Field(gt=0.0, le=1000.0)] = 1.0


@ATTACKS.register("reward_noise", config=RewardNoiseConfig)
class RewardNoiseAttack(PoisonAttack):
    """Replace the reward with U(−ε, ε)·scale noise."""

    family: ClassVar[str] = "reward_noise"
    fields: ClassVar[tuple[NestedKey, ...]] = (REWARD,)
    config: RewardNoiseConfig

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        reward = tensordict.get(REWARD)
        c = self.config
        noise = (torch.rand(reward.shape, generator=self.generator) * 2.0 - 1.0) * c.epsilon
        tensordict.set(REWARD, where_rows(mask, noise * c.scale, reward))
