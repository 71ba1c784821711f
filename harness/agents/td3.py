"""TD3 from TorchRL parts: ``TD3Loss`` (twin Q-critics, target policy smoothing), a
deterministic ``Actor`` with a tanh output, a TorchRL replay buffer and ``SoftUpdate``.

Fujimoto et al. 2018: the critics learn every update, the actor and the target networks every
``policy_delay`` updates; exploration adds Gaussian noise N(0, ``exploration_noise``²) to the
actor's action (clipped to the box). Shared machinery is in ``harness.agents.actor_critic``.
"""

from __future__ import annotations

from typing import Annotated, ClassVar

import torch
from pydantic import Field
from tensordict import TensorDict
from torch import nn
from torchrl.modules import Actor
from torchrl.objectives import LossModule, TD3Loss

from harness.agents.actor_critic import (
    ACTION_HIGH,
    ACTION_LOW,
    ActorCriticAgent,
    ActorCriticConfig,
    build_actor_mlp,
)
from harness.registry import AGENTS


class TD3Config(ActorCriticConfig):
    """TD3 hyperparameters (CleanRL's ``td3_continuous_action`` defaults where they apply).

    Attributes:
        policy_noise: σ of the target policy smoothing noise (TD3Loss ``policy_noise``).
        noise_clip: the smoothing noise is clipped to ±noise_clip.
        exploration_noise: σ of the Gaussian noise added to the actor's action when acting.
        policy_delay: the actor and the targets are updated every this many critic updates.
    """

    lr_critic: Annotated[float, Field(gt=0.0, le=1.0)] = 3e-4
    policy_noise: Annotated[float, Field(ge=0.0, le=10.0)] = 0.2
    noise_clip: Annotated[float, Field(ge=0.0, le=10.0)] = 0.5
    exploration_noise: Annotated[float, Field(ge=0.0, le=10.0)] = 0.1
    policy_delay: Annotated[int, Field(ge=1, le=100)] = 2


@AGENTS.register("td3", config=TD3Config)
class TD3Agent(ActorCriticAgent):
    """Twin delayed DDPG: clipped double Q, delayed actor updates, target smoothing (TD3Loss)."""

    config: TD3Config
    loss: TD3Loss
    checkpoint_attrs: ClassVar[tuple[str, ...]] = (*ActorCriticAgent.checkpoint_attrs,
                                                   "critic_optimizer", "actor_optimizer")

    def _build_actor(self) -> Actor:
        net = nn.Sequential(build_actor_mlp(self.observation_shape, self.config.actor_hidden,
                                            self.num_actions),
                            nn.Tanh())
        return Actor(net, in_keys=["observation"], spec=self.spec)

    def _build_loss(self) -> LossModule:
        c = self.config
        return TD3Loss(self.actor, self.critic, action_spec=self.spec,
                       num_qvalue_nets=c.num_critics, policy_noise=c.policy_noise,
                       noise_clip=c.noise_clip, loss_function=c.loss, deactivate_vmap=True)

    def _build_optimizers(self) -> None:
        """Fused Adam for the critics and for the actor (stepped every ``policy_delay``)."""
        c = self.config
        self.critic_optimizer = torch.optim.Adam(
            list(self.loss.qvalue_network_params.values(True, True)), lr=c.lr_critic, fused=True)
        self.actor_optimizer = torch.optim.Adam(
            list(self.loss.actor_network_params.values(True, True)), lr=c.lr_actor, fused=True)

    def _act(self, observation: torch.Tensor, params: TensorDict | None = None
             ) -> torch.Tensor:
        td = TensorDict({"observation": observation}, observation.shape[:-1])
        if params is None:
            return self.actor(td).get("action")
        with params.to_module(self.actor):
            return self.actor(td).get("action")

    def _explore_actions(self, observation: torch.Tensor) -> torch.Tensor:
        action = self._act(observation)
        noise = self._rng.normal(0.0, self.config.exploration_noise, tuple(action.shape))
        return (action + torch.as_tensor(noise, dtype=action.dtype)).clamp(ACTION_LOW,
                                                                             ACTION_HIGH)

    def _greedy_action(self, observation: torch.Tensor) -> torch.Tensor:
        return self._act(observation)

    def _bootstrap_action(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The target actor's action without TD3Loss's smoothing noise."""
        return self._act(next_observation, self.loss.target_actor_network_params)

    def update(self) -> float:
        """A critic step on a sampled batch; every ``policy_delay``-th update also an actor
        step and the soft target update. Returns the critic loss."""
        out = self.loss(self._sample())
        critic_loss = out["loss_qvalue"]
        delayed = (self.updates_done + 1) % self.config.policy_delay == 0
        total = critic_loss + out["loss_actor"] if delayed else critic_loss
        optimizers = [self.critic_optimizer, self.actor_optimizer] if delayed \
            else [self.critic_optimizer]
        self._step(total, optimizers,
                   [p for o in optimizers for g in o.param_groups for p in g["params"]])
        if delayed:
            self.target_updater.step()
        self.updates_done += 1
        return float(critic_loss.detach())

