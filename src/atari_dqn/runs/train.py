"""The training loop: wires env, replay memory and agent together and decides when things happen.

Each iteration steps all K envs once (K agent steps), stores the transitions, starts new
episodes where one ended (seeded, so each episode can be replayed), then runs however many
updates are due so that there are `period_updates` updates (1 for Nature DQN) per
`update_period_steps` agent steps in total, whatever K is. No algorithm lives here.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atari_dqn.config import Config, save_config
from atari_dqn.envs.ale import PROTOCOLS, VectorEnv, episode_seeds, make_env
from atari_dqn.errors import UserError
from atari_dqn.learning.agent import Agent
from atari_dqn.learning.replay import check_memory, make_replay
from atari_dqn.learning.schedules import priority_beta, training_epsilon
from atari_dqn.runs import checkpoint, rundir
from atari_dqn.runs.evaluate import periodic_evaluation
from atari_dqn.runs.metrics import MetricsWriter
from atari_dqn.runs.progress import Progress, learning_seconds_per_frame
from atari_dqn.runs.state import Counters, action_log_width, capture, restore, resume_config
from atari_dqn.runs.stopping import StopFlag, TrainResult


class Trainer:
    """One training run in `run_dir`; `Trainer.resume(run_dir)` continues one from its checkpoint."""

    def __init__(self, config: Config, run_dir: Path, device: torch.device, *,
                 env: VectorEnv | None = None, progress: bool = True, tensorboard: bool = True,
                 resume_state: dict[str, Any] | None = None, replay_file: Path | None = None,
                 state_file: Path | None = None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        rundir.refuse_links(self.run_dir)
        self.device = device
        # on a GPU the CPU is free while the update runs, so the envs step then; on the CPU the
        # learner already uses every core (measured: no gain on 2 cores), so they take turns
        self.overlap_env = config.overlap_env == "on" or (config.overlap_env == "auto" and device.type == "cuda")
        check_memory(config)
        self.protocol = PROTOCOLS[config.protocol]
        self.env = env if env is not None else make_env(config, config.num_envs)
        try:
            self._build(config, device, progress, tensorboard, resume_state, replay_file, state_file)
        except BaseException:
            self.env.close()  # a refused resume leaves no emulators (or TensorBoard threads) behind
            if hasattr(self, "metrics"):
                self.metrics.close()
            raise

    def _build(self, config: Config, device: torch.device, progress: bool, tensorboard: bool,
               resume_state: dict[str, Any] | None, replay_file: Path | None, state_file: Path | None) -> None:
        self.num_envs = self.env.num_envs
        self.agent = Agent(self.env.num_actions, config, device)
        self.replay = make_replay(config, self.num_envs)
        self.counters = Counters(learn_start_steps=config.replay_start_steps)
        self.heldout: np.ndarray | None = None
        self.recent_scores: deque[float] = deque(maxlen=100)
        self.recent_mean: float | None = None
        self.loss_sum = torch.zeros((), device=device)  # since the last train.csv row
        self.q_sum = torch.zeros((), device=device)
        self.logged_updates = 0
        self.show_progress = progress
        self.replay_warning_given = False
        if resume_state is None:
            self._start_episodes()
        else:  # first, so that a checkpoint that cannot be resumed leaves the run's files untouched
            restore(self, resume_state, replay_file, state_file)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(config, self.run_dir / rundir.CONFIG_FILE, num_actions=self.env.num_actions)
        self.metrics = MetricsWriter(self.run_dir, tensorboard=tensorboard,
                                     resume_from=None if resume_state is None else resume_state["metrics"])

    @classmethod
    def resume(cls, run_dir: Path, device: torch.device, *, total_frames: int | None = None,
               progress: bool = True, tensorboard: bool = True, env: VectorEnv | None = None) -> "Trainer":
        """Continue the run in `run_dir` from its newest loadable checkpoint."""
        state, replay_file, directory = checkpoint.load_run_checkpoint(run_dir)
        source = directory / checkpoint.STATE_FILE
        config = resume_config(state, source, run_dir, total_frames)
        print(f"resuming {run_dir} from {state['counters']['steps'] * config.action_repeat_frames:,} frames "
              f"({directory.name}){'' if replay_file else '; no replay memory saved, refilling it first'}",
              flush=True)
        return cls(config, run_dir, device, env=env, progress=progress, tensorboard=tensorboard,
                   resume_state=state, replay_file=replay_file, state_file=source)

    @property
    def frames(self) -> int:
        return self.counters.steps * self.config.action_repeat_frames

    def epsilon(self) -> float:
        """The behaviour policy's epsilon now (1 during the replay start, then the decay in agent steps)."""
        return training_epsilon(self.config, self.counters.steps)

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
        self.action_log = np.zeros((k, action_log_width(self.config)), dtype=np.uint8)

    def run(self, until_steps: int | None = None) -> TrainResult:
        """Train until `total_frames` (or `until_steps` agent steps, or a stop signal)."""
        try:
            return self._run(until_steps)
        except OSError as e:  # a metrics file on a full disk (checkpoint and model errors say more themselves)
            raise checkpoint.write_failed(self.run_dir, e.filename or "a file of the run", e) from None

    def _run(self, until_steps: int | None) -> TrainResult:
        c, env, replay, agent, n = self.config, self.env, self.replay, self.agent, self.counters
        total_steps = -(-c.total_frames // c.action_repeat_frames)
        stop_steps = total_steps if until_steps is None else min(until_steps, total_steps)
        all_envs = np.arange(self.num_envs)
        overlap = self.overlap_env
        obs, lives, score, length, action_log = self.obs, self.lives, self.score, self.length, self.action_log
        progress = None
        if self.show_progress:
            learn_start_frames = n.learn_start_steps * c.action_repeat_frames
            progress = Progress(c.total_frames, self.frames, learn_start_frames=learn_start_frames,
                                learn_seconds_per_frame=learning_seconds_per_frame(
                                    agent, c, self.num_envs, self.replay.frames.shape[2:],
                                    weights=replay.sampler.weights(np.ones(c.batch_size), np.ones(c.batch_size, bool), 1.0))
                                if self.frames < learn_start_frames else None)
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
                if overlap:  # the envs step in ale-py's threads while the learner works
                    env.send(actions)
                    self._learn_due()
                    obs, reward, terminated, truncated, info = env.recv()
                else:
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

                if not overlap:
                    self._learn_due()
                if n.steps >= next_log:
                    now = time.monotonic()
                    count = n.updates - self.logged_updates
                    self._check_finite()
                    self.metrics.train({
                        "frames": self.frames, "steps": n.steps, "updates": n.updates,
                        "loss": (self.loss_sum / c.batch_size / count).item() if count else "",
                        "mean_q": (self.q_sum / count).item() if count else "",
                        "heldout_max_q": "" if self.heldout is None else self.agent.mean_max_q(self.heldout),
                        "epsilon": self.epsilon(),
                        "frames_per_s": (self.frames - last_log_frames) / max(now - last_log_time, 1e-9),
                    })
                    self.metrics.flush()
                    self.loss_sum.zero_()
                    self.q_sum.zero_()
                    self.logged_updates = n.updates
                    last_log_time, last_log_frames = now, self.frames
                    next_log += c.log_period_steps
                if next_eval and self.frames >= next_eval:
                    self.periodic_eval()
                    next_eval += c.eval_period_frames
                if self.frames >= next_checkpoint:
                    self.obs, self.lives = obs, lives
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
                print(f"stopped by {stop.signal_name} at {self.frames:,} frames; checkpoint saved. "
                      f"Resume with: atari-dqn train --resume {self.run_dir}", flush=True)
        return TrainResult(self.frames, n.steps, n.updates, n.episodes, stopped, self.run_dir,
                           stop.signal_name if stopped else None)

    def _learn_due(self) -> None:
        """As many updates as are due at the paper's replay ratio for the agent steps stored so far."""
        c, n, replay, agent = self.config, self.counters, self.replay, self.agent
        if n.steps < n.learn_start_steps:
            return
        if self.heldout is None:
            self.heldout = replay.sample(c.heldout_states).states
        periods = (n.steps - n.learn_start_steps) // c.update_period_steps
        due = n.learn_start_updates + periods * c.period_updates
        while n.updates < due:
            batch = replay.sample(c.batch_size, beta=priority_beta(c, n.steps))
            loss, mean_q, priorities = agent.learn(batch)
            if batch.weights is not None:  # a weighting sampler learns priorities: the one sync it needs
                replay.update_priorities(batch, priorities.cpu().numpy())
            self.loss_sum += loss
            self.q_sum += mean_q
            n.updates += 1
            if n.updates % c.target_update_period_updates == 0:
                agent.sync_target()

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

    def periodic_eval(self) -> None:
        n = self.counters
        row = periodic_evaluation(self.agent.online, self.config, n.steps, self.device)
        self.metrics.evaluation({"frames": self.frames, "steps": n.steps, "updates": n.updates, **row})
        self.metrics.flush()

    def _check_finite(self) -> None:
        """Stop on a NaN or infinite loss before it reaches a checkpoint (one sync per call)."""
        if not bool(torch.isfinite(self.loss_sum)):
            last = checkpoint.complete_checkpoints(self.run_dir)
            where = f"the last good checkpoint is {last[-1]}" if last else "no checkpoint was saved"
            raise UserError(f"the loss became NaN or infinite between updates {self.logged_updates:,} and "
                            f"{self.counters.updates:,}; training stopped, {where}")

    def save_checkpoint(self) -> Path:
        """Write a checkpoint directory (state + replay memory when the disk has room)."""
        self._check_finite()
        c = self.config
        fits, warning = checkpoint.replay_fits(self.run_dir, self.replay) if c.checkpoint_replay else (False, "")
        if c.checkpoint_replay and not fits and not self.replay_warning_given:  # said once per run
            print(warning, flush=True)
            self.replay_warning_given = True
        write_replay = self.replay.save if fits else None
        try:
            return checkpoint.save_run_checkpoint(self.run_dir, self.frames, capture(self), write_replay,
                                                  keep=c.keep_checkpoints)
        except OSError as e:  # the partial checkpoint is already removed
            raise checkpoint.write_failed(self.run_dir, f"the checkpoint at {self.frames:,} frames", e) from None

    def save_model(self) -> None:
        try:
            checkpoint.save_model(self.run_dir / rundir.MODEL_FILE, self.agent.online, self.config, self.env.num_actions,
                                  frames=self.frames, updates=self.counters.updates)
            rundir.write_summary(self.run_dir, {"frames": self.frames, **self.counters.__dict__,
                                                "protocol": self.protocol.to_dict()})
        except OSError as e:
            raise checkpoint.write_failed(self.run_dir, e.filename or str(self.run_dir / rundir.MODEL_FILE), e) from None
