"""PQN's training loop (Gallici et al. 2024): rollouts of N envs x T steps, each learned from once.

Each round: the N envs act epsilon-greedily for `pqn_rollout_steps` steps with the online network
(one forward pass per step, which also gives max_a Q of each state for the targets), the Q(lambda)
targets of the whole rollout are computed once (`learning/pqn.py`), and `pqn_epochs` passes of
`pqn_minibatches` minibatches train on it; then it is thrown away. Episodes start, end and are
logged as in the DQN loop (`loop.RunLoop`). The loop stops only between rounds: checkpoints, a
stop signal and the end of the run all fall on a rollout boundary, where nothing of a rollout is
held, so a checkpoint is the network, the optimizer, the generators, the envs' episodes and the
counters, and `--resume` continues bit for bit.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atari_dqn.config import Config
from atari_dqn.envs.ale import PROTOCOLS, VectorEnv, make_env
from atari_dqn.learning.pqn import PQNLearner, learning_rate_at, q_lambda_targets
from atari_dqn.runs import checkpoint, rundir
from atari_dqn.runs.loop import RunLoop
from atari_dqn.runs.progress import Progress
from atari_dqn.runs.state import Counters, resume_config
from atari_dqn.runs.stopping import StopFlag, TrainResult


class Rollout:
    """One rollout's arrays: row t holds step t of every env (T, N, ...)."""

    def __init__(self, config: Config, device: torch.device) -> None:
        steps, k = config.pqn_rollout_steps, config.num_envs
        self.states = np.zeros((steps, k, config.history_frames, *config.frame_shape), dtype=np.uint8)
        self.actions = np.zeros((steps, k), dtype=np.int64)
        self.rewards = np.zeros((steps, k), dtype=np.float32)
        self.terminals = np.zeros((steps, k), dtype=bool)
        self.ends = np.zeros((steps, k), dtype=bool)
        self.acted_max_q = torch.zeros((steps, k), device=device)  # max_a Q(s_t, a) when acting from s_t
        self.next_max_q = torch.zeros((steps, k), device=device)  # max_a Q(s_{t+1}, a) of the true next state


class RolloutTrainer(RunLoop):
    """One PQN run in `run_dir`; `RolloutTrainer.resume(run_dir)` continues one from its checkpoint."""

    def __init__(self, config: Config, run_dir: Path, device: torch.device, *,
                 env: VectorEnv | None = None, progress: bool = True, tensorboard: bool = True,
                 resume_state: dict[str, Any] | None = None, state_file: Path | None = None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        rundir.refuse_links(self.run_dir)
        self.device = device
        self.protocol = PROTOCOLS[config.protocol]
        self.env = env if env is not None else make_env(config, config.num_envs)
        try:
            self.num_envs = self.env.num_envs
            self.agent = PQNLearner(self.env.num_actions, config, device)
            self.counters = Counters()
            self.heldout = None
            self._init_accumulators()
            self.show_progress = progress
            self.rollout = Rollout(config, device)
            self._open(resume_state, None, state_file, tensorboard)
        except BaseException:
            self.env.close()
            if hasattr(self, "metrics"):
                self.metrics.close()
            raise

    @classmethod
    def resume(cls, run_dir: Path, device: torch.device, *, total_frames: int | None = None,
               progress: bool = True, tensorboard: bool = True, env: VectorEnv | None = None,
               loaded: tuple[dict[str, Any], Path | None, Path] | None = None) -> "RolloutTrainer":
        """Continue the run in `run_dir` from its newest loadable checkpoint (`loaded`, if already read)."""
        state, _, directory = loaded or checkpoint.load_run_checkpoint(run_dir)
        source = directory / checkpoint.STATE_FILE
        config = resume_config(state, source, run_dir, total_frames)
        print(f"resuming {run_dir} from {state['counters']['steps'] * config.action_repeat_frames:,} frames "
              f"({directory.name})", flush=True)
        return cls(config, run_dir, device, env=env, progress=progress, tensorboard=tensorboard,
                   resume_state=state, state_file=source)

    @property
    def total_updates(self) -> int:
        """The updates the whole run makes: its rollouts times epochs times minibatches."""
        c = self.config
        return c.run_steps // (c.num_envs * c.pqn_rollout_steps) * c.pqn_epochs * c.pqn_minibatches

    # ----------------------------------------------------------------- the loop
    def _run(self, until_steps: int | None) -> TrainResult:
        c, n = self.config, self.counters
        total_steps = c.run_steps
        stop_steps = total_steps if until_steps is None else min(until_steps, total_steps)
        progress = Progress(c.run_frames, self.frames) if self.show_progress else None
        next_log = (n.steps // c.log_period_steps + 1) * c.log_period_steps
        next_eval = self._next_multiple(c.eval_period_frames)
        next_checkpoint = self._next_multiple(c.checkpoint_period_frames)
        last_log_time, last_log_frames = time.monotonic(), self.frames

        with StopFlag("a checkpoint once this rollout's update is done") as stop:
            while n.steps < stop_steps and not stop:
                self._collect()
                self._learn()
                if n.steps >= next_log:
                    now = time.monotonic()
                    self._log_row((self.frames - last_log_frames) / max(now - last_log_time, 1e-9))
                    last_log_time, last_log_frames = now, self.frames
                    next_log = (n.steps // c.log_period_steps + 1) * c.log_period_steps
                if next_eval and self.frames >= next_eval:
                    self.periodic_eval()
                    next_eval = self._next_multiple(c.eval_period_frames)
                if self.frames >= next_checkpoint:
                    self.save_checkpoint()
                    next_checkpoint = self._next_multiple(c.checkpoint_period_frames)
                if progress is not None:
                    progress.update(self.frames, self.recent_mean, self.epsilon())

            return self._end(stop, progress, self.epsilon(), total_steps)

    def _collect(self) -> None:
        """One rollout: every env acts `pqn_rollout_steps` times; the targets' inputs are kept."""
        c, env, agent, n, r = self.config, self.env, self.agent, self.counters, self.rollout
        obs, lives, score, length = self.obs, self.lives, self.score, self.length
        for t in range(c.pqn_rollout_steps):
            actions, max_q = agent.act(obs, self.epsilon())
            r.states[t] = obs
            r.actions[t] = actions
            r.acted_max_q[t] = max_q
            self._log_actions(actions)
            obs, reward, terminated, truncated, info = env.step(actions)
            ended = terminated | truncated
            terminal = terminated | ((info["lives"] < lives) & self.protocol.life_loss_terminal)
            r.rewards[t] = np.clip(reward, -1.0, 1.0) if c.clip_rewards else reward
            r.terminals[t] = terminal
            r.ends[t] = ended
            # the true next state is the acting state of step t + 1, except where an episode was cut
            # by its time limit: there it is the episode's final state, valued now, before the reset
            cut = truncated & ~terminal
            if cut.any():
                r.next_max_q[t, torch.as_tensor(np.flatnonzero(cut), device=self.device)] = agent.max_q(obs[cut])
            score += reward
            length += 1
            n.steps += self.num_envs
            lives = info["lives"]
            if ended.any():
                obs, lives = self._next_episodes(ended, score, length)
        self.obs, self.lives = obs, lives
        last = agent.max_q(obs)
        cut = torch.as_tensor(r.ends & ~r.terminals, device=self.device)
        following = torch.cat([r.acted_max_q[1:], last[None]])
        r.next_max_q.copy_(torch.where(cut, r.next_max_q, following))
        if self.heldout is None:  # the first rollout's states (epsilon 1 then): Nature's Fig. 2 average max-Q
            flat = r.states.reshape(-1, *r.states.shape[2:])
            picks = np.linspace(0, len(flat) - 1, min(c.heldout_states, len(flat))).astype(np.int64)
            self.heldout = np.repeat(flat[picks], -(-c.heldout_states // len(picks)), axis=0)[:c.heldout_states].copy()

    def _learn(self) -> None:
        """The rollout's targets, once; then the epochs of minibatch updates on them."""
        c, r, n, agent = self.config, self.rollout, self.counters, self.agent
        device = self.device
        t = lambda a: torch.as_tensor(a, device=device)  # noqa: E731
        targets = q_lambda_targets(t(r.rewards), t(r.terminals), t(r.ends), r.next_max_q, c.gamma, c.q_lambda)
        states = t(r.states.reshape(-1, *r.states.shape[2:]))
        actions, targets = t(r.actions.reshape(-1)), targets.reshape(-1)
        total = self.total_updates
        for _ in range(c.pqn_epochs):
            for picks in agent.epoch_minibatches(len(actions)):
                index = t(picks)
                loss, mean_q = agent.learn(states[index], actions[index], targets[index],
                                           learning_rate_at(c, n.updates, total))
                self.loss_sum += loss
                self.q_sum += mean_q
                n.updates += 1

    def _log_row(self, frames_per_s: float) -> None:
        n = self.counters
        count = n.updates - self.logged_updates
        self._check_finite()
        self.metrics.train({
            "frames": self.frames, "steps": n.steps, "updates": n.updates,
            "loss": (self.loss_sum / count).item() if count else "",
            "mean_q": (self.q_sum / count).item() if count else "",
            "heldout_max_q": "" if self.heldout is None else float(self.agent.max_q(self.heldout).mean()),
            "epsilon": self.epsilon(), "frames_per_s": frames_per_s,
        })
        self.metrics.flush()
        self.loss_sum.zero_()
        self.q_sum.zero_()
        self.logged_updates = n.updates
