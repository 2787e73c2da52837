"""The staged update (atari_dqn.learning.staging and the agent's staged path): the minibatch copied into
fixed tensors, the update run on them, and on a CUDA device captured as a CUDA graph.

On the CPU the staged path must give exactly the eager path's numbers (it only changes where
the batch lives); a GPU is needed to run the captured graph, and its test compares it with the
CPU in float32 to rounding.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.learning.agent import GRAPH_WARMUP_UPDATES, Agent
from atari_dqn.learning.replay import Batch
from atari_dqn.learning.staging import MinibatchStage

CPU = torch.device("cpu")


def batches(count: int, size: int = 4, weighted: bool = False, seed: int = 0) -> list[Batch]:
    rng = np.random.default_rng(seed)
    shape = (size, 4, 84, 84)
    return [Batch(states=rng.integers(0, 256, shape, dtype=np.uint8), actions=rng.integers(0, 6, size),
                  returns=rng.normal(size=size).astype(np.float32),
                  discounts=rng.choice([0.0, 0.99], size).astype(np.float32),
                  next_states=rng.integers(0, 256, shape, dtype=np.uint8),
                  streams=np.zeros(size, np.int64), slots=np.arange(size),
                  weights=rng.random(size, dtype=np.float32) if weighted else None)
            for _ in range(count)]


def run(agent: Agent, data: list[Batch], sync_every: int = 3) -> list[tuple[float, float, np.ndarray]]:
    out = []
    for i, batch in enumerate(data):
        learned = agent.learn(batch)
        out.append((float(learned.loss), float(learned.mean_q), learned.priorities.cpu().numpy().copy()))
        if (i + 1) % sync_every == 0:
            agent.sync_target()
    return out


def test_stage_holds_the_batch_exactly_in_tensors_that_keep_their_memory():
    batch_a, batch_b = batches(2, weighted=True)
    stage = MinibatchStage(4, (4, 84, 84), CPU, weighted=True)
    first = stage.put(batch_a)
    pointers = {name: t.data_ptr() for name, t in first.items()}
    for name, tensor in first.items():
        np.testing.assert_array_equal(tensor.numpy(), getattr(batch_a, name), err_msg=name)
    second = stage.put(batch_b)
    assert {name: t.data_ptr() for name, t in second.items()} == pointers, "the same tensors, refilled"
    for name, tensor in second.items():
        np.testing.assert_array_equal(tensor.numpy(), getattr(batch_b, name), err_msg=name)
    assert second["actions"].dtype == torch.int64 and second["states"].dtype == torch.uint8
    assert "weights" not in MinibatchStage(4, (4, 84, 84), CPU, weighted=False).tensors


@pytest.mark.parametrize("preset, weighted", [("nature", False), ("prioritized", True), ("c51", False),
                                              ("rainbow", True)])
def test_staged_update_gives_the_eager_updates_numbers(preset, weighted):
    """RMSProp and Adam, scalar and distributional heads, importance weights, noise: equal, bit for bit."""
    config = make_config(preset, {"precision": "fp32", "seed": 1})
    data = batches(7, weighted=weighted)
    eager = Agent(6, config, CPU)
    staged = Agent(6, config, CPU, staged=True)
    assert not eager.staged and staged.staged and not staged.capture  # capture needs a CUDA device
    want, got = run(eager, data), run(staged, data)
    for (loss_a, q_a, p_a), (loss_b, q_b, p_b) in zip(want, got):
        assert loss_a == loss_b and q_a == q_b
        np.testing.assert_array_equal(p_a, p_b)
    for a, b in zip(eager.online.parameters(), staged.online.parameters()):
        assert torch.equal(a, b)


def test_a_cuda_agent_captures_its_update_unless_it_draws_random_numbers():
    """Which updates would be captured, decided for a CUDA device without needing one."""
    from atari_dqn.learning.agent import captures_update
    from atari_dqn.learning.networks import build_network

    for preset, expect in [("nature", True), ("double", True), ("c51", True), ("mdqn", True), ("noisy", False),
                           ("iqn", False), ("rainbow", False)]:
        config = make_config(preset, {"precision": "fp32"})
        network = build_network(config, 6)
        assert captures_update(config, network, "cuda") == expect, preset
        assert not captures_update(config, network, "cpu")
        assert not captures_update(config.replace(cuda_graphs=False), network, "cuda")
        assert not Agent(6, config, CPU, staged=True).capture  # the CPU runs the staged update eagerly


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU: the captured update runs only there")
@pytest.mark.parametrize("preset", ["nature", "c51", "prioritized"])
def test_captured_cuda_update_matches_the_cpu_in_float32(preset):
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    config = make_config(preset, {"precision": "fp32", "seed": 2})
    data = batches(GRAPH_WARMUP_UPDATES + 6, size=32, weighted=config.replay == "prioritized")
    cpu = Agent(6, config, CPU)
    gpu = Agent(6, config, torch.device("cuda"))
    assert gpu.capture
    want, got = run(cpu, data), run(gpu, data)
    assert gpu.captured, "the update was captured after its warm-up"
    for (loss_a, q_a, p_a), (loss_b, q_b, p_b) in zip(want, got):
        assert loss_b == pytest.approx(loss_a, rel=1e-3, abs=1e-5)
        assert q_b == pytest.approx(q_a, rel=1e-3, abs=1e-5)
        np.testing.assert_allclose(p_b, p_a, rtol=1e-3, atol=1e-5)
