"""Minibatch staging: the sampled numpy minibatch copied into tensors that live as long as the agent.

On a CUDA device each update's inputs go through two page-locked (pinned) host buffers, used
in turn, and are copied to one set of device tensors without blocking the host: the host
samples the next minibatch while the GPU works on this one, and the device tensors keep their
addresses, which is what lets a CUDA graph replay the update on them (`agent.py`). Before a host
buffer is written again, the copy that last read it must have finished (an event per buffer).

On the CPU the same object writes the batch into one set of reused tensors (no pinned memory,
no copies in flight). Nothing here changes a number: the tensors hold the batch exactly.
"""

from __future__ import annotations

import numpy as np
import torch

from atari_dqn.learning.replay import Batch

_FIELDS = {"states": torch.uint8, "actions": torch.int64, "returns": torch.float32,
           "discounts": torch.float32, "next_states": torch.uint8, "weights": torch.float32}


class MinibatchStage:
    """Fixed tensors on `device` for minibatches of one shape; `put(batch)` fills and returns them."""

    def __init__(self, batch_size: int, state_shape: tuple[int, ...], device: torch.device,
                 weighted: bool) -> None:
        self.device = device
        self.shapes = {name: (batch_size, *state_shape) if name.endswith("states") else (batch_size,)
                       for name in _FIELDS if weighted or name != "weights"}
        self.tensors = {name: torch.empty(shape, dtype=_FIELDS[name], device=device)
                        for name, shape in self.shapes.items()}
        self.cuda = device.type == "cuda"
        self._hosts: list[dict[str, torch.Tensor]] = []
        self._events: list[torch.cuda.Event | None] = []
        if self.cuda:
            for _ in range(2):
                self._hosts.append({name: torch.empty(shape, dtype=_FIELDS[name], pin_memory=True)
                                    for name, shape in self.shapes.items()})
                self._events.append(None)
        self._turn = 0

    def put(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Copy `batch` into the staged tensors (for a CUDA device, without waiting for the copy)."""
        if not self.cuda:
            for name, tensor in self.tensors.items():
                tensor.numpy()[...] = getattr(batch, name)
            return self.tensors
        turn, self._turn = self._turn, 1 - self._turn
        if self._events[turn] is not None:
            self._events[turn].synchronize()  # the copy that read this host buffer two updates ago
        host = self._hosts[turn]
        for name, tensor in self.tensors.items():
            np.copyto(host[name].numpy(), getattr(batch, name), casting="same_kind")
            tensor.copy_(host[name], non_blocking=True)
        event = torch.cuda.Event()
        event.record()
        self._events[turn] = event
        return self.tensors
