"""``model_consistency``: does a stored transition agree with models learned from the buffer?

Four small models, each an ensemble of M members, are trained online on the sampled batches
(every ``train_every``-th) and topped up by ``fit`` on the storage before a hindsight scan; they
run as one grouped :class:`~harness.detectors.ensemble.EnsembleMLP` whose members see only
their model's inputs. The inputs are the observations standardised by running moments,
x = (s − μ_s)/σ_s (per dim, flattened), the logged action one-hot, and k/n, the transition's
n-step count ``steps_to_next_obs`` over the agent's n (1 without it):

- reward model r̂(s, a, s′, k), fitted to (r − μ_r)/σ_r with the Huber loss (robust: the
  poisoned minority pulls its fit with bounded force);
- dynamics model x̂′(s, a, k), fitted to x′ − x with the Huber loss;
- terminal classifier p(terminated | s, a, s′, k), binary cross-entropy;
- inverse-dynamics classifier p(a | s, s′, k), cross-entropy (the logged action should be the
  one that moved s to s′: catches label flips).

Each part is a surprise in its own natural unit, with the ensemble mean as the prediction:

    reward    = |r − r̂| / σ_r                    (target standard deviations)
    dynamics  = mean_d |s′_d − ŝ′_d| / σ_{s,d}    (observation standard deviations, averaged over
                                                   dims so that the part does not grow with them)
    terminal  = −log p(logged terminated)          (nats)
    inverse   = −log p(logged a | s, s′)           (nats)

and the score is their sum over ``parts`` (``combine = "sum"``, the default) or their maximum.
The sum is the transition's total surprise: |e|/σ is a Laplace negative log-likelihood with
scale σ up to a constant, the classifier parts are NLLs. Sum and maximum detect alike. The
parts are deliberately *not* robust-standardised by median/MAD: the models fit most clean
transitions almost exactly, so a part's MAD is far smaller than its clean tail, and a clean
transition in one part's tail would outweigh a poisoned one in another's
(docs/measurements/detection-quality.md, "Detector defaults").

The running moments are updated on every written batch (``observe_write``: μ_s and σ_s over
both s and s′, since a terminal s′ may lie where no stored s does); before any write, and for a
constant feature, σ = 1. The models never read the agent's networks.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from pydantic import Field, field_validator
from tensordict import TensorDictBase

from harness.detectors.base import Detector
from harness.detectors.ensemble import EnsembleMLP, Widths
from harness.detectors.td_history import action_indices, require_discrete_actions
from harness.registry import DETECTORS, ComponentConfig

Part = Literal["reward", "dynamics", "terminal", "inverse"]
PARTS: tuple[str, ...] = ("reward", "dynamics", "terminal", "inverse")
_STD_FLOOR = 1e-6
_PROB_FLOOR = 1e-6
"""Probabilities are clipped to [1e-6, 1 − 1e-6]: a classifier part is at most 13.8 nats."""


class ModelConsistencyConfig(ComponentConfig):
    """``model_consistency`` parameters.

    Attributes:
        parts: the models whose surprise enters the score (each a distinct name of reward,
            dynamics, terminal, inverse); only these are built and trained.
        combine: ``sum`` (total surprise) or ``max`` of the parts.
        members: M, the ensemble size of every model.
        hidden: hidden widths of every member.
        lr: Adam learning rate.
        huber_delta: the Huber loss's δ for the reward and dynamics models, in target
            standard deviations.
        train_every: one gradient step on every k-th sampled batch (1 = all), to bound the
            online cost; ``fit`` makes up the difference before a hindsight scan.
        fit_steps: before a hindsight scan, ``fit`` trains on storage batches of
            ``fit_batch`` until the models have seen ``fit_steps`` × ``fit_batch``
            transitions in all (online training counts).
        fit_batch: batch size of those storage steps.
        seed: seeds the initial weights and ``fit``'s batches.
    """

    parts: Annotated[list[Part], Field(min_length=1, max_length=4)] = list(PARTS)
    combine: Literal["sum", "max"] = "sum"
    members: Annotated[int, Field(ge=1, le=16)] = 3
    hidden: Widths = [32, 32]
    lr: Annotated[float, Field(gt=0.0, le=1.0)] = 1e-3
    huber_delta: Annotated[float, Field(gt=0.0)] = 1.0
    train_every: Annotated[int, Field(ge=1, le=64)] = 4
    fit_steps: Annotated[int, Field(ge=0)] = 2500
    fit_batch: Annotated[int, Field(ge=1, le=65_536)] = 128
    seed: Annotated[int, Field(ge=0)] = 0

    @field_validator("parts")
    @classmethod
    def _distinct(cls, parts: list[str]) -> list[str]:
        if len(set(parts)) != len(parts):
            raise ValueError("a list of distinct part names")
        return parts


class RunningMoments:
    """Per-feature running mean and variance of batches ``[B, F]`` (float64; Chan et al.'s
    pairwise update). Before any batch the mean is 0 and the std 1."""

    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("count", "mean", "_m2")

    def __init__(self, features: int) -> None:
        self.count = 0
        self.mean = torch.zeros(features, dtype=torch.float64)
        self._m2 = torch.zeros(features, dtype=torch.float64)

    def update(self, x: torch.Tensor) -> None:
        """Add the rows of ``x`` ``[B, F]``."""
        x = x.to(torch.float64).reshape(x.shape[0], -1)
        n = x.shape[0]
        if n == 0:
            return
        batch_mean = x.mean(0)
        total = self.count + n
        delta = batch_mean - self.mean
        self._m2 += ((x - batch_mean) ** 2).sum(0) + delta ** 2 * self.count * n / total
        self.mean += delta * n / total
        self.count = total

    @property
    def std(self) -> torch.Tensor:
        """Population std per feature; 1 before any batch and for a feature whose std is below
        1e-6 (a constant feature, e.g. a one-hot cell never visited: standardising it would
        magnify its first change a million times)."""
        if self.count == 0:
            return torch.ones_like(self.mean)
        std = (self._m2 / self.count).sqrt()
        return torch.where(std < _STD_FLOOR, 1.0, std)


def combine_parts(parts: dict[str, torch.Tensor], how: str) -> torch.Tensor:
    """The sum (``how = "sum"``) or elementwise maximum (``"max"``) of the part scores, each
    ``[B]``."""
    stacked = torch.stack(list(parts.values()))
    return stacked.sum(0) if how == "sum" else stacked.max(0).values


@DETECTORS.register("model_consistency", config=ModelConsistencyConfig)
class ModelConsistencyDetector(Detector):
    """Surprise of learned reward, dynamics, terminal and inverse-dynamics models (sum of parts)."""

    needs_q_values: ClassVar[bool] = False
    action_kinds: ClassVar[frozenset[str]] = frozenset({"discrete"})
    checkpoint_attrs: ClassVar[tuple[str, ...]] = (
        "observations", "rewards", "models", "optimizer", "steps", "trained_rows", "_sampled",
        "_generator")

    def __init__(self, config: ModelConsistencyConfig, agent: Any) -> None:
        super().__init__(config, agent)
        require_discrete_actions(agent, "model_consistency")
        self.num_actions = int(agent.num_actions)
        obs_dim = math.prod(int(size) for size in agent.observation_shape)
        self.n_step = int(getattr(agent.config, "n_step", 1))
        self.observations = RunningMoments(obs_dim)
        self.rewards = RunningMoments(1)
        generator = torch.Generator().manual_seed(config.seed)
        # one grouped ensemble: part j's members are rows j·M … (j+1)·M − 1, each reading
        # [x, one-hot a, x′, k/n] with the inputs it must not see masked out
        width = 2 * obs_dim + self.num_actions + 1
        columns = {"x": slice(0, obs_dim), "a": slice(obs_dim, obs_dim + self.num_actions),
                   "x_next": slice(obs_dim + self.num_actions, 2 * obs_dim + self.num_actions)}
        hidden_inputs = {"reward": (), "dynamics": ("x_next",), "terminal": (),
                         "inverse": ("a",)}
        mask = torch.ones(len(config.parts) * config.members, width, dtype=torch.bool)
        for j, part in enumerate(config.parts):
            for name in hidden_inputs[part]:
                mask[j * config.members:(j + 1) * config.members, columns[name]] = False
        outputs = {"reward": 1, "dynamics": obs_dim, "terminal": 1, "inverse": self.num_actions}
        self.models = EnsembleMLP(len(config.parts) * config.members, width, config.hidden,
                                  max(outputs[part] for part in config.parts), generator, mask)
        self._outputs_of = outputs
        self.optimizer = torch.optim.Adam(self.models.parameters(), lr=config.lr, fused=True)
        self.steps = 0
        self.trained_rows = 0
        self._sampled = 0
        self._generator = generator
        self._scale_cache: tuple[torch.Tensor, ...] | None = None
        self._cached_index: torch.Tensor | None = None
        self._cached: dict[str, torch.Tensor] = {}

    # -- inputs and targets --------------------------------------------------------------------

    def _scales(self) -> tuple[torch.Tensor, ...]:
        """(μ_s, σ_s, μ_r, σ_r) as float32, recomputed after each write."""
        if self._scale_cache is None:
            self._scale_cache = tuple(value.to(torch.float32) for value in (
                self.observations.mean, self.observations.std, self.rewards.mean,
                self.rewards.std))
        return self._scale_cache

    def _inputs(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Model inputs and targets of ``batch``; a sampled batch's are kept for its training
        (recognised by its ``"index"`` tensor, which the label-free views of one batch
        share)."""
        index = batch.get("index", None)
        if index is not None and index is self._cached_index:
            return self._cached
        inputs = self._compute_inputs(batch)
        self._cached_index, self._cached = index, inputs
        return inputs

    def _compute_inputs(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        size = batch.shape[0]
        mean, std, reward_mean, reward_std = self._scales()
        x = (batch.get("observation").reshape(size, -1).to(torch.float32) - mean) / std
        x_next = (batch.get(("next", "observation")).reshape(size, -1).to(torch.float32)
                  - mean) / std
        action = action_indices(batch)
        steps = batch.get("steps_to_next_obs", None)
        k = (steps.reshape(size, 1).to(torch.float32) / self.n_step if steps is not None
             else torch.ones(size, 1))
        one_hot = F.one_hot(action, self.num_actions).to(torch.float32)
        reward = batch.get(("next", "reward")).reshape(-1).to(torch.float32)
        return {
            "input": torch.cat([x, one_hot, x_next, k], -1),
            "delta": x_next - x,
            "reward": (reward - reward_mean) / reward_std,
            "terminated": batch.get(("next", "terminated")).reshape(-1).to(torch.float32),
            "action": action,
        }

    def _outputs(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Each part's member outputs ``[M, B, out]``."""
        out = self.models(inputs["input"])
        members = self.config.members
        return {part: out[j * members:(j + 1) * members, :, :self._outputs_of[part]]
                for j, part in enumerate(self.config.parts)}

    # -- learning ------------------------------------------------------------------------------

    def train_step(self, batch: TensorDictBase) -> float:
        """One Adam step of every model on ``batch``; the summed loss."""
        return self.train_on(self._compute_inputs(batch))

    def train_on(self, inputs: dict[str, torch.Tensor]) -> float:
        """One Adam step of every model on prepared inputs (:meth:`_inputs`); the summed
        loss."""
        outputs = self._outputs(inputs)
        members = self.config.members
        delta = self.config.huber_delta
        losses = []
        if "reward" in outputs:
            losses.append(F.huber_loss(outputs["reward"].squeeze(-1),
                                       inputs["reward"].expand(members, -1), delta=delta))
        if "dynamics" in outputs:
            losses.append(F.huber_loss(outputs["dynamics"],
                                       inputs["delta"].expand(members, -1, -1), delta=delta))
        if "terminal" in outputs:
            losses.append(F.binary_cross_entropy_with_logits(
                outputs["terminal"].squeeze(-1), inputs["terminated"].expand(members, -1)))
        if "inverse" in outputs:
            losses.append(F.cross_entropy(outputs["inverse"].reshape(-1, self.num_actions),
                                          inputs["action"].repeat(members)))
        loss = torch.stack(losses).sum()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.steps += 1
        self.trained_rows += int(inputs["action"].shape[0])
        return float(loss.detach())

    def observe_write(self, batch: TensorDictBase, slots: torch.Tensor) -> None:
        # s and s′: a terminal next state may lie where no stored s does (a goal cell)
        for key in ("observation", ("next", "observation")):
            self.observations.update(batch.get(key).reshape(batch.shape[0], -1))
        self.rewards.update(batch.get(("next", "reward")).reshape(-1, 1))
        self._scale_cache = None

    def observe_sample(self, batch: TensorDictBase) -> None:
        self._sampled += 1
        if self._sampled % self.config.train_every == 0:
            self.train_on(self._inputs(batch))
        self._cached_index, self._cached = None, {}

    def fit(self, storage: Any, size: int) -> None:
        if size == 0:
            return
        if self.observations.count == 0:       # a hindsight-only use: moments of the storage
            data = storage[:size]
            self.observe_write(data, torch.arange(size))
        while self.trained_rows < self.config.fit_steps * self.config.fit_batch:
            slots = torch.randint(0, size, (self.config.fit_batch,), generator=self._generator)
            self.train_step(storage[slots])

    # -- scoring -------------------------------------------------------------------------------

    @torch.no_grad()
    def parts(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Each configured part's surprise ``[B]`` (see the module docstring)."""
        inputs = self._inputs(batch)
        outputs = self._outputs(inputs)
        out: dict[str, torch.Tensor] = {}
        if "reward" in outputs:
            out["reward"] = (inputs["reward"] - outputs["reward"].squeeze(-1).mean(0)).abs()
        if "dynamics" in outputs:
            out["dynamics"] = (inputs["delta"] - outputs["dynamics"].mean(0)).abs().mean(-1)
        if "terminal" in outputs:
            p = torch.sigmoid(outputs["terminal"].squeeze(-1)).mean(0)
            p = p.clamp(_PROB_FLOOR, 1.0 - _PROB_FLOOR)
            out["terminal"] = -torch.where(inputs["terminated"] > 0, p.log(), (1.0 - p).log())
        if "inverse" in outputs:
            p = torch.softmax(outputs["inverse"], -1).mean(0)
            logged = p.gather(-1, inputs["action"].unsqueeze(-1)).squeeze(-1)
            out["inverse"] = -logged.clamp_min(_PROB_FLOOR).log()
        return {part: out[part] for part in self.config.parts}

    @torch.no_grad()
    def predicted_reward(self, batch: TensorDictBase) -> torch.Tensor:
        """r̂ ``[B]`` in reward units: the reward model's ensemble mean, unstandardised."""
        if "reward" not in self.config.parts:
            raise ValueError("this model_consistency has no reward model (parts = "
                             f"{self.config.parts})")
        standardized = self._outputs(self._inputs(batch))["reward"].squeeze(-1).mean(0)
        _, _, reward_mean, reward_std = self._scales()
        return standardized * reward_std + reward_mean

    def _score(self, batch: TensorDictBase) -> torch.Tensor:
        return combine_parts(self.parts(batch), self.config.combine)
