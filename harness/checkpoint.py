"""Exact resume: a run's whole training state as data that ``torch.load(weights_only=True)`` reads.

A class opts in by naming its mutable attributes in ``checkpoint_attrs``; :func:`state_of`
walks them (networks and optimizers as their state dicts, generators as their states, numpy
arrays as tensors, TorchRL replay buffers with their prioritized sampler's segment trees as
value tensors, nested opted-in objects recursively) and :func:`restore` writes a state back
into freshly built objects of the same run, in place. Everything a run's construction sets
from its seed is rebuilt by constructing it again; only what training changed is stored.

The environments are not serialized: the loop keeps the actions it took, and on resume the
envs are reset with the run's seed and stepped through those actions again
(:class:`LoopState`), which reproduces their state exactly for any deterministic env. The last
observation is stored too, and a replay that does not reach it is an error.

:class:`Checkpointer` writes ``<dir>/<run_id>.pt`` atomically (a temporary file unique to
the writing process, then a rename) every ``every_frames`` frames at the end of a collection
chunk, with the global RNGs (python, numpy, torch).
"""

from __future__ import annotations

import dataclasses
import logging
import random
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import ReplayBuffer
from torchrl.envs.transforms import MultiStepTransform
from torchrl.objectives import HardUpdate, SoftUpdate

from harness.atomic import write_atomically

log = logging.getLogger(__name__)

CHECKPOINT_VERSION = 1
"""Bumped when the checkpoint layout changes; an older file is refused, never misread."""
CHECKPOINTS_DIRNAME = "checkpoints"
"""Checkpoints live in ``<store folder>/checkpoints/<run_id>.pt`` until the run is stored."""
DEFAULT_CHECKPOINT_FRAMES = 10_000
"""Frames between checkpoints unless ``--checkpoint-every`` says otherwise."""

_NDARRAY = "__ndarray__"
_TENSORDICT = "__tensordict__"
_SEGMENT_TREES = ("_sum_tree", "_min_tree")

# TorchRL classes hold state that Bellwether cannot annotate: their mutable attributes here
_FOREIGN_ATTRS: dict[type, tuple[str, ...]] = {
    HardUpdate: ("counter",),
    SoftUpdate: (),
    MultiStepTransform: ("_buffer",),
}


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: corrupt, from another run or another layout."""


def _attrs_of(value: Any) -> tuple[str, ...] | None:
    attrs = getattr(type(value), "checkpoint_attrs", None)
    if attrs is not None:
        return tuple(attrs)
    for cls in type(value).__mro__:
        if cls in _FOREIGN_ATTRS:
            return _FOREIGN_ATTRS[cls]
    return None


def state_of(obj: Any) -> dict[str, Any]:
    """The state of ``obj``'s ``checkpoint_attrs`` as tensors and plain Python data.

    Raises:
        TypeError: an attribute holds a value of a kind this module cannot store (the
            message names the attribute path).
    """
    attrs = _attrs_of(obj)
    if attrs is None:
        raise TypeError(f"{type(obj).__name__} declares no checkpoint_attrs")
    return {name: _encode(getattr(obj, name), f"{type(obj).__name__}.{name}") for name in attrs}


def restore(obj: Any, state: dict[str, Any]) -> None:
    """Write ``state`` (from :func:`state_of` on an object built the same way) into ``obj``."""
    for name in _attrs_of(obj) or ():
        if name not in state:
            raise CheckpointError(f"{type(obj).__name__}.{name} is missing from the checkpoint")
        current = getattr(obj, name)
        value = _decode(current, state[name])
        if value is not current:
            # frozen dataclasses (DefenseRule) hold restored-in-place objects only
            object.__setattr__(obj, name, value)


def _encode(value: Any, path: str) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if _attrs_of(value) is not None:
        return state_of(value)
    if isinstance(value, ReplayBuffer):
        return _buffer_state(value)
    if isinstance(value, (nn.Module, torch.optim.Optimizer)):
        return value.state_dict()
    if isinstance(value, torch.Generator):
        return value.get_state()
    if isinstance(value, np.random.Generator):
        return value.bit_generator.state
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, np.ndarray):
        return {_NDARRAY: torch.from_numpy(value.copy())}
    if isinstance(value, TensorDictBase):
        return {_TENSORDICT: value.to_dict(), "batch_size": list(value.batch_size)}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _encode(getattr(value, f.name), f"{path}.{f.name}")
                for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: _encode(v, f"{path}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v, f"{path}[{i}]") for i, v in enumerate(value)]
    raise TypeError(f"{path}: cannot checkpoint a {type(value).__name__}")


def _decode(current: Any, state: Any) -> Any:
    """``state`` as the value of an attribute that now holds ``current``: objects are restored
    in place and returned, plain data is rebuilt."""
    if _attrs_of(current) is not None:
        restore(current, state)
        return current
    if isinstance(current, ReplayBuffer):
        _load_buffer(current, state)
        return current
    if isinstance(current, (nn.Module, torch.optim.Optimizer)):
        current.load_state_dict(state)
        return current
    if isinstance(current, torch.Generator):
        current.set_state(state)
        return current
    if isinstance(current, np.random.Generator):
        current.bit_generator.state = state
        return current
    if dataclasses.is_dataclass(current) and not isinstance(current, type):
        for f in dataclasses.fields(current):
            value = _decode(getattr(current, f.name), state[f.name])
            object.__setattr__(current, f.name, value)
        return current
    if isinstance(current, dict) and isinstance(state, dict) and not _tagged(state):
        return {k: _decode(current.get(k), v) for k, v in state.items()}
    if isinstance(current, (list, tuple)) and len(current) == len(state) and any(
            _attrs_of(item) is not None for item in current):
        return type(current)(_decode(item, s) for item, s in zip(current, state, strict=True))
    return _plain(state)


def _tagged(state: dict[str, Any]) -> bool:
    return _NDARRAY in state or _TENSORDICT in state


def _plain(state: Any) -> Any:
    if isinstance(state, dict):
        if _NDARRAY in state:
            return state[_NDARRAY].numpy().copy()
        if _TENSORDICT in state:
            return TensorDict(state[_TENSORDICT], batch_size=state["batch_size"])
        return {k: _plain(v) for k, v in state.items()}
    if isinstance(state, list):
        return [_plain(v) for v in state]
    return state


def _buffer_state(buffer: ReplayBuffer) -> dict[str, Any]:
    """TorchRL's ``state_dict`` of the buffer, with the prioritized sampler's C++ segment trees
    (not loadable with ``weights_only``) replaced by their leaf values ``[capacity]``."""
    state = dict(buffer.state_dict())
    sampler = dict(state.get("_sampler", {}))
    for key in _SEGMENT_TREES:
        if key in sampler:
            tree = sampler[key]
            sampler[key] = tree[torch.arange(tree.size)].clone()
    state["_sampler"] = sampler
    return state


def _load_buffer(buffer: ReplayBuffer, state: dict[str, Any]) -> None:
    state = dict(state)
    sampler = dict(state.get("_sampler", {}))
    for key in _SEGMENT_TREES:
        if key in sampler:
            tree = getattr(buffer.sampler, key)
            values = sampler[key]
            tree.update(torch.arange(values.numel()), values)
            sampler[key] = tree
    state["_sampler"] = sampler
    buffer.load_state_dict(state)


def global_rng_state() -> dict[str, Any]:
    """The python, numpy and torch global generators' states."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"python": list(random.getstate()[1]), "python_gauss": random.getstate()[2],
            "numpy": [kind, torch.from_numpy(keys.copy()), pos, has_gauss, cached],
            "torch": torch.get_rng_state()}


def set_global_rng_state(state: dict[str, Any]) -> None:
    """Undo :func:`global_rng_state`."""
    random.setstate((3, tuple(state["python"]), state["python_gauss"]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy(), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])


@dataclass
class LoopState:
    """What the chunked training loop (``harness.agents.dqn.train_in_chunks``) carries between
    chunks, besides the agent.

    ``actions`` holds every vector step's actions ``[num_envs, ...]`` since the envs' reset:
    replaying them through envs reset with the same seed restores the envs' state.
    """

    frames: int = 0
    next_curve: int = 0
    train_s: float = 0.0
    observation: np.ndarray | None = None
    episode_return: np.ndarray | None = None
    window_returns: list[float] = field(default_factory=list)
    window_losses: list[float] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    curves: list[tuple[int, str, float]] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    # the periodic evaluation (``harness.runner.evaluate.PeriodicEval``): the frame of the
    # next one and the seconds spent in those done (their points are in ``curves``)
    next_eval: int = 0
    eval_s: float = 0.0

    def to_state(self) -> dict[str, Any]:
        state = {f.name: _encode(getattr(self, f.name), f"LoopState.{f.name}")
                 for f in dataclasses.fields(self) if f.name != "actions"}
        # one tensor [steps, num_envs, ...] instead of a list of small arrays
        state["actions"] = (torch.from_numpy(np.stack(self.actions)) if self.actions
                            else torch.zeros(0))
        return state

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> LoopState:
        values = {k: _plain(v) for k, v in state.items() if k != "actions"}
        values["curves"] = [tuple(point) for point in values["curves"]]
        values["actions"] = list(state["actions"].numpy())
        return cls(**values)


@dataclass(frozen=True)
class CheckpointPolicy:
    """Where a run's checkpoints go and how often (``every_frames`` 0: never)."""

    directory: Path
    every_frames: int = DEFAULT_CHECKPOINT_FRAMES

    def path_for(self, run_id: str) -> Path:
        return self.directory / f"{run_id}.pt"


class Checkpointer:
    """Saves and loads one run's checkpoint.

    Args:
        policy: the directory and the interval.
        run_id: the run; a checkpoint written for another run id is refused.
    """

    def __init__(self, policy: CheckpointPolicy, run_id: str) -> None:
        self.path = policy.path_for(run_id)
        self.every_frames = policy.every_frames
        self.run_id = run_id
        self._saved_at = 0
        self.resumed_from: int | None = None

    def due(self, frames: int) -> bool:
        """True once per interval: at the first chunk end at or past the next multiple of
        ``every_frames`` after the last save (or the frame resumed from)."""
        every = self.every_frames
        if every <= 0 or frames // every <= self._saved_at // every:
            return False
        self._saved_at = frames
        return True

    def save(self, agent: Any, loop: LoopState) -> None:
        """Write the agent's and the loop's state and the global RNGs, atomically."""
        payload = {"version": CHECKPOINT_VERSION, "run_id": self.run_id,
                   "frames": loop.frames, "agent": state_of(agent), "loop": loop.to_state(),
                   "rng": global_rng_state()}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # two processes may save one run's checkpoint (a run taken over from a late owner)
        write_atomically(self.path, partial(torch.save, payload))
        log.info("checkpoint of %s at frame %d", self.run_id, loop.frames)

    def load(self, agent: Any) -> LoopState | None:
        """Restore ``agent`` and the global RNGs from the checkpoint, if there is one, and
        return the loop's state; None when there is none.

        Raises:
            CheckpointError: the file cannot be read, or belongs to another run or layout.
        """
        if not self.path.exists():
            return None
        fix = "delete it to run this run again from frame 0"
        try:
            payload = torch.load(self.path, weights_only=True)
        except Exception as exc:  # a damaged file raises many kinds; each gets this message
            raise CheckpointError(f"checkpoint {self.path} is corrupt "
                                  f"({type(exc).__name__}: {str(exc)[:200]}); {fix}") from exc
        if not isinstance(payload, dict) or payload.get("version") != CHECKPOINT_VERSION:
            given = payload.get("version") if isinstance(payload, dict) else type(payload)
            raise CheckpointError(f"checkpoint {self.path}: layout version {given!r}; allowed: "
                                  f"{CHECKPOINT_VERSION}; {fix}")
        if payload.get("run_id") != self.run_id:
            raise CheckpointError(f"checkpoint {self.path} belongs to run "
                                  f"{payload.get('run_id')!r}, not {self.run_id!r}; {fix}")
        try:
            restore(agent, payload["agent"])
            loop = LoopState.from_state(payload["loop"])
            set_global_rng_state(payload["rng"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"checkpoint {self.path} does not fit this run "
                                  f"({type(exc).__name__}: {str(exc)[:200]}); {fix}") from exc
        self.resumed_from = self._saved_at = loop.frames
        log.info("resuming %s from its checkpoint at frame %d", self.run_id, loop.frames)
        return loop
