"""The training loop: wires env, replay memory and agent together and decides when things happen.

Each iteration steps all K envs once (K agent steps), stores the transitions, starts new
episodes where one ended (seeded, so each episode can be replayed), then runs however many
updates are due so that there is one update per
`update_period_steps` agent steps in total, whatever K is. No algorithm lives here.
"""

from __future__ import annotations

import json
import signal
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atari_dqn import checkpoint
from atari_dqn.agent import Agent
from atari_dqn.config import Config, save_config
from atari_dqn.envs import PROTOCOLS, VectorEnv, episode_seeds, make_env
from atari_dqn.evaluate import evaluate
from atari_dqn.metrics import MetricsWriter
from atari_dqn.progress import Progress
from atari_dqn.replay import ReplayMemory
from atari_dqn.schedules import epsilon_at

CHECKPOINT_NAME = "checkpoint.pt"
MODEL_NAME = "model.safetensors"


@dataclass
class Counters:
    """Where a run stands, in each unit."""

    steps: int = 0  # agent steps (transitions), summed over envs
    updates: int = 0  # gradient updates
    episodes: int = 0  # finished training episodes


@dataclass
class TrainResult:
    frames: int
    steps: int
    updates: int
    episodes: int
    stopped_early: bool
    run_dir: Path


class StopFlag:
    """Set by SIGINT/SIGTERM; the loop checks it once per iteration and stops cleanly."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signal_name = signal.Signals(signum).name

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def __bool__(self) -> bool:
        return self.signal_name is not None


class Trainer:
    """One training run in `run_dir`."""

    def __init__(self, config: Config, run_dir: Path, device: torch.device, *,
                 env: VectorEnv | None = None, progress: bool = True, tensorboard: bool = True) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.device = device
        self.protocol = PROTOCOLS[config.protocol]
        self.env = env if env is not None else make_env(config, config.num_envs)
        self.num_envs = self.env.num_envs
        self.agent = Agent(self.env.num_actions, config, device)
        self.replay = ReplayMemory(config.replay_capacity_steps, self.num_envs,
                                   history=config.history_frames, gamma=config.gamma, seed=config.seed)
        self.counters = Counters()
        self.heldout: np.ndarray | None = None
        self.recent_scores: deque[float] = deque(maxlen=100)
        self.recent_mean: float | None = None
        self.show_progress = progress
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(config, self.run_dir / "config.json")
        self.metrics = MetricsWriter(self.run_dir, tensorboard=tensorboard)

    @property
    def frames(self) -> int:
        return self.counters.steps * self.config.action_repeat_frames

    def epsilon(self) -> float:
        c = self.config
        if self.counters.steps < c.replay_start_steps:
            return 1.0  # the uniform random policy that fills the memory before learning
        return epsilon_at(self.frames, c.epsilon_schedule, c.epsilon_start, c.epsilon_end, c.epsilon_decay_frames)

    # ----------------------------------------------------------------- the loop
    def _start_episodes(self) -> None:
        k = self.num_envs
        self.episode_index = np.zeros(k, dtype=np.int64)  # episodes each env has started, minus one
        obs, info = self.env.reset(episode_seeds(self.config.seed, np.arange(k), self.episode_index))
        self.replay.add_first(np.arange(k), obs)
        self.obs, self.lives = obs, info["lives"]
        self.score = np.zeros(k)
        self.length = np.zeros(k, dtype=np.int64)  # agent steps into the current episode
        # The actions of the current episodes: with their seeds they let a resume replay them exactly.
        steps_cap = self.config.max_episode_frames // self.config.action_repeat_frames + 2
        self.action_log = np.zeros((k, steps_cap), dtype=np.uint8)

    def run(self, until_steps: int | None = None) -> TrainResult:
        """Train until `total_frames` (or `until_steps` agent steps, or a stop signal)."""
        c, env, replay, agent, n = self.config, self.env, self.replay, self.agent, self.counters
        total_steps = -(-c.total_frames // c.action_repeat_frames)
        stop_steps = total_steps if until_steps is None else min(until_steps, total_steps)
        all_envs = np.arange(self.num_envs)
        if not hasattr(self, "obs"):
            self._start_episodes()
        obs, lives, score, length, action_log = self.obs, self.lives, self.score, self.length, self.action_log
        progress = Progress(c.total_frames, self.frames) if self.show_progress else None
        loss_sum = torch.zeros((), device=self.device)
        q_sum = torch.zeros((), device=self.device)
        logged_updates = n.updates
        next_log = (n.steps // c.log_period_steps + 1) * c.log_period_steps
        next_eval = self._next_multiple(c.eval_period_frames)
        next_checkpoint = self._next_multiple(c.checkpoint_period_frames)
        last_log_time, last_log_frames = time.monotonic(), self.frames
        epsilon = self.epsilon()

        with StopFlag() as stop:
            while n.steps < stop_steps and not stop:
                epsilon = self.epsilon()
                actions = agent.act(obs, epsilon)
                if length.max() >= action_log.shape[1]:
                    action_log = self.action_log = np.pad(action_log, ((0, 0), (0, action_log.shape[1])))
                action_log[all_envs, length] = actions
                obs, reward, terminated, truncated, info = env.step(actions)

                ended = terminated | truncated
                life_lost = info["lives"] < lives
                terminal = terminated | (life_lost & self.protocol.life_loss_terminal)
                learn_reward = np.clip(reward, -1.0, 1.0) if c.clip_rewards else reward
                replay.add_step(all_envs, actions, learn_reward, terminal, ended, obs[:, -1])
                score += reward
                length += 1
                n.steps += self.num_envs
                lives = info["lives"]
                if ended.any():
                    obs, lives = self._next_episodes(ended, score, length)

                # Learning: as many updates as are due at the paper's replay ratio.
                if n.steps >= c.replay_start_steps:
                    if self.heldout is None:
                        self.heldout = replay.sample(c.heldout_states).states
                    due = (n.steps - c.replay_start_steps) // c.update_period_steps
                    while n.updates < due:
                        loss, mean_q = agent.learn(replay.sample(c.batch_size))
                        loss_sum += loss
                        q_sum += mean_q
                        n.updates += 1
                        if n.updates % c.target_update_period_updates == 0:
                            agent.sync_target()

                if n.steps >= next_log:
                    now = time.monotonic()
                    count = n.updates - logged_updates
                    self.metrics.train({
                        "frames": self.frames, "steps": n.steps, "updates": n.updates,
                        "loss": (loss_sum / c.batch_size / count).item() if count else "",
                        "mean_q": (q_sum / count).item() if count else "",
                        "heldout_max_q": self.heldout_max_q(),
                        "epsilon": self.epsilon(),
                        "frames_per_s": (self.frames - last_log_frames) / max(now - last_log_time, 1e-9),
                    })
                    self.metrics.flush()
                    loss_sum.zero_()
                    q_sum.zero_()
                    logged_updates = n.updates
                    last_log_time, last_log_frames = now, self.frames
                    next_log += c.log_period_steps
                if next_eval and self.frames >= next_eval:
                    self.periodic_eval()
                    next_eval += c.eval_period_frames
                if self.frames >= next_checkpoint:
                    self.save_checkpoint()
                    next_checkpoint += c.checkpoint_period_frames
                if progress is not None:
                    progress.update(self.frames, self.recent_mean, epsilon)

            self.obs, self.lives = obs, lives
            stopped = bool(stop)
            if progress is not None:
                progress.update(self.frames, self.recent_mean, epsilon, force=True)
                progress.close()
            if stopped or n.steps >= total_steps:
                self.finish()
            if stopped:
                print(f"stopped by {stop.signal_name} at {self.frames:,} frames; checkpoint saved in {self.run_dir}",
                      flush=True)
        return TrainResult(self.frames, n.steps, n.updates, n.episodes, stopped, self.run_dir)

    def _next_episodes(self, ended: np.ndarray, score: np.ndarray, length: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Log the finished episodes (a rare event) and start the next ones in those envs."""
        n, envs = self.counters, np.flatnonzero(ended)
        for k in envs:
            self.metrics.episode({"frames": self.frames, "steps": n.steps, "updates": n.updates, "env": int(k),
                                  "score": float(score[k]),
                                  "length_frames": int(length[k]) * self.config.action_repeat_frames})
            self.recent_scores.append(float(score[k]))
            n.episodes += 1
        score[envs] = 0.0
        length[envs] = 0
        self.recent_mean = float(np.mean(self.recent_scores))
        self.episode_index[envs] += 1
        obs, info = self.env.reset(episode_seeds(self.config.seed, envs, self.episode_index[envs]), mask=ended)
        self.replay.add_first(envs, obs[envs])
        return obs, info["lives"]

    def finish(self) -> None:
        """Save the checkpoint and the model file, close files and the env."""
        self.save_checkpoint()
        self.save_model()
        self.metrics.close()
        self.env.close()

    # ----------------------------------------------------------------- helpers
    def _next_multiple(self, period: int) -> int:
        return 0 if period == 0 else (self.frames // period + 1) * period

    def heldout_max_q(self) -> float | str:
        """Nature Fig. 2: the average over held-out states of max_a Q(s, a)."""
        if self.heldout is None:
            return ""
        with torch.no_grad():
            values = [self.agent.online(torch.as_tensor(chunk, device=self.device)).max(dim=1).values
                      for chunk in np.array_split(self.heldout, max(1, len(self.heldout) // 256))]
        return torch.cat(values).mean().item()

    def periodic_eval(self) -> None:
        c, n = self.config, self.counters
        result = evaluate(self.agent.online, c, episodes=c.periodic_eval_episodes, epsilon=c.eval_epsilon,
                          seed=c.seed + 1_000_003 * (1 + n.steps), device=self.device)
        self.metrics.evaluation({"frames": self.frames, "steps": n.steps, "updates": n.updates,
                                 "episodes": len(result.scores), "epsilon": result.epsilon,
                                 "mean": result.mean, "std": result.std,
                                 "min": min(result.scores), "max": max(result.scores)})
        self.metrics.flush()

    def save_checkpoint(self) -> None:
        state = {
            "config": self.config.to_dict(),
            "counters": self.counters.__dict__.copy(),
            "agent": self.agent.state_dict(),
            "heldout": None if self.heldout is None else torch.from_numpy(self.heldout),
        }
        checkpoint.save_checkpoint(self.run_dir / CHECKPOINT_NAME, state)

    def save_model(self) -> None:
        checkpoint.save_model(self.run_dir / MODEL_NAME, self.agent.online, self.config, self.env.num_actions)
        (self.run_dir / "summary.json").write_text(json.dumps({
            "frames": self.frames, **self.counters.__dict__, "protocol": self.protocol.to_dict()}, indent=2) + "\n")
