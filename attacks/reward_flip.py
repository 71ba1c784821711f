"""``reward_flip``: the selected rewards change sign and scale (RIQL/TRACER adversarial
reward): r′ = −ε·r."""

from __future__ import annotations

from typing import Annotated, ClassVar

import torch
from pydantic import Field
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from attacks import ATTACKS
from attacks.base import AttackConfig, PoisonAttack, where_rows
from attacks.reward_noise import REWARD


class RewardFlipConfig(AttackConfig):
    """``epsilon`` ε of r′ = −ε·r."""

    epsilon: Annotated[float, Field(gt=0.0, le=10.0)] = 1.0


@ATTACKS.register("reward_flip", config=RewardFlipConfig)
class RewardFlipAttack(PoisonAttack):
    """Flip (and scale) the reward: r′ = −ε·r."""

    family: ClassVar[str] = "reward_flip"
    fields: ClassVar[tuple[NestedKey, ...]] = (REWARD,)
    config: RewardFlipConfig

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        reward = tensordict.get(REWARD)
        tensordict.set(REWARD, where_rows(mask, -self.config.epsilon * reward, reward))
