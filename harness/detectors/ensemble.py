"""``ensemble``: K bootstrapped Q heads trained on the agent's TD target; out-of-bag residual.

K small Q heads Q_k(φ(s), ·) read the agent's critic features φ(s) (the output of
``agent.qnet.body``, detached: the heads never change the agent). Each is trained online on the
sampled batches to regress the agent's own TD target

    y = r + γⁿ(1 − terminated)·Q_target(s′, a*),   a* = argmax Q_target(s′) (argmax Q(s′) for a
                                                   double-DQN agent), γⁿ per transition for
                                                   n-step returns (the agent's DQNLoss target),

with squared loss on the transitions of its bootstrap sample only: the transition at storage
slot i belongs to head k's sample when the seeded hash bit m_k(i) is 1 (:func:`bootstrap_mask`,
a fixed Bernoulli(½) per slot and head; Osband et al. 2016's bootstrapped DQN). The score
(``score = "oob"``, the default) is the out-of-bag TD residual

    s = | y − mean_{k: m_k(i) = 0} Q_k(s, a) |,

the error of the heads that never trained on the transition, so a poisoned target cannot have
pulled them towards itself (all heads score a batch without ``"index"``, and a transition in
every head's sample). ``score = "std"`` is the ensemble spread std_k Q_k(s, a) (RIQL logs it,
as the spread of the heads' targets), which equals the std of the heads' residuals y − Q_k(s, a)
because y is the same for every head. It is a function of (s, a) alone: a clean and a poisoned
transition from the same state and action score the same, so it measures how uncertain the
heads are about a state, not whether a transition is consistent, so ``oob`` is the default;
the spread does rise on states the buffer rarely holds (docs/measurements/detection-quality.md,
"Detector defaults").

Cost per sampled batch: a forward of the body on s and of the online and target networks on
s′ for y (computed once for the batch's score and its training; a DQN agent's loss hands over
its own y and φ(s) instead, ``reads_loss_values``, where they are the same values; the
detector is then ``deferrable``: its work on a sampled batch reads the batch and the heads
only, and waits for the monitor's flush), the K heads (one grouped matmul per layer,
:class:`EnsembleMLP`), and on every ``train_every``-th batch one gradient step of the heads.
The bootstrap masks of storage slots come from a table of :func:`bootstrap_mask` over every
slot seen. ``fit`` tops the training up on uniformly drawn
storage batches when the online training saw fewer than ``fit_steps`` × ``fit_batch``
transitions (a hindsight-only use).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

import torch
from pydantic import Field
from tensordict import TensorDictBase
from torch import nn

from harness.detectors.base import FEATURES_KEY, TARGET_KEY, Detector
from harness.detectors.td_history import action_indices, require_discrete_actions
from harness.registry import DETECTORS, ComponentConfig

Widths = Annotated[list[Annotated[int, Field(gt=0, le=4096)]], Field(max_length=4)]

_HASH_MULT = 0x45D9F3B
_MASK32 = 0xFFFFFFFF


class EnsembleMLP(nn.Module):
    """``members`` independent MLPs evaluated together: one batched matmul per layer.

    Input ``[B, in]`` (shared by every member) or ``[M, B, in]`` (one slice per member); output
    ``[M, B, out]``. ReLU between layers, none after the last. Weights and biases are drawn
    U(−1/√fan_in, 1/√fan_in) per member (``nn.Linear``'s default) from ``generator``, so building
    one never touches the global RNG. ``input_mask`` (bool ``[M, in]``) hides inputs from
    members: several models with different inputs then share the same matmuls.
    """

    def __init__(self, members: int, in_dim: int, hidden: Sequence[int], out_dim: int,
                 generator: torch.Generator, input_mask: torch.Tensor | None = None) -> None:
        super().__init__()
        self.members = members
        mask = torch.ones(members, in_dim) if input_mask is None else input_mask.to(torch.float32)
        self.register_buffer("input_mask", mask.unsqueeze(-1), persistent=False)
        dims = [in_dim, *hidden, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(dims):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(
                torch.empty(members, fan_in, fan_out).uniform_(-bound, bound, generator=generator)))
            self.biases.append(nn.Parameter(
                torch.empty(members, 1, fan_out).uniform_(-bound, bound, generator=generator)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.expand(self.members, *x.shape) if x.dim() == 2 else x
        last = len(self.weights) - 1
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(bias, h, weight * self.input_mask if layer == 0 else weight)
            if layer < last:
                h = torch.relu(h)
        return h


def bootstrap_mask(slots: torch.Tensor, members: int, seed: int) -> torch.Tensor:
    """Bool ``[members, B]``: whether storage slot ``slots[b]`` is in member k's bootstrap
    sample, a fixed Bernoulli(½) per (slot, member, seed): the low bit of a 32-bit integer hash
    (two xorshift-multiply rounds) of slot·2654435761 + k·40503 + seed·97."""
    k = torch.arange(members, dtype=torch.int64).unsqueeze(1)
    x = (slots.reshape(1, -1).to(torch.int64) * 2654435761 + k * 40503 + seed * 97) & _MASK32
    for _ in range(2):
        x = (((x >> 16) ^ x) * _HASH_MULT) & _MASK32
    return (((x >> 16) ^ x) & 1).bool()


@torch.no_grad()
def td_target(agent: Any, batch: TensorDictBase) -> torch.Tensor:
    """y ``[B]``: the agent's TD target r + γ^k(1 − terminated)·Q_target(s′, a*), as its DQNLoss
    forms it (γ from the loss's value estimator, k = ``steps_to_next_obs`` when present, a* the
    double- or plain-DQN bootstrap action), in eval mode (the networks' mode is restored), so
    that |y − Q(s, a)| = ``agent.bellman_residuals(batch)``."""
    qnet, loss = agent.qnet, agent.loss
    next_observation = batch.get(("next", "observation")).to(torch.float32)
    was_training = qnet.training
    qnet.eval()
    try:
        with loss.target_value_network_params.to_module(loss.value_network):
            next_target = qnet(next_observation)
        chooser = qnet(next_observation) if loss.double_dqn else next_target
    finally:
        qnet.train(was_training)
    next_value = next_target.gather(-1, chooser.argmax(-1, keepdim=True)).squeeze(-1)
    estimator = loss.value_estimator
    reward = batch.get(("next", "reward")).reshape(-1).to(torch.float32)
    gamma = estimator.gamma.to(torch.float32)
    steps = batch.get(estimator.tensor_keys.steps_to_next_obs, None)
    discount = gamma ** steps.reshape(-1) if steps is not None else gamma.expand_as(reward)
    alive = (~batch.get(("next", "terminated")).reshape(-1)).to(torch.float32)
    return reward + discount * alive * next_value


class EnsembleConfig(ComponentConfig):
    """``ensemble`` parameters.

    Attributes:
        members: K, the number of bootstrapped heads.
        hidden: hidden widths of each head on the critic features ([] = a linear head).
        lr: Adam learning rate of the heads.
        train_every: one gradient step on every k-th sampled batch (1 = all), to bound the
            online cost; ``fit`` makes up the difference before a hindsight scan.
        fit_steps: before a hindsight scan, ``fit`` trains on storage batches of
            ``fit_batch`` until the heads have seen ``fit_steps`` × ``fit_batch``
            transitions in all (online training counts).
        fit_batch: batch size of those storage steps.
        score: ``oob`` (the out-of-bag TD residual) or ``std`` (the std of the heads' Q(s, a)).
        seed: seeds the heads' initial weights, the bootstrap masks and ``fit``'s batches.
    """

    members: Annotated[int, Field(ge=2, le=64)] = 5
    hidden: Widths = [32]
    lr: Annotated[float, Field(gt=0.0, le=1.0)] = 1e-3
    train_every: Annotated[int, Field(ge=1, le=64)] = 4
    fit_steps: Annotated[int, Field(ge=0)] = 2500
    fit_batch: Annotated[int, Field(ge=1, le=65_536)] = 128
    score: Literal["oob", "std"] = "oob"
    seed: Annotated[int, Field(ge=0)] = 0


@DETECTORS.register("ensemble", config=EnsembleConfig)
class EnsembleDetector(Detector):
    """Out-of-bag TD residual of K bootstrapped Q heads on the critic's features (or their std)."""

    needs_q_values: ClassVar[bool] = True
    reads_loss_values: ClassVar[bool] = True
    action_kinds: ClassVar[frozenset[str]] = frozenset({"discrete"})
    checkpoint_attrs: ClassVar[tuple[str, ...]] = (
        "heads", "optimizer", "steps", "trained_rows", "_sampled", "_generator")

    def __init__(self, config: EnsembleConfig, agent: Any) -> None:
        super().__init__(config, agent)
        require_discrete_actions(agent, "ensemble")
        generator = torch.Generator().manual_seed(config.seed)
        feature_dim = int(agent.qnet.body.feature_dim)
        self.heads = EnsembleMLP(config.members, feature_dim, config.hidden, agent.num_actions,
                                 generator)
        self.optimizer = torch.optim.Adam(self.heads.parameters(), lr=config.lr, fused=True)
        self.steps = 0
        self.trained_rows = 0
        self._sampled = 0
        self._generator = generator
        self._cached_index: torch.Tensor | None = None
        self._cached: tuple[torch.Tensor, torch.Tensor] | None = None
        self._cached_at: int | None = None
        self._mask_table = bootstrap_mask(torch.arange(0), config.members, config.seed)
        # where the agent's loss hands over y and φ(s) of each sampled batch, its work on the
        # batch reads the batch and the heads only, never the networks of the moment
        hands_over = getattr(agent, "hands_over_loss_values", None)
        self.deferrable = bool(hands_over is not None and hands_over())

    @torch.no_grad()
    def features(self, batch: TensorDictBase) -> torch.Tensor:
        """φ(s) ``[B, F]``: the agent's critic body on the observations, in eval mode."""
        body = self.agent.qnet.body
        was_training = body.training
        body.eval()
        try:
            return body(batch.get("observation").to(torch.float32))
        finally:
            body.train(was_training)

    def _features_and_target(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """(φ(s), y) of ``batch``: the agent's loss's own when it set them on a sampled batch
        (:data:`FEATURES_KEY`, :data:`TARGET_KEY`). The monitor scores a sampled batch and
        then calls ``observe_sample`` on it with the networks unchanged, so the pair computed
        for the score is kept for the training step (recognised by its ``"index"`` tensor,
        which the label-free views of one batch share, and by the agent's update count)."""
        features, target = batch.get(FEATURES_KEY, None), batch.get(TARGET_KEY, None)
        if features is not None and target is not None:
            return features, target
        index = batch.get("index", None)
        updates = getattr(self.agent, "updates_done", None)
        if index is not None and index is self._cached_index and updates == self._cached_at:
            return self._cached
        pair = (self.features(batch), td_target(self.agent, batch))
        self._cached_index, self._cached, self._cached_at = index, pair, updates
        return pair

    def _masks(self, slots: torch.Tensor) -> torch.Tensor:
        """:func:`bootstrap_mask` of ``slots`` ``[K, B]``, read from a table of every slot up
        to the highest seen (grown by doubling)."""
        top = int(slots.max()) + 1 if slots.numel() else 0
        if top > self._mask_table.shape[1]:
            size = max(top, 2 * self._mask_table.shape[1], 1024)
            self._mask_table = bootstrap_mask(torch.arange(size), self.config.members,
                                              self.config.seed)
        return self._mask_table[:, slots]

    def _head_values(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q_k(s, a) ``[K, B]`` of the logged actions ``[B]``."""
        q = self.heads(features)
        return q.gather(-1, actions.reshape(1, -1, 1).expand(q.shape[0], -1, 1)).squeeze(-1)

    def train_step(self, batch: TensorDictBase, slots: torch.Tensor) -> float:
        """One Adam step of every head on its bootstrap share of ``batch``; the loss value."""
        features, target = self._features_and_target(batch)
        return self.train_on(features, target, action_indices(batch), slots)

    def train_on(self, features: torch.Tensor, target: torch.Tensor, actions: torch.Tensor,
                 slots: torch.Tensor) -> float:
        """One Adam step on prepared rows: φ(s) ``[B, F]``, y, a and storage slots ``[B]``."""
        mask = self._masks(slots).to(torch.float32)
        taken = self._head_values(features, actions)
        loss = (mask * (taken - target.unsqueeze(0)) ** 2).sum() / mask.sum().clamp_min(1.0)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.steps += 1
        self.trained_rows += int(slots.shape[0])
        return float(loss.detach())

    def observe_sample(self, batch: TensorDictBase) -> None:
        self._sampled += 1
        if self._sampled % self.config.train_every == 0:
            self.train_step(batch, batch.get("index").reshape(-1))
        self._cached_index = self._cached = None

    def fit(self, storage: Any, size: int) -> None:
        while size and self.trained_rows < self.config.fit_steps * self.config.fit_batch:
            slots = torch.randint(0, size, (self.config.fit_batch,), generator=self._generator)
            self.train_step(storage[slots], slots)

    def _score(self, batch: TensorDictBase) -> torch.Tensor:
        actions = action_indices(batch)
        if self.config.score == "std":
            features = batch.get(FEATURES_KEY, None)
            features = self.features(batch) if features is None else features
            return self._scores_of(features, None, actions, None)
        features, target = self._features_and_target(batch)
        index = batch.get("index", None)
        return self._scores_of(features, target, actions,
                               None if index is None else index.reshape(-1))

    @torch.no_grad()
    def _scores_of(self, features: torch.Tensor, target: torch.Tensor | None,
                   actions: torch.Tensor, slots: torch.Tensor | None) -> torch.Tensor:
        """Scores ``[B]`` of prepared rows: φ(s), y (unused by ``std``), a and the storage
        slots (None: every head scores)."""
        values = self._head_values(features, actions)
        if self.config.score == "std":
            return values.std(dim=0)
        if slots is None:
            out_of_bag = torch.ones_like(values)
        else:
            out_of_bag = (~self._masks(slots)).to(values.dtype)
        # a transition in every head's sample is scored by all heads
        out_of_bag = torch.where(out_of_bag.sum(0, keepdim=True) > 0, out_of_bag, 1.0)
        prediction = (out_of_bag * values).sum(0) / out_of_bag.sum(0)
        return (target - prediction).abs()

    def score_deferred(self, samples: list[tuple[TensorDictBase, torch.Tensor]]
                       ) -> list[torch.Tensor]:
        """``Detector.score_deferred``, for a deferrable ensemble: every batch must carry the
        loss's y and φ(s), since after the updates the networks no longer give them."""
        for batch, _ in samples:
            if TARGET_KEY not in batch.keys() or FEATURES_KEY not in batch.keys():
                raise RuntimeError(
                    "a deferred ensemble reads the loss's y and φ(s) of each sampled batch "
                    f"({TARGET_KEY!r}, {FEATURES_KEY!r}); this batch has neither")
        return super().score_deferred(samples)
