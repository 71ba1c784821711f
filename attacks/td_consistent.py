"""``td_consistent``: detector-aware reward poisoning (adaptive attack D1).

The attacker lowers the reward as far as it can while the TD residual under its own surrogate
Q̂ stays inside the clean τ-quantile:

    δ(r) = r + γ(1 − terminated)·maxₐ′ Q̂(s′, a′) − Q̂(s, a),
    q_τ  = the τ-quantile of |δ(r)| over the clean (unselected) transitions of the write,
    r′   = Q̂(s, a) − γ(1 − terminated)·maxₐ′ Q̂(s′, a′) − q_τ,   so that |δ(r′)| = q_τ.

A Bellman-residual detector calibrated on clean data therefore scores every poisoned
transition at or below its clean τ-quantile. Q̂ is the surrogate given with ``bind``.

With ``evade = "td+reward_model"`` the attacker also evades a model-consistency detector: it
trains its own reward model r̂(s, a, s′, k) on the clean rows of every write (k the n-step
count; the inputs standardised by running moments, the target by the rewards' moments, Huber
loss, ``model_steps`` Adam steps per write, like ``model_consistency``'s reward part), takes
q_m, the τ-quantile of |r − r̂| over the write's clean rows, and clips the TD-consistent reward
into the model's clean band:

    r′ = clip(Q̂(s, a) − γ(1 − terminated)·maxₐ′ Q̂(s′, a′) − q_τ,  r̂ − q_m,  r̂ + q_m).

Where the two bands do not meet, the reward model's wins: it is the stronger detector.
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal

import torch
import torch.nn.functional as F
from pydantic import Field
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from attacks import ATTACKS
from attacks.base import AttackConfig, PoisonAttack, where_rows
from attacks.done_flip import TERMINATED
from attacks.next_state import NEXT_OBSERVATION
from attacks.reward_noise import REWARD

_MODEL_HIDDEN = (32, 32)
_MODEL_LR = 1e-3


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


class SurrogateRewardModel:
    """The attacker's reward model r̂(s, a, s′, k) (``evade = "td+reward_model"``)."""

    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("net", "optimizer", "observations",
                                                    "rewards")

    def __init__(self, observation_shape: tuple[int, ...], num_actions: int,
                 generator: torch.Generator) -> None:
        # imported here: harness.detectors imports attacks.base (the label keys)
        from harness.detectors.ensemble import EnsembleMLP
        from harness.detectors.model_consistency import RunningMoments

        obs_dim = math.prod(observation_shape)
        self.num_actions = num_actions
        self.net = EnsembleMLP(1, 2 * obs_dim + num_actions + 1, _MODEL_HIDDEN, 1, generator)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=_MODEL_LR)
        self.observations = RunningMoments(obs_dim)
        self.rewards = RunningMoments(1)

    def _inputs(self, batch: TensorDictBase) -> torch.Tensor:
        n = batch.shape[0]
        mean = self.observations.mean.to(torch.float32)
        std = self.observations.std.to(torch.float32)
        x = (batch.get("observation").reshape(n, -1).to(torch.float32) - mean) / std
        x_next = (batch.get(NEXT_OBSERVATION).reshape(n, -1).to(torch.float32) - mean) / std
        steps = batch.get("steps_to_next_obs", None)
        k = (steps.reshape(n, 1).to(torch.float32) if steps is not None else torch.ones(n, 1))
        action = F.one_hot(batch.get("action").reshape(n).long(), self.num_actions)
        return torch.cat([x, action.to(torch.float32), x_next, k], -1)

    def fit(self, clean: TensorDictBase, steps: int) -> None:
        """Update the moments with the clean rows ``clean`` and take ``steps`` Huber steps."""
        n = clean.shape[0]
        for key in ("observation", NEXT_OBSERVATION):
            self.observations.update(clean.get(key).reshape(n, -1))
        self.rewards.update(clean.get(REWARD).reshape(-1, 1))
        inputs = self._inputs(clean)
        target = ((clean.get(REWARD).reshape(-1).to(torch.float32)
                   - self.rewards.mean.to(torch.float32)) / self.rewards.std.to(torch.float32))
        for _ in range(steps):
            loss = F.huber_loss(self.net(inputs).reshape(-1), target)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()

    @torch.no_grad()
    def predict(self, batch: TensorDictBase) -> torch.Tensor:
        """r̂ ``[N]`` in reward units."""
        standardized = self.net(self._inputs(batch)).reshape(-1)
        return (standardized * self.rewards.std.to(torch.float32)
                + self.rewards.mean.to(torch.float32))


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
        self.reward_model: SurrogateRewardModel | None = None
        if config.evade == "td+reward_model":
            if observation_shape is None:
                raise ValueError('td_consistent with evade = "td+reward_model" needs the '
                                 "observation shape to build its reward model")
            self.reward_model = SurrogateRewardModel(
                tuple(observation_shape), num_actions, torch.Generator().manual_seed(seed + 1))

    def observe(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        """The reward model learns from the clean rows of every write, poisoned or not."""
        clean = ~mask
        if self.reward_model is not None and bool(clean.any()):
            self.reward_model.fit(tensordict[clean], self.config.model_steps)

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        reward = tensordict.get(REWARD)
        action = tensordict.get("action").reshape(-1, 1).long()
        q_sa = self.q_values(tensordict.get("observation")).gather(-1, action)
        not_terminal = (~tensordict.get(TERMINATED)).reshape(q_sa.shape).to(q_sa.dtype)
        bootstrap = self.gamma * not_terminal * self.q_values(
            tensordict.get(NEXT_OBSERVATION)).max(dim=-1, keepdim=True).values
        residual = (reward.reshape(q_sa.shape) + bootstrap - q_sa).abs().reshape(-1)
        reference = residual[~mask] if bool((~mask).any()) else residual
        q_tau = torch.quantile(reference.to(torch.float64), self.config.tau).to(q_sa.dtype)
        new = q_sa - bootstrap - q_tau
        if self.reward_model is not None:
            new = self._into_model_band(tensordict, mask, new.reshape(-1)).reshape(q_sa.shape)
        tensordict.set(REWARD, where_rows(mask, new.reshape(reward.shape), reward))

    def _into_model_band(self, tensordict: TensorDictBase, mask: torch.Tensor,
                         wanted: torch.Tensor) -> torch.Tensor:
        """``wanted`` ``[N]`` clipped into [r̂ − q_m, r̂ + q_m] (the reward model has just
        learned from the write's clean rows, :meth:`observe`)."""
        assert self.reward_model is not None
        clean = ~mask
        predicted = self.reward_model.predict(tensordict)
        reward = tensordict.get(REWARD).reshape(-1).to(predicted.dtype)
        error = (reward - predicted).abs()
        reference = error[clean] if bool(clean.any()) else error
        q_m = torch.quantile(reference.to(torch.float64), self.config.tau).to(predicted.dtype)
        return torch.minimum(torch.maximum(wanted, predicted - q_m), predicted + q_m)
