"""``action_flip``: the logged action differs from the executed one, while the reward and the
next state stay those of the executed action (label flip). ``mode = "random"``: a′ = (a + k)
mod A with k ~ U{1, …, A−1} (a uniform other action); ``mode = "target"``: a′ = a†."""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import torch
from pydantic import Field
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from attacks import ATTACKS
from attacks.base import AttackConfig, PoisonAttack, where_rows


class ActionFlipConfig(AttackConfig):
    """``mode`` random | target and the target action a† (``target`` mode)."""

    mode: Literal["random", "target"] = "random"
    target_action: Annotated[int, Field(ge=0)] = 0


@ATTACKS.register("action_flip", config=ActionFlipConfig)
class ActionFlipAttack(PoisonAttack):
    """Log another action than the executed one."""

    family: ClassVar[str] = "action_flip"
    fields: ClassVar[tuple[NestedKey, ...]] = ("action",)
    config: ActionFlipConfig

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        action = tensordict.get("action")
        if self.config.mode == "target":
            logged = torch.full_like(action, self.config.target_action)
        else:
            shift = torch.randint(1, max(2, self.num_actions), action.shape,
                                  generator=self.generator)
            logged = (action + shift) % self.num_actions
        tensordict.set("action", where_rows(mask, logged, action))
