"""DQN on continuous actions, DecQN-style (Seyde et al., ICLR 2023, "Solving Continuous Control
via Q-learning"): every action dimension j of the Box [-1, 1]^M is discretised into
``action_bins`` evenly spaced values (3 = bang-off-bang {-1, 0, 1}), a decoupled head gives
one utility U_j(s, b) per dimension and bin, and the joint value is their mean

    Q(s, a) = (1/M) Σ_j U_j(s, a_j),    y = r + γⁿ(1 − terminated)·(1/M) Σ_j max_b Ū_j(s′, b),

so the greedy action and the target's max decompose into per-dimension argmaxes (M·bins
outputs instead of bins^M). Users ask for it as ``dqn`` on a family with
``action_kind = "continuous"``: the runner builds :class:`DecoupledDQNAgent` with the same
``DQNConfig`` (``action_bins`` sets the bins) and the same critic body, regularizers, replay
buffer, n-step transform, target updates, ε schedule and training loop as ``DQNAgent``, from
which it inherits. The buffer stores the env's float action vector (bin values); the loss maps
it back to bins.

The loss is Bellwether's own (:class:`DecoupledQLoss`, a TorchRL ``LossModule``) because
TorchRL's ``DQNLoss`` has no decoupled heads; it keeps ``DQNLoss``'s contract (functional online
and target parameters for ``HardUpdate``/``SoftUpdate``, ``td_error`` = δ² written into the
batch, ``priority_weight`` as loss weights, TorchRL's TD(0) estimator for γⁿ and the terminal
mask), so prioritized replay, the detectors and the regularizers work unchanged.

Exploration is ε-greedy per dimension: each dimension takes a uniform bin with probability ε,
independently, as the independent learners of DecQN's multi-agent view would.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule, ValueEstimators
from torchrl.objectives.utils import distance_loss

from harness.agents.dqn import DQNAgent, DQNConfig
from harness.critics import QNetwork

ACTION_LOW, ACTION_HIGH = -1.0, 1.0


class DecoupledQHead(nn.Module):
    """Features [..., F] → utilities U [..., M, bins]; with ``dueling``,
    U_j(s, b) = V(s) + A_j(s, b) − mean_b′ A_j(s, b′), so Q = V + the mean centred advantage."""

    def __init__(self, feature_dim: int, dims: int, bins: int, *, dueling: bool) -> None:
        super().__init__()
        self.dims = dims
        self.bins = bins
        self.utility = nn.Linear(feature_dim, dims * bins)
        self.value = nn.Linear(feature_dim, 1) if dueling else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        utility = self.utility(features).unflatten(-1, (self.dims, self.bins))
        if self.value is None:
            return utility
        return (self.value(features).unsqueeze(-1) + utility
                - utility.mean(dim=-1, keepdim=True))


def bin_index(action: torch.Tensor, bins: int) -> torch.Tensor:
    """The nearest bin [..., M] (int64) of float actions [..., M] in [-1, 1]."""
    scaled = (action.to(torch.float32) - ACTION_LOW) / (ACTION_HIGH - ACTION_LOW) * (bins - 1)
    return scaled.round().to(torch.int64).clamp(0, bins - 1)


class DecoupledQLoss(LossModule):
    """DecQN's TD loss on the joint value Q(s, a) = mean_j U_j(s, a_j) (see the module doc).

    Args:
        value_network: observations [B, *obs] → utilities [B, M, bins].
        bins: bins per action dimension.
        loss_function: ``l2`` or ``smooth_l1`` on δ = y − Q(s, a).
        double: Double DQN per dimension: b′_j = argmax U_j(s′) under the online network,
            evaluated by the target network.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written (TorchRL's ``set_keys`` convention)."""

        action: NestedKey = "action"
        value: NestedKey = "state_value"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0

    value_network: nn.Module
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: nn.Module, bins: int, *, loss_function: str = "l2",
                 double: bool = False) -> None:
        super().__init__()
        self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.bins = bins
        self.loss_function = loss_function
        self.double = double
        self.reduction = "mean"

    def _forward_value_estimator_keys(self, **kwargs: Any) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(value=self.tensor_keys.value,
                                           reward=self.tensor_keys.reward,
                                           done=self.tensor_keys.done,
                                           terminated=self.tensor_keys.terminated)

    def make_value_estimator(self, value_type: ValueEstimators | None = None,
                             **hyperparams: Any) -> None:
        """TorchRL's TD(0) estimator (γ^steps_to_next_obs for n-step batches), fed the next
        value computed in :meth:`forward`."""
        from torchrl.objectives.value import TD0Estimator

        if value_type not in (None, ValueEstimators.TD0):
            raise ValueError(f"{type(self).__name__} supports the TD0 value estimator "
                             f"only, not {value_type}")
        self._value_estimator = TD0Estimator(value_network=None, **hyperparams)
        self.value_type = ValueEstimators.TD0
        self._forward_value_estimator_keys()

    def _utilities(self, params: TensorDictBase, observation: torch.Tensor) -> torch.Tensor:
        with params.to_module(self.value_network):
            return self.value_network(observation)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The loss of a batch [B]; writes ``td_error`` = δ² [B, 1] into ``tensordict``."""
        keys = self.tensor_keys
        index = bin_index(tensordict.get(keys.action), self.bins)                  # [B, M]
        utilities = self._utilities(self.value_network_params,
                                    tensordict.get("observation"))                 # [B, M, bins]
        q = utilities.gather(-1, index.unsqueeze(-1)).squeeze(-1).mean(dim=-1)     # [B]
        with torch.no_grad():
            next_obs = tensordict.get(("next", "observation"))
            next_target = self._utilities(self.target_value_network_params, next_obs)
            if self.double:
                online = self._utilities(self.value_network_params.data, next_obs)
                best = next_target.gather(-1, online.argmax(dim=-1, keepdim=True)).squeeze(-1)
            else:
                best = next_target.max(dim=-1).values                              # [B, M]
            next_value = best.mean(dim=-1, keepdim=True)                           # [B, 1]
            target = self.value_estimator.value_estimate(
                tensordict, next_value=next_value).squeeze(-1)                     # [B]
        tensordict.set(keys.priority, (q.detach() - target).pow(2).unsqueeze(-1))
        loss = distance_loss(q, target, self.loss_function)
        loss = self._reduce_loss(loss, tensordict=tensordict,
                                 weights=self._maybe_get_priority_weight(tensordict))
        return TensorDict(loss=loss)


class DecoupledDQNAgent(DQNAgent):
    """DQN on a per-dimension discretised Box action space (DecQN): ``dqn`` on continuous
    families. ``num_actions`` is the number of action dimensions M."""

    action_kinds: ClassVar[frozenset[str]] = frozenset({"continuous"})

    def _build_network_and_loss(self, body: nn.Module) -> tuple[nn.Module, DecoupledQLoss]:
        """Decoupled heads (M·bins utilities) on ``body`` and their loss, instead of DQN's
        QValueActor and DQNLoss over one categorical action; everything else DQNAgent sets up
        (optimizer, target updates, buffer, n-step transform) is shared."""
        config = self.config
        self.bins = config.action_bins
        self.bin_values = np.linspace(ACTION_LOW, ACTION_HIGH, self.bins, dtype=np.float32)
        dueling = config.dueling or getattr(body, "q_head", "linear") == "dueling"
        qnet = QNetwork(body, DecoupledQHead(body.feature_dim, self.num_actions, self.bins,
                                             dueling=dueling))
        return qnet, DecoupledQLoss(qnet, self.bins, loss_function=config.loss,
                                    double=config.double)

    @classmethod
    def critic_layout(cls, config: DQNConfig, observation_shape: tuple[int, ...],
                      num_actions: int) -> tuple[tuple[int, ...], int]:
        """(input shape of the critic body, outputs of its head): M·bins utilities."""
        return observation_shape, num_actions * config.action_bins

    # -- acting ------------------------------------------------------------------------------

    @torch.no_grad()
    def utilities(self, observation: np.ndarray) -> np.ndarray:
        """Per-dimension utilities U [B, M, bins] of the online network (eval mode)."""
        was_training = self.qnet.training
        self.qnet.eval()
        try:
            return self.qnet(torch.as_tensor(observation, dtype=torch.float32)).numpy()
        finally:
            self.qnet.train(was_training)

    def greedy_actions(self, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension argmax actions [B, M] (bin values) and their joint Q [B]."""
        utilities = self.utilities(observation)
        return (self.bin_values[utilities.argmax(axis=-1)],
                utilities.max(axis=-1).mean(axis=-1))

    def q_values(self, observation: np.ndarray) -> np.ndarray:
        """Q(s, greedy(s)) [B, 1]: the joint value of the greedy action, a one-column Q table
        like the actor-critic agents' (per-dimension values: :meth:`utilities`)."""
        return self.greedy_actions(observation)[1][:, None]

    def explore(self, observation: np.ndarray, epsilon: float) -> np.ndarray:
        """ε-greedy per dimension: float32 actions [B, M] (bin values)."""
        shape = (observation.shape[0], self.num_actions)
        index = self._rng.integers(0, self.bins, size=shape)
        greedy = self._rng.random(shape) >= epsilon
        rows = greedy.any(axis=-1)
        if rows.any():
            with torch.no_grad():
                utilities = self.qnet(torch.as_tensor(observation[rows], dtype=torch.float32))
            best = utilities.argmax(dim=-1).numpy()
            index[rows] = np.where(greedy[rows], best, index[rows])
        return self.bin_values[index]

    def _surrogate(self, observation: torch.Tensor) -> torch.Tensor:
        """The attacker's surrogate Q [N, 1] (``attacks.base.QFunction``): the joint value
        of the greedy action (:meth:`q_values`)."""
        return torch.from_numpy(self.q_values(observation.numpy()))


CONTINUOUS_COUNTERPARTS: dict[type, type] = {DQNAgent: DecoupledDQNAgent}
"""Registered agents whose continuous-action version is another class (``dqn`` → DecQN)."""


def agent_class_for(cls: type, action_kind: str) -> type:
    """The class that acts for registered agent class ``cls`` in ``action_kind`` actions."""
    if action_kind == "continuous":
        return CONTINUOUS_COUNTERPARTS.get(cls, cls)
    return cls
