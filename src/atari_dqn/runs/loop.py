"""What every training loop shares: the K envs and their episodes (each started from a seed of its
own and logged when it ends, its actions kept so a resume can replay it), the metrics, the periodic
evaluation, checkpoints and the model file. The loops themselves are `train.Trainer` (DQN: a
replay memory and a target network) and `rollouts.RolloutTrainer` (PQN: rollouts, no replay)."""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atari_dqn.config import Config, save_config
from atari_dqn.envs.ale import VectorEnv, episode_seeds
from atari_dqn.errors import UserError
from atari_dqn.learning.schedules import training_epsilon
from atari_dqn.runs import checkpoint, rundir
from atari_dqn.runs.cpu import cpu_setup
from atari_dqn.runs.evaluate import periodic_evaluation
from atari_dqn.runs.metrics import MetricsWriter
from atari_dqn.runs.progress import Progress
from atari_dqn.runs.state import Counters, action_log_width, capture, restore
from atari_dqn.runs.stopping import StopFlag, TrainResult


class RunLoop:
    """The parts of a training run that do not depend on how it learns. A loop sets `config`,
    `run_dir`, `device`, `env`, `num_envs`, `agent` (with `online`, `state_dict`,
    `load_state_dict`), `counters`, `metrics` and the accumulators, then calls `_start_episodes`."""

    config: Config
    run_dir: Path
    device: torch.device
    env: VectorEnv
    num_envs: int
    counters: Counters
    metrics: MetricsWriter
    replay: Any = None  # the DQN loop's replay memory; None for a loop without one
    heldout: np.ndarray | None = None

    def _init_accumulators(self) -> None:
        self.recent_scores: deque[float] = deque(maxlen=100)
        self.recent_mean: float | None = None
        self.loss_sum = torch.zeros((), device=self.device)  # since the last train.csv row
        self.q_sum = torch.zeros((), device=self.device)
        self.logged_updates = 0

    def _open(self, resume_state: dict[str, Any] | None, replay_file: Path | None, state_file: Path | None,
              tensorboard: bool) -> None:
        """Start the first episodes, or put the run where `resume_state` says it stood (first, so that a
        checkpoint that cannot be resumed leaves the run's files untouched); then write config.json and
        open the metrics files."""
        if resume_state is None:
            self._start_episodes()
        else:
            restore(self, resume_state, replay_file, state_file)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(self.config, self.run_dir / rundir.CONFIG_FILE, num_actions=self.env.num_actions)
        self.metrics = MetricsWriter(self.run_dir, tensorboard=tensorboard,
                                     resume_from=None if resume_state is None else resume_state["metrics"])

    def run(self, until_steps: int | None = None) -> TrainResult:
        """Train until `total_frames` (or `until_steps` agent steps, or a stop signal; a rollout loop
        stops at the first rollout boundary at or past `until_steps`)."""
        try:
            with cpu_setup(self.config, self.device):
                return self._run(until_steps)
        except OSError as e:  # a metrics file on a full disk (checkpoint and model errors say more themselves)
            raise checkpoint.write_failed(self.run_dir, e.filename or "a file of the run", e) from None

    def _run(self, until_steps: int | None) -> TrainResult:
        raise NotImplementedError  # each loop's own

    @property
    def frames(self) -> int:
        return self.counters.steps * self.config.action_repeat_frames

    def epsilon(self) -> float:
        """The behaviour policy's epsilon now (`schedules.training_epsilon`)."""
        return training_epsilon(self.config, self.counters.steps)

    # ----------------------------------------------------------------- episodes
    def _episodes_started(self, envs: np.ndarray, obs: np.ndarray) -> None:
        """Told the first observations of new episodes in `envs` (the DQN loop stores them)."""

    def _start_episodes(self) -> None:
        k = self.num_envs
        self.episode_index = np.zeros(k, dtype=np.int64)  # episodes each env has started, minus one
        obs, info = self.env.reset(episode_seeds(self.config.seed, np.arange(k), self.episode_index))
        self._episodes_started(np.arange(k), obs)
        self.obs, self.lives = obs, info["lives"]
        self.score = np.zeros(k)
        self.length = np.zeros(k, dtype=np.int64)  # agent steps into the current episode
        # The actions of the current episodes: with their seeds they let a resume replay them exactly.
        self.action_log = np.zeros((k, action_log_width(self.config)), dtype=np.uint8)

    def _log_actions(self, actions: np.ndarray) -> None:
        """Keep this step's actions in the action log (grown when an episode outlasts it)."""
        if self.length.max() >= self.action_log.shape[1]:
            self.action_log = np.pad(self.action_log, ((0, 0), (0, self.action_log.shape[1])))
        self.action_log[np.arange(self.num_envs), self.length] = actions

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
        self._episodes_started(envs, obs[envs])
        return obs, info["lives"]

    # ----------------------------------------------------------------- logs, evaluation, files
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

    def _replay_writer(self) -> Any:
        """What writes the replay memory into a checkpoint (None: the checkpoint has none)."""
        return None

    prune_checkpoints = True  # a seed batch's runs keep their older checkpoints until every seed has saved

    def save_checkpoint(self) -> Path:
        """Write a checkpoint directory (the loop's state, and what `_replay_writer` gives)."""
        self._check_finite()
        try:
            return checkpoint.save_run_checkpoint(self.run_dir, self.frames, capture(self), self._replay_writer(),
                                                  keep=self.config.keep_checkpoints if self.prune_checkpoints else None)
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

    def _end(self, stop: StopFlag, progress: Progress | None, epsilon: float, total_steps: int) -> TrainResult:
        """Close the progress line; at the run's end or on a stop signal save everything (`finish`) and,
        when stopped, say how to resume; what the run returns."""
        n, stopped = self.counters, bool(stop)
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

    def close(self) -> None:
        """Close the run's files and its env without saving anything."""
        if hasattr(self, "metrics"):
            self.metrics.close()
        self.env.close()

    def finish(self) -> None:
        """Save the checkpoint and the model file, close files and the env."""
        self.save_checkpoint()
        self.save_model()
        self.metrics.close()
        self.env.close()
