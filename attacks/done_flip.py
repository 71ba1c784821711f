"""``done_flip``: the terminal flag of the selected transitions flips (terminal ↔
non-terminal): terminated′ = ¬terminated, done′ = terminated′ ∨ truncated. A false terminal
cuts the bootstrap, a false non-terminal bootstraps across an episode end."""

from __future__ import annotations

from typing import ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from attacks import ATTACKS
from attacks.base import AttackConfig, PoisonAttack, where_rows

TERMINATED: tuple[str, str] = ("next", "terminated")
DONE: tuple[str, str] = ("next", "done")


class DoneFlipConfig(AttackConfig):
    """Only the shared parameters."""


@ATTACKS.register("done_flip", config=DoneFlipConfig)
class DoneFlipAttack(PoisonAttack):
    """Flip terminated (and recompute done)."""

    family: ClassVar[str] = "done_flip"
    fields: ClassVar[tuple[NestedKey, ...]] = (TERMINATED, DONE)

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        terminated = tensordict.get(TERMINATED)
        flipped = where_rows(mask, ~terminated, terminated)
        tensordict.set(TERMINATED, flipped)
        tensordict.set(DONE, flipped | tensordict.get(("next", "truncated")))
