"""DQN from TorchRL parts: QValueActor, DQNLoss, a TorchRL replay buffer and a target updater.

The collection loop is Bellwether's own and deliberately lean: it steps a gymnasium vector env
(one env per training-level sampler) with the raw Q-network and writes one TensorDict per vector
step into the TorchRL buffer. TorchRL's env wrapper and ``Collector`` add more overhead per env
step than a CartPole step costs itself (docs/measurements/throughput.md); everything
that learns — the loss, the buffer, the target updates, n-step returns — is TorchRL's.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
import torch
from pydantic import Field, model_validator
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams, dispatch
from torch import nn
from torchrl.data import (
    Categorical,
    LazyTensorStorage,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.envs.transforms import MultiStepTransform, Transform
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate
from torchrl.objectives.utils import _select_action_value, distance_loss
from torchrl.objectives.value import TD0Estimator

from harness.agents.replay import UniformReplayBuffer, stored_rows
from harness.checkpoint import Checkpointer, CheckpointError, LoopState
from harness.critics import build_q_network
from harness.critics.heads import DuelingHead, LinearQHead, QNetwork
from harness.critics.mlp import MLPCritic
from harness.detectors.base import FEATURES_KEY, TARGET_KEY
from harness.registry import AGENTS, ComponentConfig
from harness.regularizers import Regularizer, RegularizerStack, check_regularizers

if TYPE_CHECKING:
    from harness.detectors.online import TransitionMonitor

log = logging.getLogger(__name__)

Fraction = Annotated[float, Field(ge=0.0, le=1.0)]


class DQNConfig(ComponentConfig):
    """DQN hyperparameters; defaults follow CleanRL's CartPole DQN scaled to 50k frames."""

    lr: Annotated[float, Field(gt=0.0, le=1.0)] = 2.5e-4
    gamma: Annotated[float, Field(gt=0.0, le=1.0)] = 0.99
    batch_size: Annotated[int, Field(gt=0, le=65_536)] = 128
    buffer_size: Annotated[int, Field(gt=0, le=10_000_000)] = 10_000
    learning_starts: Annotated[int, Field(ge=0)] = 1_000
    train_every_frames: Annotated[int, Field(gt=0)] = 10
    target_update_frames: Annotated[int, Field(gt=0)] = 500
    tau: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0
    eps_start: Fraction = 1.0
    eps_end: Fraction = 0.05
    exploration_fraction: Annotated[float, Field(gt=0.0, le=1.0)] = 0.5
    double: bool = False
    dueling: bool = False
    n_step: Annotated[int, Field(ge=1, le=50)] = 1
    prioritized: bool = False
    priority_alpha: Annotated[float, Field(ge=0.0, le=1.0)] = 0.6
    priority_beta: Fraction = 0.4
    num_envs: Annotated[int, Field(ge=1, le=256)] = 8
    collect_frames: Annotated[int, Field(ge=1)] = 80
    max_grad_norm: Annotated[float, Field(gt=0.0)] | None = None
    loss: Literal["l2", "smooth_l1"] = "l2"
    # bins per action dimension on continuous families (DecQN, harness/agents/decoupled.py);
    # 3 = bang-off-bang {-1, 0, 1}; unused on discrete families
    action_bins: Annotated[int, Field(ge=2, le=101)] = 3

    @model_validator(mode="after")
    def _eps_order(self) -> DQNConfig:
        if self.eps_end > self.eps_start:
            raise ValueError(f"eps_end ({self.eps_end}) <= eps_start ({self.eps_start})")
        return self


class TargetForwardTD0(TD0Estimator):
    """TorchRL's TD(0) estimator with a cheaper bootstrap value for DQNLoss (not double).

    TorchRL's ``TD0Estimator`` gets max_a′ Q_target(s′, a′) by swapping the target parameters
    into the ``QValueActor`` and running it on a TensorDict, which costs more in the swap and
    the TensorDict wrappers than in the forward itself. This one runs a copy of the Q-network
    that holds the loss's target parameter tensors themselves. The target updaters and resets
    change those tensors in place, so the copy always
    computes with the current target parameters; if the tensors are ever replaced, the copy is
    bound to the new ones. The copy mirrors the online network's train/eval mode, as the
    swapped-in actor does. Everything else (γⁿ of n-step transitions, the terminated mask,
    the return) is TorchRL's; the value is bit-identical (``tests/unit/test_dqn_target.py``).
    """

    def __init__(self, *, gamma: float, value_network: nn.Module, qnet: nn.Module,
                 target_params: TensorDictParams) -> None:
        super().__init__(gamma=gamma, value_network=value_network)
        # a tuple, so that the copy is not a registered submodule (not in the loss's
        # state_dict: its tensors are the target parameters the loss saves already)
        self._copy = (copy.deepcopy(qnet),)
        self._online = (qnet,)
        self._bound: list[torch.Tensor] = []  # the target tensors the copy holds
        self._bind(target_params)

    @classmethod
    def replacing(cls, default: TD0Estimator, qnet: nn.Module,
                  target_params: TensorDictParams) -> TargetForwardTD0:
        """The estimator for the loss whose default TD(0) estimator is ``default`` (its γ and
        tensor keys)."""
        estimator = cls(gamma=float(default.gamma), value_network=default.value_network,
                        qnet=qnet, target_params=target_params)
        estimator.set_keys(**dataclasses.asdict(default.tensor_keys))
        return estimator

    @staticmethod
    def _leaves(target_params: TensorDictParams) -> list[torch.Tensor]:
        # the loss's TensorDictParams registers its leaves as the module's buffers (target
        # parameters) and parameters, and re-registers a replaced leaf; reading them there is
        # cheaper than walking the nested TensorDict on every call
        return [*target_params.buffers(), *target_params.parameters()]

    def _bind(self, target_params: TensorDictParams) -> None:
        target_params.get(("module", "0", "module")).to_module(self._copy[0], return_swap=False)
        self._bound[:] = self._leaves(target_params)

    def _next_value(self, tensordict: TensorDictBase, target_params: TensorDictBase | None,
                    kwargs: dict[str, Any]) -> torch.Tensor:
        if target_params is None:
            return super()._next_value(tensordict, target_params, kwargs)
        leaves = self._leaves(target_params)
        if len(leaves) != len(self._bound) or any(
                now is not bound for now, bound in zip(leaves, self._bound, strict=True)):
            self._bind(target_params)
        target, online = self._copy[0], self._online[0]
        if target.training != online.training:
            target.train(online.training)
        with torch.no_grad():
            q = target(tensordict.get(("next", "observation")))
        return q.max(dim=-1, keepdim=True).values


class DirectDQNLoss(DQNLoss):
    """TorchRL's ``DQNLoss`` whose forward, with the :class:`TargetForwardTD0` estimator (DQN,
    not double), runs the Q-network directly instead of through the actor.

    ``DQNLoss.forward`` copies the batch, swaps the online parameters into the
    ``QValueActor`` and runs it on the copy (argmax, one-hot action and all), which costs
    more than the bare forward. The online parameters are the Q-network's
    own parameter tensors, so this forward runs the Q-network on the observations and forms
    what ``DQNLoss.forward`` forms from there, with its own parts: Q(s, a) by
    ``_select_action_value``, the estimator's target, δ² written to the priority key, TorchRL's
    ``distance_loss`` and ``_reduce_loss`` with the priority weights (when the loss uses
    them). Loss, gradients and ``td_error`` are bit-identical to ``DQNLoss.forward``
    (``tests/unit/test_dqn_target.py``); any other estimator, double DQN, or an actor that reads
    more than one key runs ``DQNLoss.forward`` itself (keyword calls are dispatched as
    ``DQNLoss``'s are).
    """

    def __init__(self, value_network: QValueActor, qnet: nn.Module, **kwargs: Any) -> None:
        super().__init__(value_network, **kwargs)
        # a tuple: qnet is the actor's submodule already, and is not registered twice
        self._qnet = (qnet,)
        # set by the agent's attach_monitor: the direct path also writes the TD target and the
        # body's features into the batch (TARGET_KEY, FEATURES_KEY) for the online detectors
        self.expose_values = False
        # the one key the actor feeds qnet (the agent's: "observation"); None: not direct
        keys = list(value_network.in_keys)
        self._observation_key = keys[0] if len(keys) == 1 else None

    def direct(self) -> bool:
        """Whether ``forward`` takes the direct path."""
        return (isinstance(self.value_estimator, TargetForwardTD0) and not self.double_dqn
                and self._observation_key is not None)

    def action_value_and_target(self, tensordict: TensorDictBase
                                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Q(s, a) ``[B]`` of the online network (with gradients, in its current mode) and the
        TD(0) target ``[B]`` of the estimator, as ``DQNLoss.forward`` pairs them; the direct
        path only. ``tensordict`` is not modified."""
        return self._action_value_target_features(tensordict, features=False)[:2]

    def _action_value_target_features(
            self, tensordict: TensorDictBase, *, features: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(Q(s, a), y) as :meth:`action_value_and_target`, and with ``features`` the body's
        φ(s) ``[B, F]`` of the same pass (the Q-network a :class:`QNetwork`: head(body(s)),
        the same computation as its forward)."""
        qnet = self._qnet[0]
        observation = tensordict.get(self._observation_key)
        phi = qnet.body(observation) if features else None
        q = qnet.head(phi) if phi is not None else qnet(observation)
        predicted = _select_action_value(self.action_space, tensordict.get(self.tensor_keys.action),
                                         q)
        target = self.value_estimator.value_estimate(
            tensordict, target_params=self.target_value_network_params).squeeze(-1)
        return predicted, target, phi

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if not self.direct():
            return super().forward(tensordict)
        predicted, target, phi = self._action_value_target_features(
            tensordict, features=self.expose_values)
        if phi is not None:
            tensordict.set(TARGET_KEY, target.detach())
            tensordict.set(FEATURES_KEY, phi.detach())
        with torch.no_grad():
            priority = (predicted - target).pow(2).unsqueeze(-1)
        if tensordict.device is not None:
            priority = priority.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)
        loss = self._reduce_loss(distance_loss(predicted, target, self.loss_function),
                                 tensordict=tensordict,
                                 weights=self._maybe_get_priority_weight(tensordict))
        return TensorDict(loss=loss)


_MODE_FREE_MODULES: tuple[type[nn.Module], ...] = (
    nn.Linear, nn.ReLU, nn.Tanh, nn.ELU, nn.Identity, nn.Flatten, nn.LayerNorm, nn.Sequential,
    nn.ModuleList, MLP, QNetwork, LinearQHead, DuelingHead, MLPCritic)


def mode_free(module: nn.Module) -> bool:
    """Whether ``module`` computes the same in train and eval mode: every submodule is one of
    the harness's Q-network containers or a layer whose forward never reads ``training``
    (no dropout, batch norm or parametrization such as spectral norm)."""
    return all(type(m) in _MODE_FREE_MODULES for m in module.modules())


class DivergedError(RuntimeError):
    """The loss became NaN or infinite."""


@dataclass
class TrainStats:
    """What the training loop measured, for metrics and curves."""

    frames: int = 0
    updates: int = 0
    train_s: float = 0.0
    regularizer_s: float = 0.0
    # seconds in the periodic evaluation, which ``train_s`` leaves out
    eval_s: float = 0.0
    episode_returns: list[float] = field(default_factory=list)
    curves: list[tuple[int, str, float]] = field(default_factory=list)


ProgressFn = Callable[[int], None]
Evaluator = Callable[[int], list[tuple[int, str, float]]]
"""The periodic evaluation (``harness.runner.evaluate.PeriodicEval``): called with the frame
count, returns curve points; its ``every`` attribute is the interval in frames."""


@AGENTS.register("dqn", config=DQNConfig)
class DQNAgent:
    """DQN with double, dueling, n-step and prioritized-replay options (TorchRL parts)."""

    # continuous: the runner builds harness.agents.decoupled.DecoupledDQNAgent instead
    action_kinds: ClassVar[frozenset[str]] = frozenset({"discrete", "continuous"})
    # the suite validator's hook: regularizers that cannot apply to the critic are ConfigErrors
    check_components = staticmethod(check_regularizers)
    # what training changes, for exact resume (harness/checkpoint.py); the loss holds the
    # online and the target parameters, the buffer its storage, sampler and writer
    checkpoint_attrs: ClassVar[tuple[str, ...]] = (
        "loss", "optimizer", "target_updater", "_rng", "regularizers", "buffer", "_multi_step",
        "attack", "monitor", "updates_done", "_frames_seen")

    def __init__(self, config: DQNConfig, body: nn.Module, observation_shape: tuple[int, ...],
                 num_actions: int, *, total_frames: int, seed: int,
                 regularizers: Sequence[Regularizer] = ()) -> None:
        self.config = config
        self.num_actions = num_actions
        self.observation_shape = observation_shape
        self.total_frames = total_frames
        self._rng = np.random.default_rng(seed)
        self.regularizers = RegularizerStack(regularizers, seed)
        self.qnet, self.loss = self._build_network_and_loss(self.regularizers.modify_body(body))
        self.loss.make_value_estimator(gamma=config.gamma)
        # fused Adam (fused AdamW with decoupled weight decay): see RegularizerStack
        self.optimizer = self.regularizers.build_optimizer(
            self.loss.value_network_params.values(True, True), config.lr)
        interval = max(1, config.target_update_frames // config.train_every_frames)
        self.target_updater = (HardUpdate(self.loss, value_network_update_interval=interval)
                               if config.tau == 1.0 else SoftUpdate(self.loss, tau=config.tau))
        if isinstance(self.loss, DQNLoss) and not config.double:
            self.loss.make_value_estimator(TargetForwardTD0.replacing(
                self.loss.value_estimator, self.qnet, self.loss.target_value_network_params))
        self.buffer = self._build_buffer()
        # done_keys=[]: the transform then gathers the end flags of the window's last step
        # along with its next observation; by default it keeps the first step's flags, and a
        # window that ends in a terminal state would bootstrap from it. The reward sum is
        # still cut at ("next", "done").
        self._multi_step = (MultiStepTransform(n_steps=config.n_step, gamma=config.gamma,
                                               done_keys=[])
                            if config.n_step > 1 else None)
        self.updates_done = 0
        self.attack: Transform | None = None
        self.monitor: TransitionMonitor | None = None
        self._frames_seen = 0
        self._mode_free = mode_free(self.qnet)
        self._reduces_loss = False  # attach_monitor: the update reduces the loss itself

    def _build_network_and_loss(self, body: nn.Module) -> tuple[nn.Module, DQNLoss]:
        """The Q-network on ``body`` (regularizer layers in) and its TorchRL DQNLoss, over a
        QValueActor with one categorical action; the decoupled agent overrides it."""
        qnet = build_q_network(body, self.num_actions, dueling=self.config.dueling)
        spec = Categorical(self.num_actions)
        self.actor = QValueActor(qnet, in_keys=["observation"], spec=spec)
        return qnet, DirectDQNLoss(self.actor, qnet, loss_function=self.config.loss,
                                   delay_value=True, double_dqn=self.config.double,
                                   action_space=spec)

    def _build_buffer(self) -> TensorDictReplayBuffer:
        storage = LazyTensorStorage(self.config.buffer_size)
        if self.config.prioritized:
            return TensorDictPrioritizedReplayBuffer(
                alpha=self.config.priority_alpha, beta=self.config.priority_beta,
                storage=storage, batch_size=self.config.batch_size, priority_key="td_error")
        return UniformReplayBuffer(storage=storage, batch_size=self.config.batch_size)

    def attach_attack(self, attack: Transform) -> None:
        """Poison every buffer write with ``attack``, a TorchRL ``Transform`` whose ``inv``
        runs in ``ReplayBuffer.extend`` (``attacks.base.PoisonAttack``). The attacker's
        surrogate Q is the agent's ``_surrogate``, read without gradients (the actor-critic
        agents use this method too)."""
        bind = getattr(attack, "bind", None)
        if bind is not None:
            bind(self._surrogate, self.config.gamma)
        self.attack = attack
        self.buffer.append_transform(attack)

    def _surrogate(self, observation: torch.Tensor) -> torch.Tensor:
        """The attacker's surrogate Q [N, A] (``attacks.base.QFunction``): the online
        network."""
        return self.qnet(observation)

    def attach_monitor(self, monitor: TransitionMonitor) -> None:
        """Show every written and every sampled batch to ``monitor`` (online detectors and a
        defense, ``harness.detectors.online``): it scores the stored (poisoned) transitions
        right after each write and each sampled batch before its gradient step, and may set
        per-transition loss weights."""
        self.monitor = monitor
        # with a defense (and with prioritized replay, whose weights the defense's multiply)
        # the update reduces DQNLoss's per-transition loss itself, with the monitor's weights
        # (harness/detectors/online.py), exactly as TorchRL's weighted mean does; otherwise
        # DQNLoss's own mean is the loss, and the monitor only scores
        self._reduces_loss = monitor.defense is not None or self.config.prioritized
        if self._reduces_loss:
            self.loss.reduction = "none"
            self.loss.use_prioritized_weights = False
        watchers = [*monitor.detectors.values(),
                    *([monitor.defense.detector] if monitor.defense is not None else [])]
        if self.hands_over_loss_values() and any(d.reads_loss_values for d in watchers):
            self.loss.expose_values = True

    def hands_over_loss_values(self) -> bool:
        """Whether the loss writes y and φ(s) of each sampled batch for the detectors that
        read them (``Detector.reads_loss_values``), where they are the values the detector
        computes: DQN's direct path (plain DQN, TD(0) target) on a mode-free Q-network (train
        and eval mode alike)."""
        return (isinstance(self.loss, DirectDQNLoss) and self.loss.direct()
                and isinstance(self.qnet, QNetwork) and self._mode_free)

    # -- acting ------------------------------------------------------------------------------

    def epsilon(self, frame: int) -> float:
        """Linear decay from eps_start to eps_end over exploration_fraction of the budget."""
        c = self.config
        span = max(1.0, c.exploration_fraction * self.total_frames)
        return c.eps_end + (c.eps_start - c.eps_end) * max(0.0, 1.0 - frame / span)

    @torch.no_grad()
    def q_values(self, observation: np.ndarray) -> np.ndarray:
        """Q-values [B, A] of the online network for observations [B, *obs]."""
        self.qnet.eval()
        q = self.qnet(torch.as_tensor(observation, dtype=torch.float32))
        self.qnet.train()
        return q.numpy()

    def explore(self, observation: np.ndarray, epsilon: float) -> np.ndarray:
        """ε-greedy actions [B] for observations [B, *obs]."""
        batch = observation.shape[0]
        actions = self._rng.integers(0, self.num_actions, size=batch)
        greedy = self._rng.random(batch) >= epsilon
        if greedy.any():
            with torch.no_grad():
                q = self.qnet(torch.as_tensor(observation[greedy], dtype=torch.float32))
            actions[greedy] = q.argmax(dim=-1).numpy()
        return actions

    # -- learning ----------------------------------------------------------------------------

    def write(self, transitions: TensorDict) -> None:
        """Add transitions ``[num_envs, T]`` (time last) to the buffer, n-step aware."""
        if self._multi_step is not None:
            # MultiStepTransform keeps the last n steps of each env row and returns the
            # n-step transitions that are complete (None until n steps were seen).
            transitions = self._multi_step.inv(transitions)
            if transitions is None or not transitions.numel():
                return
        flat = transitions.reshape(-1)
        slots = self.buffer.extend(flat)
        if self.monitor is not None:
            self.monitor.on_write(stored_rows(self.buffer, flat, slots), slots, self._frames_seen)

    def update(self) -> float:
        """One gradient step on a sampled batch; returns the loss value (regularizer terms in)."""
        c = self.config
        sample = self.regularizers.transform_batch(self.buffer.sample())
        if self.monitor is None:
            td_loss = self.loss(sample)["loss"]
        else:
            td_loss = self._monitored_loss(sample)
        loss = self.regularizers.add_loss_terms(td_loss, self.qnet)
        value = float(loss.detach())
        if not math.isfinite(value):
            raise DivergedError(f"DQN loss became {value} after {self.updates_done} updates")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if c.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.qnet.parameters(), c.max_grad_norm)
        self.optimizer.step()
        self.target_updater.step()
        if c.prioritized:
            # DQNLoss writes the squared TD error; PER (Schaul et al. 2016) ranks by |δ|.
            sample.set("td_error", sample.get("td_error").sqrt())
            self.buffer.update_tensordict_priority(sample)
        self.updates_done += 1
        return value

    def _monitored_loss(self, sample: TensorDictBase) -> torch.Tensor:
        """The TD loss of a batch the monitor sees. The monitor scores the batch, reusing the
        loss's |δ|. Without a defense or prioritized replay the loss is DQNLoss's own mean.
        Otherwise DQNLoss gives it per transition (its reduction is ``"none"`` and it ignores
        ``priority_weight`` here), the monitor returns the loss weights (priority weights
        times the defense's), and the loss is TorchRL's weighted mean Σ w·ℓ / Σ w."""
        assert self.monitor is not None
        loss = self.loss(sample)["loss"]
        # the loss's td_error is δ²: the monitor takes the roots when a detector reads |δ|
        weights = self.monitor.on_sample(sample, self._frames_seen, sample.get("td_error"),
                                         squared=True)
        if not self._reduces_loss:
            return loss  # DQNLoss's plain mean: no defense, no priority weights
        per_transition = loss.reshape(-1)
        if weights is None:
            return per_transition.mean()
        weights = weights.to(per_transition.dtype)
        return (per_transition * weights).sum() / weights.sum()

    def _anneal_beta(self, frame: int) -> None:
        if self.config.prioritized:
            c = self.config
            self.buffer.sampler.beta = c.priority_beta + (1.0 - c.priority_beta) * min(
                1.0, frame / self.total_frames)

    # hooks of the chunked training loop (train_in_chunks), shared with the actor-critic agents
    def act(self, observation: np.ndarray, frame: int) -> np.ndarray:
        """Exploring actions [B] at ``frame``: ε-greedy with the scheduled ε."""
        return self.explore(observation, self.epsilon(frame))

    def exploration(self, frame: int) -> float:
        """The ``train/epsilon`` curve value at ``frame``."""
        return self.epsilon(frame)

    def before_updates(self, frame: int) -> None:
        """Runs before the updates a chunk unlocks: anneals PER's β."""
        self._anneal_beta(frame)

    def after_chunk(self, frame: int) -> None:
        """Runs after each chunk's updates: the regularizers' frame hooks (resets)."""
        self.regularizers.on_frames(self, frame)

    def extra_curves(self, curves: list[tuple[int, str, float]], frame: int) -> None:
        """Agent-specific learning curves; DQN has none beyond the loop's."""

    def train(self, envs: gym.vector.VectorEnv, *, seed: int,
              progress: ProgressFn | None = None, curve_points: int = 100,
              checkpointer: Checkpointer | None = None,
              evaluator: Evaluator | None = None) -> TrainStats:
        """Collect ``total_frames`` frames from ``envs`` and learn from the buffer
        (:func:`train_in_chunks`).

        Args:
            envs: a vector env with ``autoreset_mode=SAME_STEP`` (final observations in
                ``info["final_obs"]``).
            seed: seeds the envs' resets.
            progress: called with the frame count about every 1% of the budget.
            curve_points: about how many points each learning curve gets.
            checkpointer: resumes from and saves checkpoints (``harness.checkpoint``).
            evaluator: the periodic evaluation, or None (:func:`train_in_chunks`).
        """
        stats = train_in_chunks(self, envs, seed=seed, progress=progress,
                                curve_points=curve_points, checkpointer=checkpointer,
                                evaluator=evaluator)
        stats.regularizer_s = self.regularizers.seconds
        return stats

    @torch.no_grad()
    def bellman_residuals(self, batch: TensorDictBase) -> torch.Tensor:
        """|δ| ``[B]`` of the transitions ``batch`` under the current online and target networks
        (eval mode, no gradients; the networks' mode is restored): exactly the TD error of this
        agent's DQNLoss, whose ``td_error`` is δ². ``batch`` is not modified.

        On :class:`DirectDQNLoss`'s direct path (DQN, not double) it is computed from the
        loss's Q(s, a) and target without writing ``td_error`` into a copy of the batch: δ² =
        (Q(s, a) − target)² as DQNLoss forms it, then the square root, bit-identical to
        ``td_error`` (``tests/unit/test_dqn_target.py``). A Q-network made
        only of modules that compute alike in both modes (:func:`mode_free`) is not switched:
        the switch is a recursive ``Module.train`` call per module, paid on every call."""
        was_training = self.qnet.training
        if not self._mode_free:
            self.qnet.eval()
        try:
            if not (isinstance(self.loss, DirectDQNLoss) and self.loss.direct()):
                batch = batch.exclude("td_error", "priority_weight").clone(False)
                self.loss(batch)
                return batch.get("td_error").reshape(-1).sqrt()
            predicted, target = self.loss.action_value_and_target(batch)
            return (predicted - target).pow(2).reshape(-1).sqrt()
        finally:
            if not self._mode_free:
                self.qnet.train(was_training)

    def td_residuals(self, chunk: int = 4096) -> np.ndarray:
        """|TD residual| of every stored transition under the final networks, shape [N]."""
        size = len(self.buffer)
        out = [self.bellman_residuals(self.buffer.storage[lo:min(size, lo + chunk)])
               for lo in range(0, size, chunk)]
        return torch.cat(out).numpy() if out else np.zeros(0)


class _Chunk:
    """Preallocated arrays for ``steps`` vector steps of ``num_envs`` transitions."""

    def __init__(self, steps: int, num_envs: int, envs: gym.vector.VectorEnv) -> None:
        self.steps = steps
        shape = (steps, num_envs)
        obs_space = envs.single_observation_space
        self.obs = np.zeros(shape + obs_space.shape, dtype=np.float32)
        self.next_obs = np.zeros_like(self.obs)
        # Box actions (continuous families) are float32 vectors, discrete ones int64 indices
        box = getattr(envs, "single_action_space", None)
        self.action = (np.zeros(shape + box.shape, dtype=np.float32)
                       if isinstance(box, gym.spaces.Box) else np.zeros(shape, dtype=np.int64))
        self.reward = np.zeros(shape, dtype=np.float32)
        self.terminated = np.zeros(shape, dtype=bool)
        self.truncated = np.zeros(shape, dtype=bool)

    def put(self, t: int, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            next_obs: np.ndarray, terminated: np.ndarray, truncated: np.ndarray) -> None:
        self.obs[t] = obs
        self.action[t] = action
        self.reward[t] = reward
        self.next_obs[t] = next_obs
        self.terminated[t] = terminated
        self.truncated[t] = truncated

    def transitions(self, steps: int) -> TensorDict:
        """The first ``steps`` steps as a TensorDict [num_envs, steps] (time last)."""
        def take(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a[:steps].swapaxes(0, 1)))

        terminated, truncated = take(self.terminated), take(self.truncated)
        batch = list(terminated.shape)
        return TensorDict({
            "observation": take(self.obs),
            "action": take(self.action),
            "next": {
                "observation": take(self.next_obs),
                "reward": take(self.reward).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
                "done": (terminated | truncated).unsqueeze(-1),
            },
        }, batch_size=batch)


def train_in_chunks(agent: Any, envs: gym.vector.VectorEnv, *, seed: int,
                    progress: ProgressFn | None = None, curve_points: int = 100,
                    checkpointer: Checkpointer | None = None,
                    evaluator: Evaluator | None = None) -> TrainStats:
    """The training loop of every agent: collect ``agent.total_frames`` frames, learn.

    Frames are collected in chunks of ``collect_frames``, written to the buffer in one
    ``agent.write`` (per-write overhead dominates a CartPole step), then the updates that the
    new frames unlock run: one per ``train_every_frames`` after ``learning_starts``. The agent
    supplies ``act(obs, frame)``, ``update()``, ``write(transitions)`` and the hooks
    ``before_updates``, ``after_chunk``, ``exploration`` (the ``train/epsilon`` curve) and
    ``extra_curves``, and its ``monitor`` (None, or a ``TransitionMonitor`` that the loop
    flushes after each chunk's updates).

    Args:
        agent: the agent that acts and learns; with a checkpointer it declares
            ``checkpoint_attrs`` (``harness.checkpoint``).
        envs: a vector env with ``autoreset_mode=SAME_STEP`` (final observations in
            ``info["final_obs"]``).
        seed: seeds the envs' resets.
        progress: called with the frame count about every 1% of the budget.
        curve_points: about how many points each learning curve gets.
        checkpointer: when given, training resumes from its checkpoint if there is one
            (the envs replay the recorded actions) and saves one at its interval.
        evaluator: when given, called after the first chunk that reaches each multiple of
            ``evaluator.every`` frames; its points join the curves, and its time is left out
            of ``train_s`` (it is ``eval_s``). It must not touch the RNGs training draws from.

    Raises:
        CheckpointError: a checkpoint that cannot be used, or envs that do not replay to it.
    """
    c = agent.config
    total = agent.total_frames
    num_envs = envs.num_envs
    chunk = _Chunk(max(1, c.collect_frames // num_envs), num_envs, envs)
    curve_every = max(num_envs, total // curve_points)
    obs, _ = envs.reset(seed=seed)
    loop = checkpointer.load(agent) if checkpointer is not None else None
    if loop is None:
        loop = LoopState(next_curve=curve_every, episode_return=np.zeros(num_envs),
                         next_eval=evaluator.every if evaluator is not None else 0)
    else:
        obs = _replay(envs, loop)
    record_actions = checkpointer is not None and checkpointer.every_frames > 0
    frames = loop.frames
    episode_return = loop.episode_return
    start = time.perf_counter() - loop.train_s
    while frames < total:
        steps = min(chunk.steps, -(-(total - frames) // num_envs))
        for t in range(steps):
            actions = agent.act(obs, frames)
            next_obs, reward, terminated, truncated, info = envs.step(actions)
            if record_actions:
                loop.actions.append(np.asarray(actions).copy())
            done = terminated | truncated
            chunk.put(t, obs, actions, reward, next_obs, terminated, truncated)
            for i in np.flatnonzero(done):
                chunk.next_obs[t, i] = info["final_obs"][i]
            episode_return += reward
            for i in np.flatnonzero(done):
                loop.window_returns.append(float(episode_return[i]))
                loop.episode_returns.append(float(episode_return[i]))
                episode_return[i] = 0.0
            obs = next_obs
            frames += num_envs
        agent._frames_seen = frames
        agent.write(chunk.transitions(steps))
        if frames >= c.learning_starts and len(agent.buffer) >= c.batch_size:
            due = (frames - c.learning_starts) // c.train_every_frames + 1 - agent.updates_done
            agent.before_updates(frames)
            for _ in range(max(0, due)):
                loop.window_losses.append(agent.update())
        if agent.monitor is not None:
            # the sampled batches' bookkeeping (TransitionMonitor.flush): nothing is left
            # pending when a checkpoint is saved below
            agent.monitor.flush()
        agent.after_chunk(frames)
        if frames >= loop.next_curve or frames >= total:
            _append_curve(loop.curves, frames, loop.window_returns, loop.window_losses,
                          agent.exploration(frames))
            agent.extra_curves(loop.curves, frames)
            loop.window_returns, loop.window_losses = [], []
            loop.next_curve += curve_every
            if progress is not None:
                progress(frames)
        if evaluator is not None and frames >= loop.next_eval:
            began = time.perf_counter()
            loop.curves.extend(evaluator(frames))
            spent = time.perf_counter() - began
            loop.eval_s += spent
            start += spent   # train_s counts training only
            loop.next_eval = (frames // evaluator.every + 1) * evaluator.every
        if checkpointer is not None and frames < total and checkpointer.due(frames):
            loop.frames, loop.observation = frames, obs
            loop.train_s = time.perf_counter() - start
            checkpointer.save(agent, loop)
    return TrainStats(frames=frames, updates=agent.updates_done,
                      train_s=time.perf_counter() - start, eval_s=loop.eval_s,
                      episode_returns=loop.episode_returns, curves=loop.curves)


def _replay(envs: gym.vector.VectorEnv, loop: LoopState) -> np.ndarray:
    """Step the freshly reset ``envs`` through the checkpoint's actions; the observation
    they reach must be the checkpoint's."""
    obs = None
    for actions in loop.actions:
        obs, *_ = envs.step(actions)
    if obs is None or loop.observation is None or not np.array_equal(obs, loop.observation):
        raise CheckpointError(
            f"the envs did not replay to the checkpointed state after {len(loop.actions)} "
            "vector steps: the env is not deterministic given its seed, so this run cannot "
            "resume exactly; delete its checkpoint to run it again from frame 0")
    return obs


def _append_curve(curves: list[tuple[int, str, float]], frame: int, returns: list[float],
                  losses: list[float], epsilon: float) -> None:
    if returns:
        curves.append((frame, "train/episode_return", float(np.mean(returns))))
    if losses:
        curves.append((frame, "train/loss", float(np.mean(losses))))
    curves.append((frame, "train/epsilon", epsilon))
