import os
from pathlib import Path

import pytest
import torch

# Two cores here and in CI: keep torch from oversubscribing them. `make test` sets OMP_NUM_THREADS=1
# for its one pytest worker per core; a plain `pytest` takes both cores.
torch.set_num_threads(max(1, min(int(os.environ.get("OMP_NUM_THREADS") or 2), os.cpu_count() or 1)))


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
