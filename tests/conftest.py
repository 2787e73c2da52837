import os
from pathlib import Path

import pytest
import torch

# Two cores here and in CI: keep torch from oversubscribing them. `make test` sets OMP_NUM_THREADS=1
# for its one pytest worker per core; a plain `pytest` takes both cores.
torch.set_num_threads(max(1, min(int(os.environ.get("OMP_NUM_THREADS") or 2), os.cpu_count() or 1)))


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist, put the tests marked `slow` at the head of each worker's share.

    `--dist worksteal` hands each of the W workers one contiguous share of the collection, and an
    idle worker steals from the end of another's queue. A minute-long test left near the end of a
    share runs last, while the other worker has nothing left to do: the suite's tail. Each share
    here starts with every W-th slow test instead, and the rest keep their order."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    slow = [item for item in items if item.get_closest_marker("slow")]
    if workers < 2 or not slow:
        return
    rest = iter([item for item in items if not item.get_closest_marker("slow")])
    order, remaining = [], len(items)
    for k in range(workers):  # the share sizes worksteal gives: what is left, split among the workers left
        size = remaining // (workers - k)
        remaining -= size
        head = slow[k::workers]
        order += head + [next(rest) for _ in range(max(0, size - len(head)))]
    order += list(rest)
    items[:] = order


@pytest.fixture
def cpu():
    return torch.device("cpu")


@pytest.fixture
def cli_env():
    """The environment for a subprocess that runs this checkout's atari_dqn (`python -m atari_dqn.cli`)."""
    import atari_dqn

    src = str(Path(atari_dqn.__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [src, os.environ.get("PYTHONPATH")]))}


@pytest.fixture
def float64():
    """torch's default dtype float64 for the test (the seed batch's equality tests), float32 again after."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(before)
