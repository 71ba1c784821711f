"""SAC from TorchRL parts: ``SACLoss`` (v2, twin Q-critics, learned entropy coefficient α), a
``ProbabilisticActor`` with a ``TanhNormal`` policy, a TorchRL replay buffer and ``SoftUpdate``.

Shared machinery (critics over (observation, action), the training loop, evaluation,
residuals) is in ``harness.agents.actor_critic``. The greedy (evaluation) policy is the
TanhNormal's deterministic action tanh(loc) (TorchRL's ``ExplorationType.DETERMINISTIC``).
"""

from __future__ import annotations

from typing import Annotated, ClassVar

import torch
from pydantic import Field
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import LossModule, SACLoss

from harness.agents.actor_critic import (
    ActorCriticAgent,
    ActorCriticConfig,
    build_actor_mlp,
)
from harness.registry import AGENTS


class SACConfig(ActorCriticConfig):
    """SAC hyperparameters (CleanRL's ``sac_continuous_action`` defaults where they apply).

    Attributes:
        alpha_init: the initial entropy coefficient α.
        fixed_alpha: keep α at ``alpha_init`` instead of tuning it to ``target_entropy``.
        lr_alpha: learning rate of log α.
        target_entropy: the entropy α is tuned towards; None means −(action dims), the usual
            heuristic (TorchRL's ``"auto"``).
    """

    alpha_init: Annotated[float, Field(gt=0.0, le=100.0)] = 1.0
    fixed_alpha: bool = False
    lr_alpha: Annotated[float, Field(gt=0.0, le=1.0)] = 1e-3
    target_entropy: Annotated[float, Field(ge=-1000.0, le=1000.0)] | None = None


@AGENTS.register("sac", config=SACConfig)
class SACAgent(ActorCriticAgent):
    """Soft actor-critic with twin Q-critics and a tuned entropy coefficient (TorchRL SACLoss)."""

    config: SACConfig
    loss: SACLoss
    checkpoint_attrs: ClassVar[tuple[str, ...]] = (*ActorCriticAgent.checkpoint_attrs,
                                                   "optimizer")

    def _build_actor(self) -> ProbabilisticActor:
        net = nn.Sequential(build_actor_mlp(self.observation_shape, self.config.actor_hidden,
                                            2 * self.num_actions),
                            NormalParamExtractor())
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        return ProbabilisticActor(module, in_keys=["loc", "scale"], spec=self.spec,
                                  distribution_class=TanhNormal)

    def _build_loss(self) -> LossModule:
        c = self.config
        return SACLoss(self.actor, self.critic, num_qvalue_nets=c.num_critics,
                       loss_function=c.loss, alpha_init=c.alpha_init, fixed_alpha=c.fixed_alpha,
                       action_spec=self.spec,
                       target_entropy="auto" if c.target_entropy is None else c.target_entropy,
                       deactivate_vmap=True)

    def _build_optimizers(self) -> None:
        """One fused Adam with a parameter group per part: SACLoss detaches each loss's inputs
        from the other parts, so the summed loss gives every part exactly its own gradient."""
        c = self.config
        groups = [{"params": list(self.loss.actor_network_params.values(True, True)),
                   "lr": c.lr_actor},
                  {"params": list(self.loss.qvalue_network_params.values(True, True)),
                   "lr": c.lr_critic}]
        if not c.fixed_alpha:
            groups.append({"params": [self.loss.log_alpha], "lr": c.lr_alpha})
        self.optimizer = torch.optim.Adam(groups, fused=True)

    def _actor_on(self, observation: torch.Tensor, mode: ExplorationType) -> torch.Tensor:
        with set_exploration_type(mode):
            td = self.actor(TensorDict({"observation": observation}, observation.shape[:-1]))
        return td.get("action")

    def _explore_actions(self, observation: torch.Tensor) -> torch.Tensor:
        return self._actor_on(observation, ExplorationType.RANDOM)

    def _greedy_action(self, observation: torch.Tensor) -> torch.Tensor:
        return self._actor_on(observation, ExplorationType.DETERMINISTIC)

    def _bootstrap_action(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The policy's deterministic action; SACLoss's target samples a′ ~ π(·|s′) and
        subtracts α·log π(a′|s′), the residual uses the mode and no entropy term."""
        return self._greedy_action(next_observation)

    def update(self) -> float:
        """One step on the actor, critic and α losses of a sampled batch, then the soft target
        update; returns the critic loss."""
        out = self.loss(self._sample())
        critic_loss = out["loss_qvalue"]
        total = critic_loss + out["loss_actor"] + out["loss_alpha"]
        self._step(total, [self.optimizer],
                   [p for g in self.optimizer.param_groups for p in g["params"]])
        self.target_updater.step()
        self.updates_done += 1
        return float(critic_loss.detach())

    def extra_curves(self, curves: list[tuple[int, str, float]], frame: int) -> None:
        curves.append((frame, "train/alpha", float(self.loss.log_alpha.detach().exp())))
