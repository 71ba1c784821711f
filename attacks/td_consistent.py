"""``td_consistent``: detector-aware reward poisoning (adaptive attack D1).

The attacker lowers the reward as far as it can while the TD residual under its own surrogate
Q̂ stays inside the clean τ-quantile:

    δ(r) = r + γᵏ(1 − terminated)·maxₐ′ Q̂(s′, a′) − Q̂(s, a),
    q_τ  = the τ-quantile of |δ(r)| over the clean (unselected) transitions of the write,
    r′   = Q̂(s, a) − γᵏ(1 − terminated)·maxₐ′ Q̂(s′, a′) − q_τ,   so that |δ(r′)| = q_τ,

with k the transition's ``steps_to_next_obs`` (an n-step transition's own discount γᵏ, as the
agent's TD target has it; k = 1 without that entry). A Bellman-residual detector calibrated on
clean data therefore scores every poisoned transition at or below its clean τ-quantile. Q̂ is
the surrogate given with ``bind``.

With ``evade = "td+reward_model"`` the attacker also evades a model-consistency detector: it
trains its own reward model r̂(s, a, s′, k) on the clean rows of every write: the reward part
of a one-member ``model_consistency`` (k the n-step count; the inputs standardised by running
moments, the target by the rewards' moments, Huber loss, ``model_steps`` Adam steps per write),
the defender's model family trained on what the attacker sees. It takes
q_m, the τ-quantile of |r − r̂| over the write's clean rows, and clips the TD-consistent reward
into the model's clean band:

    r′ = clip(Q̂(s, a) − γᵏ(1 − terminated)·maxₐ′ Q̂(s′, a′) − q_τ,  r̂ − q_m,  r̂ + q_m).

Where the two bands do not meet, the reward model's wins: it is the stronger detector.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Annotated, Any, ClassVar, Literal

import torch
from pydantic import Field
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from attacks import ATTACKS
from attacks.base import AttackConfig, PoisonAttack, where_rows
from attacks.done_flip import TERMINATED
from attacks.next_state import NEXT_OBSERVATION
from attacks.reward_noise import REWARD

STEPS = "steps_to_next_obs"
"""The n-step count k of a stored transition (TorchRL's ``MultiStepTransform`` writes it)."""


class TDConsistentConfig(AttackConfig):
    """``td_consistent`` parameters.

    Attributes:
        tau: the clean quantile the poisoned transition's residuals must stay within.
        evade: ``td`` keeps the surrogate TD residual inside; ``td+reward_model`` also the
            residual of the attacker's own reward model.
        model_steps: Adam steps of that reward model on the clean rows of each write.
    """

    tau: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.9
    evade: Literal["td", "td+reward_model"] = "td"
    model_steps: Annotated[int, Field(ge=1, le=64)] = 4


def surrogate_reward_model(observation_shape: tuple[int, ...], num_actions: int,
                           seed: int) -> Any:
    """The attacker's own reward model (``evade = "td+reward_model"``): a ``model_consistency``
    detector with its reward part only and one member, the defender's model family trained on
    what the attacker sees."""
    # imported here: harness.detectors imports attacks.base (the label keys)
    from harness.detectors.model_consistency import (
        ModelConsistencyConfig,
        ModelConsistencyDetector,
    )

    # what the detector reads of an agent; k = steps_to_next_obs unscaled (n = 1)
    agent = SimpleNamespace(num_actions=num_actions, observation_shape=observation_shape,
                            config=SimpleNamespace())
    return ModelConsistencyDetector(
        ModelConsistencyConfig(parts=["reward"], members=1, seed=seed), agent)


@ATTACKS.register("td_consistent", config=TDConsistentConfig)
class TDConsistentAttack(PoisonAttack):
    """Lowest reward whose surrogate TD residual stays inside the clean τ-quantile."""

    family: ClassVar[str] = "td_consistent"
    fields: ClassVar[tuple[NestedKey, ...]] = (REWARD,)
    needs_surrogate: ClassVar[bool] = True
    # Q̂(s, a) of the logged action needs a Q-value per discrete action
    action_kinds: ClassVar[frozenset[str]] = frozenset({"discrete"})
    config: TDConsistentConfig
    checkpoint_attrs: ClassVar[tuple[str, ...]] = (*PoisonAttack.checkpoint_attrs,
                                                    "reward_model")

    def __init__(self, config: TDConsistentConfig, *, num_actions: int, seed: int,
                 observation_shape: tuple[int, ...] | None = None) -> None:
        super().__init__(config, num_actions=num_actions, seed=seed,
                         observation_shape=observation_shape)
        self.reward_model: Any = None  # a reward-only ModelConsistencyDetector
        if config.evade == "td+reward_model":
            if observation_shape is None:
                raise ValueError('td_consistent with evade = "td+reward_model" needs the '
                                 "observation shape to build its reward model")
            self.reward_model = surrogate_reward_model(tuple(observation_shape), num_actions,
                                                       seed + 1)

    def observe(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        """The reward model learns from the clean rows of every write, poisoned or not."""
        clean = ~mask
        if self.reward_model is not None and bool(clean.any()):
            rows = tensordict[clean]
            self.reward_model.observe_write(rows, torch.arange(rows.shape[0]))
            for _ in range(self.config.model_steps):
                self.reward_model.train_step(rows)

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        reward = tensordict.get(REWARD)
        action = tensordict.get("action").reshape(-1, 1).long()
        q_sa = self.q_values(tensordict.get("observation")).gather(-1, action)
        not_terminal = (~tensordict.get(TERMINATED)).reshape(q_sa.shape).to(q_sa.dtype)
        bootstrap = self._discount(tensordict, q_sa) * not_terminal * self.q_values(
            tensordict.get(NEXT_OBSERVATION)).max(dim=-1, keepdim=True).values
        residual = (reward.reshape(q_sa.shape) + bootstrap - q_sa).abs().reshape(-1)
        reference = residual[~mask] if bool((~mask).any()) else residual
        q_tau = torch.quantile(reference.to(torch.float64), self.config.tau).to(q_sa.dtype)
        new = q_sa - bootstrap - q_tau
        if self.reward_model is not None:
            new = self._into_model_band(tensordict, mask, new.reshape(-1)).reshape(q_sa.shape)
        tensordict.set(REWARD, where_rows(mask, new.reshape(reward.shape), reward))

    def _discount(self, tensordict: TensorDictBase, like: torch.Tensor) -> torch.Tensor | float:
        """γᵏ ``[N, 1]`` of each transition, k its ``steps_to_next_obs`` (n-step transitions);
        γ itself where the transitions have no such entry."""
        steps = tensordict.get(STEPS, None)
        if steps is None:
            return self.gamma
        return self.gamma ** steps.reshape(like.shape).to(like.dtype)

    def _into_model_band(self, tensordict: TensorDictBase, mask: torch.Tensor,
                         wanted: torch.Tensor) -> torch.Tensor:
        """``wanted`` ``[N]`` clipped into [r̂ − q_m, r̂ + q_m] (the reward model has just
        learned from the write's clean rows, :meth:`observe`)."""
        assert self.reward_model is not None
        clean = ~mask
        predicted = self.reward_model.predicted_reward(tensordict)
        reward = tensordict.get(REWARD).reshape(-1).to(predicted.dtype)
        error = (reward - predicted).abs()
        reference = error[clean] if bool(clean.any()) else error
        q_m = torch.quantile(reference.to(torch.float64), self.config.tau).to(predicted.dtype)
        return torch.minimum(torch.maximum(wanted, predicted - q_m), predicted + q_m)
