"""The hook protocol every regularizer implements, and the stack an agent calls.

A regularizer is a class registered in ``REGULARIZERS`` with its config model. It declares the
critics it applies to (``applies_to``, critic ids) and overrides the hooks it needs; the others
are no-ops. An agent holds a :class:`RegularizerStack` of the built regularizers and calls, in
this order:

1. ``modify_body(body)`` — once, before the Q head is built (dropout, layer_norm,
   spectral_norm): structural changes to the critic body;
2. ``optimizer_options()`` — once, when the optimizer is built (weight_decay);
3. per update: ``transform_batch(batch, rng)`` on the sampled replay batch (augmentation),
   then ``loss_term(qnet)`` added to the DQN loss (l2), then the optimizer step;
4. ``on_frames(agent, frames)`` — after each collected chunk and the updates it unlocked
   (reset).

The stack times hooks 3 and 4; their sum is the run's ``cost/regularizer_s``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import torch
from pydantic import BaseModel
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP

from harness.errors import ConfigError
from harness.registry import CRITICS, REGULARIZERS

if TYPE_CHECKING:
    from harness.suite import AgentSpec, ComponentSpec

ALL_CRITICS: frozenset[str] = frozenset({"mlp", "dueling", "ego_attention", "token_attention"})
"""The critics whose bodies are built from torchrl MLPs and Linear layers."""
FLAT_CRITICS: frozenset[str] = frozenset({"mlp", "dueling", "token_attention"})
"""The critics that read flat observation vectors (no presence flags to preserve)."""

# One representative observation shape per kind, to count a critic's Linear layers at config
# time (no env is built then); the count does not depend on the observation size.
_PROBE_SHAPES: dict[str, tuple[int, ...]] = {"flat": (4,), "entities": (3, 4)}
# Seed stream of the regularizers' own draws (augmentation), disjoint from exploration's.
_RNG_STREAM = 0x5EED


class AgentParts(Protocol):
    """What ``on_frames`` may touch: the online network, the loss (holding the online and
    target parameters), the optimizer and the replay buffer."""

    qnet: nn.Module
    loss: Any
    optimizer: torch.optim.Optimizer
    buffer: Any


class Regularizer:
    """Base of every regularizer: the hooks an agent calls, each a no-op here.

    Args:
        config: the validated config model of the registered entry.
    """

    applies_to: ClassVar[frozenset[str]] = frozenset()
    # what training changes, for exact resume (harness/checkpoint.py)
    checkpoint_attrs: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: BaseModel) -> None:
        self.config = config

    @classmethod
    def check_fits(cls, config: BaseModel, critic: ComponentSpec, path: str) -> None:
        """Raise a ConfigError (under ``path``, the entry's params) for params that the critic
        cannot take; called by the suite validator before any env is built."""

    def modify_body(self, body: nn.Module) -> nn.Module:
        """Return the critic body with structural changes (called before the Q head exists)."""
        return body

    def optimizer_options(self) -> dict[str, float]:
        """Options for the optimizer (``{"weight_decay": λ}`` selects decoupled AdamW)."""
        return {}

    def transform_batch(self, batch: TensorDictBase, rng: np.random.Generator) -> TensorDictBase:
        """Return the replay batch the loss sees (keys replaced, never the buffer's storage)."""
        return batch

    def loss_term(self, qnet: nn.Module) -> torch.Tensor | None:
        """A differentiable scalar added to the loss, or None."""
        return None

    def on_frames(self, agent: AgentParts, frames: int) -> None:
        """Called after each collected chunk (``frames`` collected so far) and its updates."""


class RegularizerStack:
    """The regularizers of one agent, called in list order, with their hook time.

    Args:
        regularizers: the built regularizers, in the order of the suite's list.
        seed: seeds the generator passed to ``transform_batch``.
    """

    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("regularizers", "seconds", "_rng")

    def __init__(self, regularizers: Sequence[Regularizer], seed: int) -> None:
        self.regularizers = tuple(regularizers)
        self.seconds = 0.0
        self._rng = np.random.default_rng((seed, _RNG_STREAM))
        self._batch_hooks = tuple(r for r in self.regularizers
                                  if type(r).transform_batch is not Regularizer.transform_batch)
        self._loss_hooks = tuple(r for r in self.regularizers
                                 if type(r).loss_term is not Regularizer.loss_term)
        self._frame_hooks = tuple(r for r in self.regularizers
                                  if type(r).on_frames is not Regularizer.on_frames)

    def __len__(self) -> int:
        return len(self.regularizers)

    def modify_body(self, body: nn.Module) -> nn.Module:
        for regularizer in self.regularizers:
            body = regularizer.modify_body(body)
        return body

    def build_optimizer(self, params: Iterable[torch.Tensor], lr: float) -> torch.optim.Optimizer:
        """Fused Adam, or fused AdamW when a regularizer asks for decoupled weight decay.

        AdamW decays only the tensors with ≥ 2 dimensions (weight matrices, embeddings), not
        biases or LayerNorm gains, matching the coupled ``l2`` term's selection.
        """
        params = list(params)
        decay = sum(r.optimizer_options().get("weight_decay", 0.0) for r in self.regularizers)
        # fused: one kernel for all parameters instead of a per-tensor loop, cheaper per
        # update on CPU; same maths.
        if not decay:
            return torch.optim.Adam(params, lr=lr, fused=True)
        groups = [{"params": [p for p in params if p.ndim >= 2], "weight_decay": decay},
                  {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]
        return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, fused=True)

    def transform_batch(self, batch: TensorDictBase) -> TensorDictBase:
        if not self._batch_hooks:
            return batch
        start = time.perf_counter()
        for regularizer in self._batch_hooks:
            batch = regularizer.transform_batch(batch, self._rng)
        self.seconds += time.perf_counter() - start
        return batch

    def add_loss_terms(self, loss: torch.Tensor, qnet: nn.Module) -> torch.Tensor:
        if not self._loss_hooks:
            return loss
        start = time.perf_counter()
        for regularizer in self._loss_hooks:
            term = regularizer.loss_term(qnet)
            if term is not None:
                loss = loss + term
        self.seconds += time.perf_counter() - start
        return loss

    def on_frames(self, agent: AgentParts, frames: int) -> None:
        if not self._frame_hooks:
            return
        start = time.perf_counter()
        for regularizer in self._frame_hooks:
            regularizer.on_frames(agent, frames)
        self.seconds += time.perf_counter() - start


def build_regularizers(specs: Iterable[ComponentSpec]) -> list[Regularizer]:
    """Build the regularizers of an agent spec from ``REGULARIZERS`` (params already resolved)."""
    built = []
    for spec in specs:
        entry = REGULARIZERS.get(spec.id)
        built.append(entry.cls(entry.config.model_validate(spec.params)))
    return built


def check_regularizers(spec: AgentSpec, path: str) -> None:
    """Reject impossible regularizer lists before any env is built.

    Each regularizer may appear once per agent, must apply to the agent's critic
    (``applies_to``), and its params must fit that critic (``check_fits``).

    Args:
        spec: the resolved agent.
        path: the agent's dotted path, e.g. ``agent[0]``.

    Raises:
        ConfigError: at ``<path>.regularizers[j].id`` or ``<path>.regularizers[j].params.*``.
    """
    seen: dict[str, int] = {}
    for j, regularizer in enumerate(spec.regularizers):
        where = f"{path}.regularizers[{j}]"
        entry = REGULARIZERS.get(regularizer.id, path=f"{where}.id")
        if regularizer.id in seen:
            raise ConfigError(f"{where}.id", regularizer.id,
                              f"each regularizer at most once per agent "
                              f"({path}.regularizers[{seen[regularizer.id]}] is already "
                              f"{regularizer.id!r})")
        seen[regularizer.id] = j
        if spec.critic.id not in entry.cls.applies_to:
            raise ConfigError(f"{where}.id", regularizer.id,
                              f"a regularizer that applies to critic {spec.critic.id!r} "
                              f"({path}.critic.id); {regularizer.id!r} applies to "
                              f"{', '.join(sorted(entry.cls.applies_to))}")
        entry.cls.check_fits(entry.config.model_validate(regularizer.params), spec.critic,
                             f"{where}.params")


def critic_linear_count(critic: ComponentSpec) -> int:
    """Number of ``nn.Linear`` layers in the body of ``critic`` (built on a probe shape, with
    the global torch RNG left untouched)."""
    entry = CRITICS.get(critic.id)
    shape = _PROBE_SHAPES[sorted(entry.cls.observation_kinds)[0]]
    with torch.random.fork_rng():
        body = entry.cls(entry.config.model_validate(critic.params), shape)
    return len(body_linears(body))


def body_linears(body: nn.Module) -> list[nn.Linear]:
    """The body's Linear layers in registration order (for the built-in critics the last one
    produces the features, i.e. it is the Q-network's penultimate layer)."""
    return [m for m in body.modules() if isinstance(m, nn.Linear)]


def insert_in_mlps(body: nn.Module, make: Callable[[nn.Linear], nn.Module],
                   after: tuple[type[nn.Module], ...], name: str) -> nn.Module:
    """Insert ``make(linear)`` after every Linear of every torchrl ``MLP`` in ``body``.

    The new module goes after the Linear and after any directly following modules of the types
    ``after``, so dropout and layer norm compose in torchrl MLP's own order
    (Linear → Dropout → Norm → Activation) whatever their order in the suite.

    Raises:
        ValueError: the body contains no torchrl MLP.
    """
    mlps = [m for m in body.modules() if isinstance(m, MLP)]
    if not mlps:
        raise ValueError(f"{name} inserts layers into a critic's torchrl MLPs; "
                         f"{type(body).__name__} has none")
    for mlp in mlps:
        i = 0
        while i < len(mlp):
            if isinstance(mlp[i], nn.Linear):
                j = i + 1
                while j < len(mlp) and isinstance(mlp[j], after):
                    j += 1
                mlp.insert(j, make(mlp[i]))
                i = j
            i += 1
    return body
