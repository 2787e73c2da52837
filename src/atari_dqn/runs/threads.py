"""How many threads torch uses on the CPU while a run trains (`cpu_threads`).

MinAtar's networks are small: one update is a few hundred microseconds of arithmetic per product,
and a second thread costs more in hand-offs than it gives (measured on this project's 2-core EPYC:
`minatar-dqn` 396 frames/s on one thread, 282 on two; `revisiting-dqn` 1,615 and 1,318), so the
MinAtar torsos train on one thread unless told otherwise. The Atari torsos keep torch's default
(every core). OMP_NUM_THREADS, where set, is the user's choice and wins over the automatic one.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch

from atari_dqn.config import MINATAR_TORSOS, Config


def threads_for(config: Config, device: torch.device) -> int | None:
    """The thread count `config` asks for on `device`, or None to leave torch's as it is."""
    if device.type != "cpu":
        return None
    if config.cpu_threads > 0:
        return config.cpu_threads
    if os.environ.get("OMP_NUM_THREADS"):
        return None
    return 1 if config.torso in MINATAR_TORSOS else None


def thread_count(config: Config, device: torch.device) -> int:
    """The threads a run of `config` on `device` computes with (what the start line says)."""
    return threads_for(config, device) or torch.get_num_threads()


@contextlib.contextmanager
def cpu_threads(config: Config, device: torch.device) -> Iterator[None]:
    """Train with `threads_for(config, device)` threads, and give the caller's count back after."""
    wanted, before = threads_for(config, device), torch.get_num_threads()
    if wanted is None or wanted == before:
        yield
        return
    torch.set_num_threads(wanted)
    try:
        yield
    finally:
        torch.set_num_threads(before)
