"""The Nature DQN update pinned: a short Catch run's per-update losses and final weights, recorded
before the successors' seams were cut (head, sampler, per-sample loss, optimizer factory), must
not move. Regenerate only for a change that is meant to alter DQN itself:

    python tests/test_pinned_dqn.py --write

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


def short_dqn_run(tmp: Path) -> dict[str, list[float]]:
    """About 300 fp32 updates of the nature preset on Catch; every update's loss and mean Q."""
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


def test_a_short_dqn_run_is_what_it_was_before_the_seams(tmp_path):
    pinned = json.loads(PINNED.read_text())
    got = short_dqn_run(tmp_path)
    assert len(got["losses"]) == len(pinned["losses"]) == 300
    # Bit-for-bit on the machine that wrote the file; a little room for another CPU's float kernels.
    np.testing.assert_allclose(got["losses"], pinned["losses"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got["mean_q"], pinned["mean_q"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got["weight_sums"], pinned["weight_sums"], rtol=1e-4, atol=1e-5)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        result = short_dqn_run(Path(tmp))
    PINNED.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {PINNED}: {len(result['losses'])} updates")
