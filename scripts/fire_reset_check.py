"""What ale-py's C++ vector env does at reset, with and without FIRE: the no-op count, and whether
an episode ever restarts without a terminal or truncation flag.

    python scripts/fire_reset_check.py [--game demon_attack] [--resets 3000] [--steps 60000]

For each setting it resets `--resets` times with different seeds and counts the episode frame
number each reset leaves (the no-ops, plus one frame when FIRE is pressed), then plays `--steps`
uniformly random agent steps and counts "silent restarts": steps after which the episode frame
counter went back although the previous step ended no episode. Needs only ale-py.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
from ale_py.vector_env import AtariVectorEnv


def check(game: str, fire: bool, resets: int, steps: int) -> None:
    env = AtariVectorEnv(game, 1, num_threads=1, use_fire_reset=fire, reward_clipping=False,
                         autoreset_mode="NextStep")
    starts: Counter[int] = Counter()
    for seed in range(1, resets + 1):
        _, info = env.reset(seed=seed)
        starts[int(info["episode_frame_number"][0])] += 1
    rng = np.random.default_rng(0)
    _, info = env.reset(seed=1)
    previous = int(info["episode_frame_number"][0])
    ended = False
    silent = episodes = 0
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(rng.integers(0, env.single_action_space.n, 1).astype(np.int32))
        frame = int(info["episode_frame_number"][0])
        silent += (not ended) and frame < previous
        ended = bool(terminated[0] or truncated[0])
        episodes += ended
        previous = frame
    env.close()
    low, high = min(starts), max(starts)
    print(f"{game} use_fire_reset={fire}: episode frame number after reset {low}..{high} "
          f"(counts {[starts[k] for k in range(low, high + 1)]}); {steps:,} random steps: "
          f"{episodes} episodes ended, {silent} silent restarts")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="demon_attack")
    parser.add_argument("--resets", type=int, default=3000)
    parser.add_argument("--steps", type=int, default=60_000)
    args = parser.parse_args()
    for fire in (False, True):
        check(args.game, fire, args.resets, args.steps)


if __name__ == "__main__":
    main()
