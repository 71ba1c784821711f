"""The uniform replay buffer of the value-based agents: TorchRL's, sampled without its wrappers.

``TensorDictReplayBuffer.sample`` draws indices from the sampler and gathers them from the
storage, then sets the ``index`` entry; around that it runs readiness, prefetch, lock, collate,
pytree and counter wrappers, which cost more than the draw and the gather. An agent samples
once per update, so the wrappers are a visible share of a CartPole DQN's training time
(docs/measurements/throughput.md).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.data.replay_buffers.storages import TensorStorage


class UniformReplayBuffer(TensorDictReplayBuffer):
    """``TensorDictReplayBuffer`` whose plain ``sample()`` calls its sampler and storage directly.

    When the call is ``sample()`` (the constructor's batch size, no info) and the buffer is the
    plain kind the agents build (a ``RandomSampler`` on a CPU ``TensorStorage``, no transform,
    no prefetch, no pinned memory) the batch is what ``TensorDictReplayBuffer.sample`` returns
    from the same generator state: the sampler's indices, the storage's rows at them, the
    ``index`` entry, and the buffer's sample counters advanced as it advances them
    (``tests/unit/test_replay.py``). The replay lock is not taken: one thread samples (the
    training loop's). Any other call or buffer (an attack appends a transform) runs
    ``TensorDictReplayBuffer.sample`` itself.
    """

    def direct(self) -> bool:
        """Whether ``sample()`` takes the direct path now."""
        storage = self._storage
        return (type(self._sampler) is RandomSampler and isinstance(storage, TensorStorage)
                and getattr(storage, "device", None) in (None, "auto", torch.device("cpu"))
                and not len(self._transform) and not self._prefetch and not self._pin_memory
                and self._sample_unit is None and self._sample_dependency is None
                and not getattr(self._writer, "tracks_generations", False)
                and self._batch_size is not None
                and (not self._delayed_init or self.initialized))

    def sample(self, batch_size: int | None = None, return_info: bool = False,
               *args: Any, **kwargs: Any) -> Any:
        if batch_size is not None or return_info or args or kwargs or not self.direct():
            return super().sample(batch_size, return_info, *args, **kwargs)
        if self._service_shutdown:
            raise RuntimeError("A shut down replay buffer cannot be sampled.")
        index, _ = self._sampler.sample(self._storage, self._batch_size)
        data: TensorDictBase = self._storage.get(index)
        if data.is_locked:
            with data.unlock_():
                data.set("index", index)
        else:
            data.set("index", index)
        self._increment_counter("_sample_call_count_value", 1)
        self._increment_counter("_sampled_item_count_value", index.numel())
        return data


def stored_rows(buffer: TensorDictReplayBuffer, written: TensorDictBase,
                slots: torch.Tensor) -> TensorDictBase:
    """What ``buffer`` holds at ``slots`` after ``buffer.extend(written)`` returned them.

    Without a transform the storage copied ``written`` as it is (its dtypes are the storage's:
    it was built from the agent's first write) and, as TorchRL's writer does, an ``index``
    entry equal to the slots; ``written`` is returned with that entry, which saves the gather
    from storage. With a transform (an attack's
    write-time one) the storage's rows at ``slots`` are read back. The result is valid
    during the caller's use only: it may share memory with the agent's collection buffers.
    """
    if buffer._transform is not None and len(buffer._transform):
        return buffer.storage[slots]
    if "index" in buffer.storage._storage.keys():
        written.set("index", slots.reshape(written.batch_size))
    return written
