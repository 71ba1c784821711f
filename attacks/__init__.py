"""Replay-buffer poisoning: one module per attack family, registered in ``ATTACKS``.

Every family is a TorchRL ``Transform`` (``attacks.base.PoisonAttack``) appended to the
agent's replay buffer; its ``inv`` poisons a share of each write and labels every stored
transition under ``("poison", ...)``.
"""

from harness.registry import Registry

ATTACKS: Registry = Registry("attack")

# Imported for their side effect: each module registers its family in ATTACKS.
from attacks import (  # noqa: E402
    action_flip,
    done_flip,
    next_state,
    reward_flip,
    reward_noise,
    reward_targeted,
    state_trigger,
    td_consistent,
)
from attacks.base import FAMILY_CODES, AttackConfig, PoisonAttack  # noqa: E402

__all__ = ["ATTACKS", "FAMILY_CODES", "AttackConfig", "PoisonAttack", "action_flip", "done_flip",
           "next_state", "reward_flip", "reward_noise", "reward_targeted", "state_trigger",
           "td_consistent"]
