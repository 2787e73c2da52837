"""The threads torch trains with on the CPU (`cpu_threads`): one for a run of MinAtar's small networks
unless OMP_NUM_THREADS or the setting says otherwise, torch's own count for a batch of them and for
the Atari torsos, and the caller's count given back when training ends."""

from __future__ import annotations

import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.runs import cpu
from atari_dqn.runs.start import start_line, train, train_seeds
from atari_dqn.runs.cpu import cpu_setup, threads_for

CPU, CUDA = torch.device("cpu"), torch.device("cuda")


@pytest.fixture
def two_threads(monkeypatch):
    """A process that computes with two threads, as torch's default on this machine; restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    yield
    torch.set_num_threads(before)


def test_minatar_torsos_train_on_one_thread_and_atari_torsos_on_torch_default(two_threads, monkeypatch):
    minatar = make_config("minatar-dqn")
    assert threads_for(minatar, CPU) == 1
    assert threads_for(make_config("revisiting-rainbow"), CPU) == 1
    assert threads_for(make_config("nature"), CPU) is None
    assert threads_for(make_config("der"), CPU) is None
    assert threads_for(minatar, CUDA) is None  # a GPU run leaves the CPU threads alone
    assert threads_for(minatar.replace(cpu_threads=3), CPU) == 3
    assert threads_for(make_config("nature", {"cpu_threads": 2}), CPU) == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "2")  # the user's choice wins over the automatic one...
    assert threads_for(minatar, CPU) is None
    assert threads_for(minatar.replace(cpu_threads=1), CPU) == 1  # ...and the setting over both


def test_a_batch_of_minatar_seeds_takes_torchs_default_count(two_threads, monkeypatch):
    monkeypatch.setattr(cpu, "TORCH_DEFAULT_THREADS", 3)  # what torch had chosen when the process began
    minatar = make_config("minatar-dqn")
    assert threads_for(minatar, CPU, seeds=1) == 1
    assert threads_for(minatar, CPU, seeds=2) == 3 and threads_for(minatar, CPU, seeds=8) == 3
    assert threads_for(make_config("nature"), CPU, seeds=8) is None
    assert threads_for(minatar.replace(cpu_threads=1), CPU, seeds=8) == 1  # the setting still wins
    assert threads_for(minatar, CUDA, seeds=8) is None
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert threads_for(minatar, CPU, seeds=8) is None  # and so does the user's OMP_NUM_THREADS


def test_the_context_sets_the_count_and_gives_the_callers_back(two_threads):
    with cpu_setup(make_config("minatar-dqn"), CPU):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with cpu_setup(make_config("nature"), CPU):
        assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError), cpu_setup(make_config("minatar-dqn"), CPU):
        raise RuntimeError("a failed run")
    assert torch.get_num_threads() == 2


TINY_MINATAR = dict(total_frames=400, replay_start_steps=100, batch_size=8, eval_period_frames=0, heldout_states=16,
                    replay_capacity_steps=1_000, checkpoint_period_frames=10**9)


def _threads_of_updates(monkeypatch) -> list[int]:
    """The thread count torch has at each update the training loop makes (filled as it trains)."""
    from atari_dqn.runs.train import Trainer

    seen: list[int] = []
    learn = Trainer._learned

    def spy(self, *args, **kwargs):
        seen.append(torch.get_num_threads())
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(Trainer, "_learned", spy)
    return seen


def test_a_minatar_run_trains_on_one_thread_and_says_so(two_threads, tmp_path, monkeypatch):
    pytest.importorskip("minatar", reason="minatar is installed by `make test` (the test extra)")
    config = make_config("minatar-dqn", TINY_MINATAR)
    seen = _threads_of_updates(monkeypatch)
    lines = []
    train(config, tmp_path / "run", device="cpu", progress=False, tensorboard=False, log=lines.append)
    assert seen and set(seen) == {1}
    assert "on cpu (1 thread), 1 env" in lines[0]
    assert torch.get_num_threads() == 2
    assert "on cpu (2 threads)" in start_line(make_config("nature"), CPU, tmp_path)


FAULTS = """
import resource, sys, numpy as np, torch
torch.set_num_threads(1)
from atari_dqn.config import make_config
from atari_dqn.learning.agent import Agent
from atari_dqn.runs.bench import _random_replay
from atari_dqn.runs.cpu import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
config = make_config("revisiting-rainbow", {"game": "minatar/breakout"})
agent = Agent(6, config, torch.device("cpu"))
batch = _random_replay(config, 1_000, 1_000, np.random.default_rng(0)).sample(32)
for _ in range(20):
    agent.learn(batch)
windows = []
for _ in range(4):  # page faults an update, in four windows of 10 updates
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        agent.learn(batch)
    windows.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
print(" ".join(map(str, windows)))
"""


def test_kept_memory_spares_an_update_its_page_faults(tmp_path):
    """Rainbow's update on MinAtar frees and makes blocks of megabytes; glibc left alone maps them
    afresh (hundreds to thousands of page faults an update), `keep_freed_memory` reuses them."""
    import subprocess
    import sys

    from atari_dqn.runs.cpu import keep_freed_memory

    pytest.importorskip("minatar", reason="minatar is installed by `make test` (the test extra)")
    if not keep_freed_memory():
        pytest.skip("the C library here has no glibc mallopt: keep_freed_memory changes nothing")
    script = tmp_path / "faults.py"
    script.write_text(FAULTS)
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    faults = {mode: [float(n) for n in subprocess.run([sys.executable, str(script), mode], capture_output=True,
                                                      text=True, check=True, env=env).stdout.split()]
              for mode in ("plain", "keep")}
    # glibc's heap layout varies from process to process: left alone it faults in every window (100 to
    # 2,200 an update, measured), kept it has windows with none once its heap has grown (0 to 0.2)
    assert max(faults["plain"]) > 400, faults  # the problem is there to solve...
    assert min(faults["keep"]) < 5, faults  # ...and solved


def test_training_on_the_cpu_keeps_freed_memory(two_threads, monkeypatch):
    from atari_dqn.runs import cpu

    calls = []
    monkeypatch.setattr(cpu, "keep_freed_memory", lambda: calls.append(1) or True)
    with cpu_setup(make_config("nature"), CUDA):
        pass
    assert calls == []  # a GPU run leaves the host allocator alone
    with cpu_setup(make_config("nature"), CPU):
        pass
    assert calls == [1]


def test_a_minatar_batch_trains_on_torchs_default_count_and_says_so(two_threads, tmp_path, monkeypatch):
    pytest.importorskip("minatar", reason="minatar is installed by `make test` (the test extra)")
    monkeypatch.setattr(cpu, "TORCH_DEFAULT_THREADS", 3)
    config = make_config("minatar-dqn", TINY_MINATAR)
    seen = _threads_of_updates(monkeypatch)
    lines = []
    train_seeds(config, [0, 1], tmp_path, device="cpu", progress=False, tensorboard=False, log=lines.append)
    assert seen and set(seen) == {3}
    assert "on cpu (3 threads), 1 env" in lines[0] and "2 seeds as one batch" in lines[0]
    assert torch.get_num_threads() == 2
