"""How a run uses the CPU while it trains there: torch's threads (`cpu_threads`) and glibc's allocator.

Threads. MinAtar's networks are small: one update is a few hundred microseconds of arithmetic per
product, and a second thread costs more in hand-offs than it gives (measured on this project's
2-core EPYC: `minatar-dqn` 396 frames/s on one thread, 282 on two; `revisiting-dqn` 1,615 and
1,318), so a MinAtar run trains on one thread unless told otherwise. A batch of MinAtar seeds
(`runs/seeds.py`) does S networks' work per call, and there the second thread pays: `minatar-dqn`
at S = 8 made 49-57 frames/s a seed on two threads against 36-40 on one (`atari-dqn bench --agent
minatar-dqn --seeds 8`, alternated, 2026-12-25), so a batch keeps torch's default count. The Atari
torsos keep torch's default (every core) alone or batched. OMP_NUM_THREADS, where set, is the
user's choice and wins over the automatic one; the `cpu_threads` setting wins over both.

The allocator. An update makes and frees tensors of a few megabytes (a noisy layer's built weight,
the gradients), and glibc hands blocks that large back to the system when they are freed and maps
them afresh the next time, a page fault for every 4 KiB. Keeping them in the heap
(`keep_freed_memory`: mmap only from 32 MiB, trim only past 1 GiB) made `revisiting-rainbow`'s
update 1.04-1.25x faster (three alternations, one thread, 12.8-13.6 ms against 10.9-12.3 ms); the
small networks, DER and the Nature CNN did not change. Blocks of 32 MiB or more (the replay memory)
are mapped as before. It is set once, for the rest of the process.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys
from collections.abc import Iterator

import torch

from atari_dqn.config import MINATAR_TORSOS, Config

# glibc's mallopt parameters (malloc.h): M_TRIM_THRESHOLD, M_MMAP_THRESHOLD.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest allowed value
TRIM_THRESHOLD_BYTES = 1 << 30
_kept = False
TORCH_DEFAULT_THREADS = torch.get_num_threads()  # before any run here sets it


def threads_for(config: Config, device: torch.device, seeds: int = 1) -> int | None:
    """The thread count a run of `config` on `device` asks for, `seeds` of them as one batch; None to
    leave torch's as it is."""
    if device.type != "cpu":
        return None
    if config.cpu_threads > 0:
        return config.cpu_threads
    if os.environ.get("OMP_NUM_THREADS"):
        return None
    if config.torso in MINATAR_TORSOS:
        return 1 if seeds == 1 else TORCH_DEFAULT_THREADS
    return None


def thread_count(config: Config, device: torch.device, seeds: int = 1) -> int:
    """The threads a run of `config` on `device` computes with (what the start line says)."""
    return threads_for(config, device, seeds) or torch.get_num_threads()


def keep_freed_memory() -> bool:
    """Have glibc keep freed blocks under 32 MiB in the heap for reuse (see the module docstring);
    once per process. False where the C library is not glibc (nothing is changed there)."""
    global _kept
    if _kept:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    _kept = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                    TRIM_THRESHOLD_BYTES))
    return _kept


@contextlib.contextmanager
def cpu_setup(config: Config, device: torch.device, seeds: int = 1) -> Iterator[None]:
    """Train with `threads_for(config, device, seeds)` threads, and give the caller's count back after;
    on the CPU, keep freed memory for reuse (`keep_freed_memory`)."""
    if device.type == "cpu":
        keep_freed_memory()
    wanted, before = threads_for(config, device, seeds), torch.get_num_threads()
    if wanted is None or wanted == before:
        yield
        return
    torch.set_num_threads(wanted)
    try:
        yield
    finally:
        torch.set_num_threads(before)
