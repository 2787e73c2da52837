"""The Nature DQN update pinned: a short Catch run's per-update losses, mean Q and final weights,
recorded before the successors' seams were cut (head, sampler, per-sample loss, optimizer factory),
must not move. Regenerate only for a change that is meant to alter DQN itself:

    python tests/test_pinned_dqn.py --write

Two records of the same run. `pinned_dqn_losses.json` is float32, as users train, written on a
2-core AVX2 EPYC: there it is reproduced bit for bit (and with `ATEN_CPU_CAPABILITY=avx2
ONEDNN_MAX_CPU_ISA=AVX2` on an AVX-512 CPU), but other CPUs' float32 kernels round differently and
after some 150 updates a greedy action flips and the run takes another path (AVX-512 against
AVX2: relative difference at most 2.4e-7 in the first 150 updates, 1.8e-3 by update 200). So the
float32 record is checked over its first 150 updates only, and the whole run, weights included,
against `pinned_dqn_float64.json`: the same run in float64, which AVX2 and AVX-512 kernels give
bit for bit alike and SSE kernels (`MKL_ENABLE_INSTRUCTIONS=SSE4_2 ATEN_CPU_CAPABILITY=default
ONEDNN_MAX_CPU_ISA=SSE41`) to 2.4e-15 relative (written from code that reproduced the float32
record exactly).

Regenerated once for rounding alone (atari-dqn 0.3, the speed issue): the fused RMSProp kernel
takes IEEE square roots where torch's vectorized sqrt is off by an ulp, and the CPU convolutions
run channels-last. With the foreach step and contiguous convolutions forced, that code still
reproduced the earlier file exactly (every loss, Q and weight sum equal).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

PINNED = Path(__file__).parent / "data" / "pinned_dqn_losses.json"
PINNED_FLOAT64 = Path(__file__).parent / "data" / "pinned_dqn_float64.json"
FLOAT32_UPDATES = 150  # before rounding on another CPU can flip an action


def short_dqn_run(tmp: Path) -> dict[str, list[float]]:
    """About 300 updates of the nature preset on Catch, in torch's default dtype (float32 unless a
    test sets float64); every update's loss and mean Q, and the final weights' sums."""
    from atari_dqn.config import make_config
    from atari_dqn.runs.train import Trainer

    config = make_config("nature", dict(
        game="catch", num_envs=4, total_frames=4 * 800, replay_capacity_steps=2_000, replay_start_steps=500,
        update_period_steps=1, target_update_period_steps=100, learning_rate=0.001,
        epsilon_decay_after_replay_start_steps=200, eval_period_frames=0, log_period_steps=100,
        heldout_states=50, checkpoint_period_frames=10**9, precision="fp32", seed=3))
    trainer = Trainer(config, tmp, torch.device("cpu"), progress=False, tensorboard=False)
    losses: list[float] = []
    mean_qs: list[float] = []
    learn = trainer.agent.learn

    def recording(batch):
        out = learn(batch)
        losses.append(float(out[0]))
        mean_qs.append(float(out[1]))
        return out

    trainer.agent.learn = recording
    trainer.run()
    weights = [float(p.detach().double().sum()) for p in trainer.agent.online.parameters()]
    return {"losses": losses, "mean_q": mean_qs, "weight_sums": weights}


def test_a_short_dqn_run_in_float64_is_what_it_was_before_the_seams(tmp_path, float64):
    pinned = json.loads(PINNED_FLOAT64.read_text())
    got = short_dqn_run(tmp_path)
    assert next(iter(torch.nn.Linear(1, 1).parameters())).dtype == torch.float64
    assert len(got["losses"]) == len(pinned["losses"]) == 300
    for key in ("losses", "mean_q", "weight_sums"):  # bit for bit where measured; room for other BLAS
        np.testing.assert_allclose(got[key], pinned[key], rtol=1e-7, atol=1e-9, err_msg=key)


def test_a_short_dqn_run_in_float32_starts_as_it_did_before_the_seams(tmp_path):
    pinned = json.loads(PINNED.read_text())
    got = short_dqn_run(tmp_path)
    assert len(got["losses"]) == len(pinned["losses"]) == 300
    n = FLOAT32_UPDATES
    np.testing.assert_allclose(got["losses"][:n], pinned["losses"][:n], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got["mean_q"][:n], pinned["mean_q"][:n], rtol=1e-4, atol=1e-6)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    import tempfile

    for path, dtype in ((PINNED, torch.float32), (PINNED_FLOAT64, torch.float64)):
        torch.set_default_dtype(dtype)
        with tempfile.TemporaryDirectory() as tmp:
            result = short_dqn_run(Path(tmp))
        path.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {path}: {len(result['losses'])} updates in {dtype}")
