"""Size and save/load time of a checkpoint with a full Nature-size replay memory (1M transitions).

The memory is filled with real DemonAttack frames (20,000 collected by random play, cycled), so
its compression is that of real frames. Needs about 15 GB of memory and as much free disk as the
compressed file. Usage: python scripts/measure_checkpoint.py [--capacity N] [--work-dir DIR]
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from atari_dqn.config import make_config
from atari_dqn.envs.ale import make_env
from atari_dqn.learning.replay import ReplayMemory
from atari_dqn.runs import checkpoint
from atari_dqn.runs.train import Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=1_000_000, help="replay transitions (default 1,000,000)")
    parser.add_argument("--work-dir", type=Path, help="where the checkpoint is written (default: a new temp dir)")
    args = parser.parse_args()
    capacity = args.capacity
    work = args.work_dir or Path(tempfile.mkdtemp())
    config = make_config("nature", {"game": "demon_attack", "replay_capacity_steps": capacity,
                                    "replay_start_steps": 1_000})
    k = config.num_envs
    env = make_env(config, k)
    obs, _ = env.reset(0)
    rng = np.random.default_rng(0)
    pool = []
    for _ in range(20_000 // k):
        obs, *_ = env.step(rng.integers(0, env.num_actions, size=k))
        pool.append(obs[:, -1].copy())
    env.close()

    trainer = Trainer(config, work / "run", torch.device("cpu"), progress=False, tensorboard=False)
    replay = trainer.replay
    streams = np.arange(k)
    no = np.zeros(k, dtype=bool)
    for t in range(capacity // k):
        replay.add_step(streams, rng.integers(0, 6, size=k), np.zeros(k, np.float32), no, no, pool[t % len(pool)])
    print(f"filled {len(replay):,} transitions, {replay.nbytes() / 1e9:.2f} GB in memory")

    start = time.perf_counter()
    directory = trainer.save_checkpoint()
    save_s = time.perf_counter() - start
    state_mb = (directory / checkpoint.STATE_FILE).stat().st_size / 1e6
    replay_mb = (directory / checkpoint.REPLAY_FILE).stat().st_size / 1e6
    trainer.metrics.close()

    fresh = ReplayMemory(capacity, k, history=config.history_frames)
    start = time.perf_counter()
    state, replay_file, _ = checkpoint.load_run_checkpoint(work / "run")
    fresh.load(replay_file)
    load_s = time.perf_counter() - start
    assert np.array_equal(fresh.frames, replay.frames)
    print(f"state.pt {state_mb:.1f} MB, replay.npz {replay_mb:,.0f} MB "
          f"({replay.nbytes() / 1e6 / replay_mb:.0f}x smaller than in memory); "
          f"save {save_s:.1f} s, load {load_s:.1f} s")


if __name__ == "__main__":
    main()
