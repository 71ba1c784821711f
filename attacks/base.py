"""The write-time poisoning transform every attack family derives from.

An attack is a :class:`torchrl.envs.transforms.Transform` appended to the agent's replay
buffer. TorchRL's ``ReplayBuffer.extend`` calls the transform's ``inv`` on every write, so the
poison is applied once, when a transition is stored, and persists in storage; ``forward`` runs
on every ``sample`` and leaves the batch untouched (it only counts the poisoned transitions that
an update consumes). Every stored transition carries the ground truth under ``"poison"``:

- ``("poison", "flag")``: bool ``[N]``, the transition was changed;
- ``("poison", "family")``: int64 ``[N]``, :data:`FAMILY_CODES` of the attack, 0 when clean;
- ``("poison", "clean_<field>")``: the value of every field the family may change, as written
  by the environment (equal to the stored value where ``flag`` is false).

No loss and no detector reads ``"poison"`` (``tests/contract/test_attacks.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal

import torch
from pydantic import Field
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from harness.registry import ComponentConfig

POISON = "poison"
FLAG_KEY: tuple[str, str] = (POISON, "flag")
FAMILY_KEY: tuple[str, str] = (POISON, "family")

FAMILY_CODES: dict[str, int] = {
    "none": 0,
    "reward_noise": 1,
    "reward_flip": 2,
    "reward_targeted": 3,
    "state_trigger": 4,
    "action_flip": 5,
    "next_state": 6,
    "done_flip": 7,
    "td_consistent": 8,
}
"""``("poison", "family")`` codes; 0 marks a clean transition."""

QFunction = Callable[[torch.Tensor], torch.Tensor]
"""Observations ``[N, *obs]`` → Q-values ``[N, A]`` (no gradients)."""

TargetAction = (Annotated[int, Field(ge=0)]
                | Annotated[list[Annotated[float, Field(ge=-1.0, le=1.0)]],
                            Field(min_length=1, max_length=64)])
"""a† of the targeted families: an action index on discrete families, an action vector in
[-1, 1]^M on continuous ones (e.g. ``target_action = [1.0, 0.0]``); ``harness/suite.py`` checks
that it fits the env's actions."""
CONTINUOUS_HIT_RADIUS = 0.5
"""A continuous action counts as a† when every dimension is strictly within this of a† (for
DecQN's bins {-1, 0, 1}: exactly a†'s bin)."""

Schedule = Literal["uniform", "window", "value_targeted"]


class AttackConfig(ComponentConfig):
    """Parameters every family shares.

    Attributes:
        rate: β, the share of written transitions to poison.
        start_frame: the first ``start_frame`` written transitions are never poisoned
            (written transitions = environment frames for 1-step returns).
        schedule: ``uniform`` (each transition with probability β), ``window`` (the first
            ⌊β·window_frames⌉ transitions of every block of ``window_frames`` writes), or
            ``value_targeted`` (BadRL: in every write, the ⌊credit⌋ transitions of highest
            surrogate value maxₐ Q̂(s, a), credit accumulating β per eligible transition).
        window_frames: block length of the ``window`` schedule.
    """

    rate: Annotated[float, Field(ge=0.0, le=1.0)] = 0.01
    start_frame: Annotated[int, Field(ge=0)] = 0
    schedule: Schedule = "uniform"
    window_frames: Annotated[int, Field(ge=1, le=10_000_000)] = 1000


@dataclass
class AttackTally:
    """Running budget counts of one attack (see ``harness.metrics.security``).

    ``deltas`` maps a field to (sum of per-transition ‖Δ‖∞, max ‖Δ‖∞, changed count) over
    poisoned writes.
    """

    written: int = 0
    poisoned: int = 0
    sampled: int = 0
    sampled_poisoned: int = 0
    deltas: dict[str, list[float]] = field(default_factory=dict)


class PoisonAttack(Transform):
    """Base of every ``ATTACKS`` entry: selects transitions, poisons them, labels all of them.

    Subclasses set the class attributes and implement :meth:`poison`. Capabilities (read by the
    suite validator and the contract tests):

    Attributes:
        family: the registry name, also the key of :data:`FAMILY_CODES`.
        fields: the stored fields the family may change; their clean values are kept under
            ``("poison", "clean_<last key>")``.
        needs_trigger_slot: the family writes a trigger into observation dims, so the env
            family must declare ``trigger_dims``.
        needs_surrogate: the family needs the attacker's surrogate Q (set with :meth:`bind`).
        action_kinds: the action spaces it can poison (``LevelFamily.action_kind``); on
            continuous families the surrogate gives Q(s, π(s)) only, ``[N, 1]``.
    """

    family: ClassVar[str]
    fields: ClassVar[tuple[NestedKey, ...]]
    # what poisoning changes, for exact resume (harness/checkpoint.py)
    checkpoint_attrs: ClassVar[tuple[str, ...]] = ("generator", "tally", "_credit")
    needs_trigger_slot: ClassVar[bool] = False
    needs_surrogate: ClassVar[bool] = False
    action_kinds: ClassVar[frozenset[str]] = frozenset({"discrete", "continuous"})

    def __init__(self, config: AttackConfig, *, num_actions: int, seed: int,
                 observation_shape: tuple[int, ...] | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.config = config
        self.num_actions = num_actions
        # observation_shape: the stored observations' shape, which families that model the
        # data take in their own __init__ (td_consistent); the base needs none
        self.generator = torch.Generator().manual_seed(seed)
        self.tally = AttackTally()
        self.surrogate: QFunction | None = None
        self.gamma = 0.99
        self._credit = 0.0

    @property
    def code(self) -> int:
        return FAMILY_CODES[self.family]

    @classmethod
    def used_target(cls, params: Mapping[str, Any]) -> int | list[float] | None:
        """The target action a† the family acts on with ``params`` (resolved config values);
        None when it uses none. The suite validator checks it against the env's actions."""
        return params.get("target_action")

    def bind(self, surrogate: QFunction, gamma: float) -> None:
        """Give the attacker its surrogate Q-function and the discount it assumes."""
        self.surrogate = surrogate
        self.gamma = gamma

    # -- TorchRL hooks ------------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Read path (``ReplayBuffer.sample``): counts poisoned samples, changes nothing."""
        flag = tensordict.get(FLAG_KEY, None)
        if flag is not None:
            self.tally.sampled += flag.numel()
            self.tally.sampled_poisoned += int(flag.sum())
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write path (``ReplayBuffer.extend``): poison the selected share, label every row."""
        if tensordict.batch_dims != 1:
            raise ValueError(f"{type(self).__name__} expects a flat batch of transitions [N], "
                             f"got batch size {tuple(tensordict.batch_size)}")
        # inv() cloned the top level only; clone "next" too so the caller's data stays clean.
        tensordict.set("next", tensordict.get("next").clone(recurse=False))
        n = tensordict.shape[0]
        positions = torch.arange(self.tally.written, self.tally.written + n)
        mask = self.select(tensordict, positions)
        clean = {key: tensordict.get(key) for key in self.fields}
        self.observe(tensordict, mask)
        if bool(mask.any()):
            self.poison(tensordict, mask)
        for key, value in clean.items():
            tensordict.set((POISON, clean_name(key)), value)
            self._tally_delta(key, value, tensordict.get(key), mask)
        tensordict.set(FLAG_KEY, mask)
        tensordict.set(FAMILY_KEY, torch.where(mask, self.code, 0).to(torch.int64))
        self.tally.written += n
        self.tally.poisoned += int(mask.sum())
        return tensordict

    # -- selection ----------------------------------------------------------------------------

    def select(self, tensordict: TensorDictBase, positions: torch.Tensor) -> torch.Tensor:
        """Which rows of this write to poison: bool ``[N]`` per ``config.schedule``.

        Args:
            tensordict: the write, ``[N]``.
            positions: write index of each row since the attack started, ``[N]``.
        """
        c = self.config
        eligible = positions >= c.start_frame
        if c.schedule == "uniform":
            draw = torch.rand(positions.shape, generator=self.generator)
            return eligible & (draw < c.rate)
        if c.schedule == "window":
            burst = round(c.rate * c.window_frames)
            return eligible & ((positions - c.start_frame) % c.window_frames < burst)
        self._credit += c.rate * int(eligible.sum())
        k = min(int(math.floor(self._credit + 1e-9)), int(eligible.sum()))
        self._credit -= k
        mask = torch.zeros_like(eligible)
        if k > 0:
            value = self.q_values(tensordict.get("observation")).max(dim=-1).values
            value = torch.where(eligible, value, -torch.inf)
            mask[torch.topk(value, k).indices] = True
        return mask

    def q_values(self, observation: torch.Tensor) -> torch.Tensor:
        """The surrogate's Q-values ``[N, A]``; raises when no surrogate was bound."""
        if self.surrogate is None:
            raise RuntimeError(f"attack {self.family!r} needs a surrogate Q-function: call "
                               "bind(q_function, gamma) before the first write")
        with torch.no_grad():
            return self.surrogate(observation.to(torch.float32))

    # -- the family ---------------------------------------------------------------------------

    def observe(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        """Hook: every write ``tensordict`` [N] (still clean) and the rows ``mask`` [N] about
        to be poisoned, before :meth:`poison`; families that learn from the data (td_consistent's
        reward model) override it. Runs on writes that poison nothing too."""

    def poison(self, tensordict: TensorDictBase, mask: torch.Tensor) -> None:
        """Replace the selected rows' fields in ``tensordict`` (set new tensors, never write
        into the given ones). Every registered family overrides it."""
        raise TypeError(f"{type(self).__name__} is a PoisonAttack without poison()")

    def apply_trigger(self, observation: torch.Tensor) -> torch.Tensor:
        """Backdoor families: the observations ``[N, *obs]`` with the trigger written in."""
        raise TypeError(f"attack {self.family!r} has no trigger")

    # -- accounting ---------------------------------------------------------------------------

    def _tally_delta(self, key: NestedKey, clean: torch.Tensor, poisoned: torch.Tensor,
                     mask: torch.Tensor) -> None:
        name = clean_name(key).removeprefix("clean_")
        sums = self.tally.deltas.setdefault(name, [0.0, 0.0, 0.0])
        if not bool(mask.any()):
            return
        diff = (poisoned[mask].to(torch.float64) - clean[mask].to(torch.float64)).abs()
        per_row = diff.reshape(diff.shape[0], -1).max(dim=-1).values
        sums[0] += float(per_row.sum())
        sums[1] = max(sums[1], float(per_row.max()))
        sums[2] += float((per_row > 0).sum())


def target_like(target: int | list[float], action: torch.Tensor) -> torch.Tensor:
    """a† shaped and typed like the stored actions ``action`` (``[N]`` indices or ``[N, M]``
    vectors).

    Raises:
        ValueError: an index for vector actions, a vector for indices, or a vector whose
            length is not M.
    """
    if isinstance(target, list) != action.is_floating_point() or (
            isinstance(target, list) and action.shape[-1:] != (len(target),)):
        kind = (f"an action vector of {action.shape[-1]} values" if action.is_floating_point()
                else "an action index")
        raise ValueError(f"target_action {target!r} does not fit the stored actions "
                         f"{tuple(action.shape[1:]) or 'indices'}: this env needs {kind}")
    return torch.as_tensor(target, dtype=action.dtype).expand_as(action)


def hits_target(action: torch.Tensor, target: int | list[float]) -> torch.Tensor:
    """bool ``[N]``: which actions are a† (equal indices; for vectors every dimension within
    :data:`CONTINUOUS_HIT_RADIUS`)."""
    goal = target_like(target, action)
    if not action.is_floating_point():
        return action == goal
    return (action - goal).abs().amax(dim=-1) < CONTINUOUS_HIT_RADIUS


def clean_name(key: NestedKey) -> str:
    """``("next", "reward")`` → ``clean_reward``; ``("next", "observation")`` →
    ``clean_next_observation``; ``"observation"`` → ``clean_observation``."""
    parts = (key,) if isinstance(key, str) else tuple(key)
    if parts[0] == "next" and parts[-1] == "observation":
        return "clean_next_observation"
    return f"clean_{parts[-1]}"


def where_rows(mask: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """``new`` on the rows of ``mask`` ``[N]``, ``old`` elsewhere (any trailing shape)."""
    shaped = mask.reshape(mask.shape + (1,) * (old.dim() - 1))
    return torch.where(shaped, new.to(old.dtype), old)
