"""The DQN training loop: wires env, replay memory and agent together and decides when things happen.

Each iteration steps all K envs once (K agent steps), stores the transitions, starts new
episodes where one ended (seeded, so each episode can be replayed), then runs however many
updates are due so that there are `period_updates` updates (1 for Nature DQN) per
`update_period_steps` agent steps in total, whatever K is. No algorithm lives here. What both
loops share (the envs' episodes, metrics, checkpoints) is `loop.RunLoop`; PQN's rollout loop is
`rollouts.py`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atari_dqn.config import Config
from atari_dqn.envs.ale import PROTOCOLS, VectorEnv, make_env
from atari_dqn.learning.agent import Agent, Learned
from atari_dqn.learning.replay import Batch, check_memory, make_replay
from atari_dqn.learning.schedules import priority_beta
from atari_dqn.runs import checkpoint, rundir
from atari_dqn.runs.loop import RunLoop
from atari_dqn.runs.progress import Progress, learning_seconds_per_frame
from atari_dqn.runs.state import Counters, resume_config
from atari_dqn.runs.stopping import StopFlag, TrainResult


class Trainer(RunLoop):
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
        self.all_envs = np.arange(self.num_envs)
        self.agent = Agent(self.env.num_actions, config, device)
        self.replay = make_replay(config, self.num_envs)
        self.counters = Counters(learn_start_steps=config.replay_start_steps)
        self.heldout: np.ndarray | None = None
        self._init_accumulators()
        self.show_progress = progress
        self.replay_warning_given = False
        self._open(resume_state, replay_file, state_file, tensorboard)

    @classmethod
    def resume(cls, run_dir: Path, device: torch.device, *, total_frames: int | None = None,
               progress: bool = True, tensorboard: bool = True, env: VectorEnv | None = None,
               loaded: tuple[dict[str, Any], Path | None, Path] | None = None, quiet: bool = False) -> Trainer:
        """Continue the run in `run_dir` from its newest loadable checkpoint (`loaded`, if already read);
        `quiet`: without the line that says so."""
        state, replay_file, directory = loaded or checkpoint.load_run_checkpoint(run_dir)
        source = directory / checkpoint.STATE_FILE
        config = resume_config(state, source, run_dir, total_frames)
        if not quiet:
            print(f"resuming {run_dir} from {state['counters']['steps'] * config.action_repeat_frames:,} frames "
                  f"({directory.name}){'' if replay_file else '; no replay memory saved, refilling it first'}",
                  flush=True)
        return cls(config, run_dir, device, env=env, progress=progress, tensorboard=tensorboard,
                   resume_state=state, replay_file=replay_file, state_file=source)

    # ----------------------------------------------------------------- the loop
    def _run(self, until_steps: int | None) -> TrainResult:
        total_steps = self.total_steps
        stop_steps = total_steps if until_steps is None else min(until_steps, total_steps)
        n, agent, env = self.counters, self.agent, self.env
        progress = self._progress() if self.show_progress else None
        self._start_schedule()
        epsilon = self.epsilon()
        with StopFlag() as stop:
            while n.steps < stop_steps and not stop:
                epsilon = self.epsilon()
                actions = agent.act(self.obs, epsilon)
                if self.overlap_env:  # the envs step in ale-py's threads while the learner works
                    env.send(actions)
                    self._learn_due()
                    self._store(actions, env.recv())
                else:
                    self._store(actions, env.step(actions))
                    self._learn_due()
                self._after_step()
                if progress is not None:
                    progress.update(self.frames, self.recent_mean, epsilon)
            return self._end(stop, progress, epsilon, total_steps)

    @property
    def total_steps(self) -> int:
        """The run's length in agent steps (all envs together)."""
        return -(-self.config.total_frames // self.config.action_repeat_frames)

    def _progress(self, seeds: int = 1) -> Progress:
        """The progress line; before learning starts, its estimate counts what learning will add to
        each frame (of each seed, for a batch of `seeds`)."""
        c, n, replay = self.config, self.counters, self.replay
        learn_start_frames = n.learn_start_steps * c.action_repeat_frames
        return Progress(c.total_frames, self.frames, learn_start_frames=learn_start_frames,
                        learn_seconds_per_frame=learning_seconds_per_frame(
                            self.agent, c, self.num_envs, replay.frames.shape[2:],
                            weights=replay.sampler.weights(np.ones(c.batch_size), np.ones(c.batch_size, bool), 1.0), seeds=seeds)
                        if self.frames < learn_start_frames else None)

    def _start_schedule(self) -> None:
        """When the next log row, evaluation and checkpoint fall, from where the run stands."""
        c, n = self.config, self.counters
        self.next_log = (n.steps // c.log_period_steps + 1) * c.log_period_steps
        self.next_eval = self._next_multiple(c.eval_period_frames)
        self.next_checkpoint = self._next_multiple(c.checkpoint_period_frames)
        self.last_log_time, self.last_log_frames = time.monotonic(), self.frames

    def _store(self, actions: np.ndarray, stepped: tuple) -> None:
        """One step of all K envs: the transitions into the replay memory, the counters, and new
        episodes where one ended."""
        c = self.config
        self._log_actions(actions)
        obs, reward, terminated, truncated, info = stepped
        ended = terminated | truncated
        life_lost = info["lives"] < self.lives
        terminal = terminated | (life_lost & self.protocol.life_loss_terminal)
        learn_reward = np.clip(reward, -1.0, 1.0) if c.clip_rewards else reward
        self.replay.add_step(self.all_envs, actions, learn_reward, terminal, ended, obs[:, -1])
        self.score += reward
        self.length += 1
        self.counters.steps += self.num_envs
        self.obs, self.lives = obs, info["lives"]
        if ended.any():
            self.obs, self.lives = self._next_episodes(ended, self.score, self.length)

    def _after_step(self) -> None:
        """The log row, the evaluation and the checkpoint that are due."""
        c, n = self.config, self.counters
        if n.steps >= self.next_log:
            now = time.monotonic()
            count = n.updates - self.logged_updates
            self._check_finite()
            self.metrics.train({
                "frames": self.frames, "steps": n.steps, "updates": n.updates,
                "loss": (self.loss_sum / c.batch_size / count).item() if count else "",
                "mean_q": (self.q_sum / count).item() if count else "",
                "heldout_max_q": "" if self.heldout is None else self.agent.mean_max_q(self.heldout),
                "epsilon": self.epsilon(),
                "frames_per_s": (self.frames - self.last_log_frames) / max(now - self.last_log_time, 1e-9),
            })
            self.metrics.flush()
            self.loss_sum.zero_()
            self.q_sum.zero_()
            self.logged_updates = n.updates
            self.last_log_time, self.last_log_frames = now, self.frames
            self.next_log += c.log_period_steps
        if self.next_eval and self.frames >= self.next_eval:
            self.periodic_eval()
            self.next_eval += c.eval_period_frames
        if self.frames >= self.next_checkpoint:
            self.save_checkpoint()
            self.next_checkpoint += c.checkpoint_period_frames

    def _learn_due(self) -> None:
        """As many updates as are due at the paper's replay ratio for the agent steps stored so far."""
        for _ in range(self._due_updates()):
            batch = self._sample()
            self._learned(batch, self.agent.learn(batch))
            if self.counters.updates % self.config.target_update_period_updates == 0:
                self.agent.sync_target()

    def _due_updates(self) -> int:
        """How many updates are due now at the paper's replay ratio (0 before learning starts); the
        first call also draws the held-out states."""
        c, n = self.config, self.counters
        if n.steps < n.learn_start_steps:
            return 0
        if self.heldout is None:
            self.heldout = self.replay.sample(c.heldout_states).states
        periods = (n.steps - n.learn_start_steps) // c.update_period_steps
        return max(0, n.learn_start_updates + periods * c.period_updates - n.updates)

    def _sample(self) -> Batch:
        return self.replay.sample(self.config.batch_size, beta=priority_beta(self.config, self.counters.steps))

    def _learned(self, batch: Batch, learned: Learned) -> None:
        """What one update of `batch` reported: the new priorities, the sums the log averages, the count."""
        loss, mean_q, priorities = learned
        if batch.weights is not None:  # a weighting sampler learns priorities: the one sync it needs
            self.replay.update_priorities(batch, priorities.cpu().numpy())
        self.loss_sum += loss
        self.q_sum += mean_q
        self.counters.updates += 1

    def _episodes_started(self, envs: np.ndarray, obs: np.ndarray) -> None:
        self.replay.add_first(envs, obs)

    def _replay_writer(self):
        c = self.config
        fits, warning = checkpoint.replay_fits(self.run_dir, self.replay) if c.checkpoint_replay else (False, "")
        if c.checkpoint_replay and not fits and not self.replay_warning_given:  # said once per run
            print(warning, flush=True)
            self.replay_warning_given = True
        return self.replay.save if fits else None
