"""What the actor-critic agents for continuous actions share (``sac``, ``td3``).

Both agents act in a Box action space [-1, 1]^d (``num_actions`` = d), learn twin Q-critics
Q(s, a) built from the suite's ``critic`` choice, and train with the same lean chunked loop as
DQN (``harness.agents.dqn.train_in_chunks``): a gymnasium vector
env is stepped with the raw policy and one TensorDict per chunk is written into a TorchRL
replay buffer. Everything that learns — the loss (TorchRL's ``SACLoss`` / ``TD3Loss``), the
buffer, the soft target updates (``SoftUpdate``) — is TorchRL's.

**Critics read (observation, action).** :class:`StateActionCritic` appends the action to the
last axis of the observation and feeds that to the critic body, then a linear head gives
Q(s, a). For ``mlp`` (and ``dueling``, whose body is the same MLP) the body sees the flat
vector ``[observation, action]``; ``token_attention`` makes every action dimension one more
token (value × learned vector + learned feature embedding) that its query attends over along
with the observation's; ``ego_attention`` gets the action appended to every entity row's
features, so the ego query and every key and value see it (its presence flag keeps its index).
The body is built for the joined shape (:func:`critic_input_shape`), so ``match_params_of``
compares critics on the same inputs.

**TorchRL's twin critics.** The losses hold ``num_critics`` copies of the critic as stacked
parameters (``loss.qvalue_network_params``, resampled per copy as TorchRL does); ``qnet`` is the
critic module with the first copy's current weights, the one the evaluation and the saved model
use.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Annotated, Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
import torch
from pydantic import Field
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage
from torchrl.envs.transforms import Transform
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import LossModule, SoftUpdate

from harness.agents.dqn import (
    DivergedError,
    DQNAgent,
    Evaluator,
    TrainStats,
    train_in_chunks,
)
from harness.agents.replay import UniformReplayBuffer, stored_rows
from harness.checkpoint import Checkpointer
from harness.errors import ConfigError
from harness.registry import ComponentConfig
from harness.regularizers import Regularizer

Widths = Annotated[list[Annotated[int, Field(gt=0, le=4096)]], Field(min_length=1)]
ProgressFn = Callable[[int], None]
ACTION_LOW, ACTION_HIGH = -1.0, 1.0
"""The action box every continuous agent acts in (Meta-World's and fake/point-reach's)."""


class ActorCriticConfig(ComponentConfig):
    """Hyperparameters the continuous actor-critic agents share.

    Defaults follow CleanRL's continuous-action SAC/TD3 (γ = 0.99, τ = 0.005, batch 256, one
    update per frame), with a shorter warm-up for budgets of about 50k frames.

    Attributes:
        learning_starts: frames of uniform-random actions before the first update.
        train_every_frames: one update per this many collected frames after the warm-up.
        tau: Polyak factor of the soft target update (TorchRL ``SoftUpdate``).
        actor_hidden: hidden widths of the actor MLP (the critic is the suite's ``critic``).
        num_critics: number of Q-critics (2: clipped double Q).
    """

    lr_actor: Annotated[float, Field(gt=0.0, le=1.0)] = 3e-4
    lr_critic: Annotated[float, Field(gt=0.0, le=1.0)] = 1e-3
    gamma: Annotated[float, Field(gt=0.0, le=1.0)] = 0.99
    batch_size: Annotated[int, Field(gt=0, le=65_536)] = 256
    buffer_size: Annotated[int, Field(gt=0, le=10_000_000)] = 100_000
    learning_starts: Annotated[int, Field(ge=0)] = 1_000
    train_every_frames: Annotated[int, Field(gt=0)] = 1
    tau: Annotated[float, Field(gt=0.0, le=1.0)] = 0.005
    actor_hidden: Widths = [256, 256]
    num_critics: Annotated[int, Field(ge=1, le=10)] = 2
    num_envs: Annotated[int, Field(ge=1, le=256)] = 8
    collect_frames: Annotated[int, Field(ge=1)] = 80
    max_grad_norm: Annotated[float, Field(gt=0.0)] | None = None
    loss: Literal["l2", "smooth_l1"] = "l2"


def critic_input_shape(observation_shape: tuple[int, ...], action_dims: int) -> tuple[int, ...]:
    """The shape a state-action critic body reads: the action joins the last observation axis
    (``(D,)`` → ``(D + A,)``; entity rows ``(N, F)`` → ``(N, F + A)``)."""
    return (*observation_shape[:-1], observation_shape[-1] + action_dims)


def join_action(observation: torch.Tensor, action: torch.Tensor, observation_dims: int
                ) -> torch.Tensor:
    """``observation`` [..., *obs] with ``action`` [..., A] appended to its last axis, repeated
    over the entity rows of a 2-d observation (``observation_dims`` = len of the obs shape)."""
    if observation_dims > 1:
        rows = observation.shape[-2]
        action = action.unsqueeze(-2).expand(*action.shape[:-1], rows, action.shape[-1])
    return torch.cat([observation, action.to(observation.dtype)], dim=-1)


class StateActionCritic(nn.Module):
    """Q(s, a) ``[..., 1]``: a critic body over the observation joined with the action, then a
    linear head. ``body`` must be built for :func:`critic_input_shape`."""

    def __init__(self, body: nn.Module, observation_shape: tuple[int, ...]) -> None:
        super().__init__()
        self.body = body
        self.head = nn.Linear(body.feature_dim, 1)
        self.observation_dims = len(observation_shape)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(join_action(observation, action, self.observation_dims)))


def build_actor_mlp(observation_shape: tuple[int, ...], widths: list[int], outputs: int
                    ) -> nn.Module:
    """Observation → ``outputs`` features: a flatten (for entity rows) and a torchrl MLP."""
    return nn.Sequential(nn.Flatten(start_dim=-len(observation_shape)),
                         MLP(in_features=math.prod(observation_shape), out_features=outputs,
                             num_cells=list(widths), activation_class=nn.ReLU))


def reject_regularizers(spec: Any, path: str) -> None:
    """The suite validator's hook: the actor-critic agents take no regularizers yet."""
    if spec.regularizers:
        raise ConfigError(f"{path}.regularizers[0].id", spec.regularizers[0].id,
                          f"no regularizers for agent {spec.id!r} (they are wired into DQN's "
                          "critic only); use agent id 'dqn' or drop the list")


class ActorCriticAgent(ABC):
    """Base of ``sac`` and ``td3``: buffer, critics, the training loop, evaluation and residuals.

    Subclasses build the actor, the TorchRL loss and its optimizers and define how they act
    (:meth:`_explore_actions`, :meth:`_greedy_action`), which next action the deterministic
    Bellman residual uses (:meth:`_bootstrap_action`) and one update (:meth:`update`).
    """

    action_kinds: ClassVar[frozenset[str]] = frozenset({"continuous"})
    check_components = staticmethod(reject_regularizers)
    # what training changes, for exact resume (harness/checkpoint.py); subclasses add their
    # optimizers
    checkpoint_attrs: ClassVar[tuple[str, ...]] = (
        "loss", "target_updater", "_rng", "buffer", "attack", "monitor", "updates_done",
        "_frames_seen")

    config: ActorCriticConfig
    loss: LossModule
    actor: nn.Module

    def __init__(self, config: ActorCriticConfig, body: nn.Module,
                 observation_shape: tuple[int, ...], num_actions: int, *, total_frames: int,
                 seed: int, regularizers: Sequence[Regularizer] = ()) -> None:
        if regularizers:
            raise ValueError(f"{type(self).__name__} takes no regularizers")
        self.config = config
        self.num_actions = num_actions
        self.observation_shape = observation_shape
        self.total_frames = total_frames
        self._rng = np.random.default_rng(seed)
        self.spec = Bounded(torch.full((num_actions,), ACTION_LOW),
                            torch.full((num_actions,), ACTION_HIGH), (num_actions,))
        self._critic = StateActionCritic(body, observation_shape)
        self.critic = ValueOperator(self._critic, in_keys=["observation", "action"])
        self.actor = self._build_actor()
        self.loss = self._build_loss()
        self.loss.make_value_estimator(gamma=config.gamma)
        self._build_optimizers()
        self.target_updater = SoftUpdate(self.loss, tau=config.tau)
        self.buffer = UniformReplayBuffer(storage=LazyTensorStorage(config.buffer_size),
                                          batch_size=config.batch_size)
        self.updates_done = 0
        self.attack: Transform | None = None
        self.monitor: Any = None
        self._frames_seen = 0

    @classmethod
    def critic_layout(cls, config: ActorCriticConfig, observation_shape: tuple[int, ...],
                      num_actions: int) -> tuple[tuple[int, ...], int]:
        """(input shape of the critic body, outputs of its head): Q(s, a) is one number."""
        return critic_input_shape(observation_shape, num_actions), 1

    # -- subclass hooks ------------------------------------------------------------------------

    @abstractmethod
    def _build_actor(self) -> nn.Module:
        """The actor module (its parameters become the loss's ``actor_network_params``)."""

    @abstractmethod
    def _build_loss(self) -> LossModule:
        """The TorchRL loss over ``self.actor`` and ``self.critic``."""

    @abstractmethod
    def _build_optimizers(self) -> None:
        """Set the optimizers over ``self.loss``'s parameters."""

    @abstractmethod
    def _explore_actions(self, observation: torch.Tensor) -> torch.Tensor:
        """Exploration actions [B, A] after the warm-up (no gradients)."""

    @abstractmethod
    def _greedy_action(self, observation: torch.Tensor) -> torch.Tensor:
        """The deterministic policy's actions [B, A] (no gradients, eval mode)."""

    @abstractmethod
    def _bootstrap_action(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The next action of the deterministic Bellman residual [B, A]."""

    @abstractmethod
    def update(self) -> float:
        """One gradient step on a sampled batch; returns the critic loss."""

    # -- the networks ----------------------------------------------------------------------------

    @property
    def qnet(self) -> StateActionCritic:
        """The first Q-critic with its current weights (copied in from the loss's stacked
        parameters, so ``state_dict()`` is the trained critic)."""
        self.loss.qvalue_network_params[0].data.to_module(self.critic, inplace=True)
        return self._critic

    @contextmanager
    def _eval_mode(self) -> Iterator[None]:
        """Actor and critic in eval mode, without gradients; their modes are restored."""
        modules = (self.actor, self._critic)
        modes = [m.training for m in modules]
        for module in modules:
            module.eval()
        try:
            with torch.no_grad():
                yield
        finally:
            for module, mode in zip(modules, modes):
                module.train(mode)

    def _critic_values(self, params: TensorDictBase, observation: torch.Tensor,
                       action: torch.Tensor) -> torch.Tensor:
        """Q_i(s, a) of every stacked critic in ``params``: [num_critics, B]."""
        values = []
        for i in range(params.shape[0]):
            with params[i].to_module(self.critic):
                values.append(self._critic(observation, action).squeeze(-1))
        return torch.stack(values)

    # -- acting and evaluation -------------------------------------------------------------------

    def explore(self, observation: np.ndarray, frame: int) -> np.ndarray:
        """Actions [B, A] (float32): uniform in the box during the warm-up, then the policy's
        exploration actions."""
        if frame < self.config.learning_starts:
            return self._rng.uniform(ACTION_LOW, ACTION_HIGH,
                                     (observation.shape[0], self.num_actions)).astype(np.float32)
        with torch.no_grad():
            actions = self._explore_actions(torch.as_tensor(observation, dtype=torch.float32))
        return actions.numpy().astype(np.float32)

    def random_share(self, frame: int) -> float:
        """The share of uniform-random actions at ``frame`` (the ``train/epsilon`` curve)."""
        return 1.0 if frame < self.config.learning_starts else 0.0

    def greedy_actions(self, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The deterministic policy's actions [B, A] for observations [B, *obs] and the first
        critic's Q(s, a) of them [B] (the evaluation policy)."""
        with self._eval_mode():
            obs = torch.as_tensor(observation, dtype=torch.float32)
            action = self._greedy_action(obs)
            q = self._critic_values(self.loss.qvalue_network_params[:1], obs, action)[0]
        return action.numpy(), q.numpy()

    def q_values(self, observation: np.ndarray) -> np.ndarray:
        """Q(s, π(s)) [B, 1]: the first critic at the greedy action, a one-column Q table
        (its argmax is the greedy action and its max the value)."""
        return self.greedy_actions(observation)[1][:, None]

    def _surrogate(self, observation: torch.Tensor) -> torch.Tensor:
        """The attacker's surrogate Q [N, 1] (``attacks.base.QFunction``)."""
        return torch.from_numpy(self.q_values(observation.numpy()))

    # DQN's: bind the attacker's surrogate (:meth:`_surrogate`, Q(s, π(s)) here) and append
    # the attack to the buffer's transforms
    attach_attack = DQNAgent.attach_attack

    def attach_monitor(self, monitor: Any) -> None:
        """Show every written and every sampled batch to ``monitor``
        (``harness.detectors.online.TransitionMonitor``), as DQN does; the losses read its
        ``priority_weight`` as per-transition loss weights."""
        self.monitor = monitor

    # -- residuals -------------------------------------------------------------------------------

    def bellman_residuals(self, batch: TensorDictBase) -> torch.Tensor:
        """|δ| ``[B]`` of the transitions ``batch`` under the current networks (eval mode, no
        gradients; the modes are restored; ``batch`` is not modified).

        δ_i = r + γ(1 − terminated)·min_j Q̄_j(s′, a′) − Q_i(s, a) and |δ| = max_i |δ_i|, the
        reduction of the losses' ``td_error``; a′ is deterministic (:meth:`_bootstrap_action`:
        the loss's target without its sampling noise), so a transition always gets the same
        residual, alone or in any batch.
        """
        with self._eval_mode():
            next_obs = batch.get(("next", "observation")).to(torch.float32)
            next_action = self._bootstrap_action(next_obs)
            next_q = self._critic_values(self.loss.target_qvalue_network_params, next_obs,
                                         next_action).min(dim=0).values
            reward = batch.get(("next", "reward")).reshape(-1)
            alive = (~batch.get(("next", "terminated")).reshape(-1)).to(reward.dtype)
            target = reward + self.config.gamma * alive * next_q
            q = self._critic_values(self.loss.qvalue_network_params,
                                    batch.get("observation").to(torch.float32),
                                    batch.get("action").to(torch.float32))
        return (q - target).abs().max(dim=0).values

    # DQN's chunked scan of :meth:`bellman_residuals` over the whole storage
    td_residuals = DQNAgent.td_residuals

    # -- learning --------------------------------------------------------------------------------

    def write(self, transitions: TensorDict) -> None:
        """Add transitions ``[num_envs, T]`` to the buffer (and show them to the monitor)."""
        flat = transitions.reshape(-1)
        slots = self.buffer.extend(flat)
        if self.monitor is not None:
            self.monitor.on_write(stored_rows(self.buffer, flat, slots), slots, self._frames_seen)

    def _sample(self) -> TensorDictBase:
        """A replay batch, shown to the monitor before the gradient step; the monitor's loss
        weights become the batch's ``priority_weight``, which TorchRL's SAC and TD3 losses
        apply as a weighted mean."""
        sample = self.buffer.sample()
        if self.monitor is not None:
            weights = self.monitor.on_sample(sample, self._frames_seen)
            if weights is not None:
                sample.set("priority_weight", weights.reshape(sample.batch_size))
        return sample

    def _step(self, loss: torch.Tensor, optimizers: Sequence[torch.optim.Optimizer],
              params: Sequence[torch.Tensor]) -> None:
        """Backpropagate ``loss`` and step ``optimizers`` (gradients clipped when configured)."""
        value = float(loss.detach())
        if not math.isfinite(value):
            raise DivergedError(f"{type(self).__name__} loss became {value} after "
                                f"{self.updates_done} updates")
        for optimizer in optimizers:
            optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(params, self.config.max_grad_norm)
        for optimizer in optimizers:
            optimizer.step()

    # hooks of the shared chunked loop (harness.agents.dqn.train_in_chunks)
    def act(self, observation: np.ndarray, frame: int) -> np.ndarray:
        """Exploring actions at ``frame``."""
        return self.explore(observation, frame)

    def exploration(self, frame: int) -> float:
        """The ``train/epsilon`` curve value at ``frame``: the share of random actions."""
        return self.random_share(frame)

    def before_updates(self, frame: int) -> None:
        """Nothing to do before a chunk's updates."""

    def after_chunk(self, frame: int) -> None:
        """Nothing to do after a chunk's updates."""

    def extra_curves(self, curves: list[tuple[int, str, float]], frame: int) -> None:
        """Agent-specific learning curves (e.g. SAC's α)."""

    def train(self, envs: gym.vector.VectorEnv, *, seed: int,
              progress: ProgressFn | None = None, curve_points: int = 100,
              checkpointer: Checkpointer | None = None,
              evaluator: Evaluator | None = None) -> TrainStats:
        """Collect ``total_frames`` frames from ``envs`` and learn from the buffer with DQN's
        chunked loop (``harness.agents.dqn.train_in_chunks``).

        Args:
            envs: a vector env over Box actions with ``autoreset_mode=SAME_STEP``.
            seed: seeds the envs' resets.
            progress: called with the frame count about every 1% of the budget.
            curve_points: about how many points each learning curve gets.
            checkpointer: resumes from and saves checkpoints (``harness.checkpoint``).
            evaluator: the periodic evaluation, or None (``train_in_chunks``).
        """
        return train_in_chunks(self, envs, seed=seed, progress=progress,
                               curve_points=curve_points, checkpointer=checkpointer,
                               evaluator=evaluator)
