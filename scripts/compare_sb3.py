"""atari-dqn's training loop against Stable-Baselines3's DQN, on this machine, in one run.

    python scripts/compare_sb3.py [--game DemonAttack] [--seconds 30] [--rounds 2] [--json out.json]

Both train at the Nature replay ratio (one update of a 32-transition minibatch every 4 agent
steps) with the Nature CNN, on the same game, from a 2,000-step random start; each is timed in
agent steps per second once learning has begun, one after the other (never at the same time:
two torch processes on two cores slow each other down), alternating for `--rounds` rounds.

- Stable-Baselines3: `DQN("CnnPolicy")` with one env (`make_atari_env`: its AtariWrapper and a
  4-frame stack), train_freq 4, batch 32, gradient_steps 1, a 100k-transition buffer. It runs in
  a scratch virtual environment (`--sb3-venv`, default `.venv-sb3`), made on first use with the
  same torch version as this one: stable-baselines3 is not a dependency of atari-dqn.
- atari-dqn: the `nature` preset through `bench.train_steps_per_s` (the real `Trainer` loop),
  with its default 4 envs, and with one env as Stable-Baselines3 has.

It prints each rate and the ratios, and with `--json` writes them with the machine's description.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SB3_PACKAGES = ["stable-baselines3>=2.3,<3", "ale-py>=0.11,<0.13", "gymnasium>=1.0,<2", "opencv-python-headless"]
LEARNING_STARTS_STEPS = 2_000


def sb3_worker(game: str, seconds: float) -> None:
    """Runs inside the scratch venv: time SB3's DQN after its random start; print one JSON line."""
    import ale_py
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import VecFrameStack

    gym.register_envs(ale_py)
    env = VecFrameStack(make_atari_env(f"{game}NoFrameskip-v4", n_envs=1, seed=0), n_stack=4)

    class Clock(BaseCallback):
        """Notes the time when learning starts and stops training `seconds` later."""

        def __init__(self) -> None:
            super().__init__()
            self.start: float | None = None
            self.start_steps = 0
            self.end = 0.0

        def _on_step(self) -> bool:
            if self.start is None and self.num_timesteps >= LEARNING_STARTS_STEPS + 200:
                self.start, self.start_steps = time.perf_counter(), self.num_timesteps
            self.end = time.perf_counter()
            return self.start is None or self.end - self.start < seconds

    model = DQN("CnnPolicy", env, buffer_size=100_000, learning_starts=LEARNING_STARTS_STEPS, batch_size=32,
                train_freq=4, gradient_steps=1, target_update_interval=10_000, learning_rate=1e-4,
                optimize_memory_usage=False, device="cpu", seed=0, verbose=0)
    clock = Clock()
    model.learn(total_timesteps=10**9, callback=clock)
    steps = model.num_timesteps - clock.start_steps
    print(json.dumps({"sb3_steps_per_s": steps / (clock.end - clock.start), "sb3_updates": model._n_updates,
                      "torch_threads": torch.get_num_threads()}))


def ensure_sb3_venv(venv: Path) -> Path:
    """The scratch venv's python, after making the venv (once) with torch pinned to ours."""
    import torch

    python = venv / "bin" / "python"
    if not python.exists():
        print(f"making {venv} (stable-baselines3 and torch=={torch.__version__.split('+')[0]}; once)", flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                        f"torch=={torch.__version__.split('+')[0]}", *SB3_PACKAGES], check=True)
    return python


def atari_dqn_rate(game: str, seconds: float, num_envs: int | None) -> float:
    import torch

    from atari_dqn.config import make_config
    from atari_dqn.envs.games import normalize_game
    from atari_dqn.runs.bench import train_steps_per_s

    game = normalize_game(game)
    overrides = {"game": game} if num_envs is None else {"game": game, "num_envs": num_envs}
    return train_steps_per_s(make_config("nature", overrides), torch.device("cpu"), seconds,
                             warmup_steps=LEARNING_STARTS_STEPS)


def machine() -> str:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    return f"{model}, {os.cpu_count()} cores, {platform.machine()}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--game", default="DemonAttack")
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds each library trains per round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--sb3-venv", type=Path, default=REPO / ".venv-sb3")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--sb3-worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.sb3_worker:
        sb3_worker(args.game, args.seconds)
        return

    python = ensure_sb3_venv(args.sb3_venv)
    rates: dict[str, list[float]] = {"sb3": [], "atari_dqn_4_envs": [], "atari_dqn_1_env": []}
    for round_ in range(args.rounds):
        out = subprocess.run([str(python), __file__, "--sb3-worker", "--game", args.game, "--seconds",
                              str(args.seconds)], check=True, capture_output=True, text=True).stdout
        rates["sb3"].append(json.loads(out.strip().splitlines()[-1])["sb3_steps_per_s"])
        rates["atari_dqn_4_envs"].append(atari_dqn_rate(args.game, args.seconds, None))
        rates["atari_dqn_1_env"].append(atari_dqn_rate(args.game, args.seconds, 1))
        print(f"round {round_ + 1}: " + ", ".join(f"{k} {v[-1]:.1f} steps/s" for k, v in rates.items()), flush=True)
    result = {"machine": machine(), "game": args.game, "seconds_per_round": args.seconds, "rounds": args.rounds,
              **{f"{k}_steps_per_s": statistics.median(v) for k, v in rates.items()}, "all": rates}
    sb3 = result["sb3_steps_per_s"]
    result["ratio_4_envs"] = result["atari_dqn_4_envs_steps_per_s"] / sb3
    result["ratio_1_env"] = result["atari_dqn_1_env_steps_per_s"] / sb3
    print(f"{result['machine']}; {args.game}; median of {args.rounds} rounds of {args.seconds:g} s each, "
          f"agent steps per second once learning has started:")
    print(f"  Stable-Baselines3 DQN (1 env)   {sb3:8.1f}")
    print(f"  atari-dqn nature (4 envs)       {result['atari_dqn_4_envs_steps_per_s']:8.1f}   "
          f"{result['ratio_4_envs']:.2f}x")
    print(f"  atari-dqn nature (1 env)        {result['atari_dqn_1_env_steps_per_s']:8.1f}   "
          f"{result['ratio_1_env']:.2f}x")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
